"""Fixtures: the real ``vla-attc serve`` binary, started per test session / module.

The binary is ``$VLA_ATTC_BIN``, default ``<repo>/target/debug/vla-attc`` (``cargo test``
or ``cargo build`` makes it). Each server listens on ``127.0.0.1:0`` (gRPC and metrics);
the address comes from its ``listening on ADDR`` log line, and a fixture returns once the
health service says SERVING.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Iterator, Optional

import pytest

import vla_attc_client
from vla_attc_client import PolicyClient

REPO = Path(__file__).resolve().parents[3]
BIN = Path(os.environ.get("VLA_ATTC_BIN", REPO / "target" / "debug" / "vla-attc"))
TINY_PI0 = REPO / "tests" / "fixtures" / "lerobot" / "tiny_pi0"
TINY_SMOLVLA = REPO / "tests" / "fixtures" / "lerobot" / "tiny_smolvla"

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_LISTEN = re.compile(r"(?<![a-z] )listening on (\S+)")


def pytest_report_header(config: pytest.Config) -> list[str]:
    return [f"vla-attc binary: {BIN}", f"vla_attc_client: {vla_attc_client.__file__}"]


class Server:
    """One ``vla-attc serve`` process; ``restart()`` brings it back on the same port."""

    def __init__(self, *args: str, name: str = "serve", client_kwargs: Optional[dict] = None) -> None:
        if not BIN.is_file():
            pytest.fail(f"no vla-attc binary at {BIN} (cargo build, or set VLA_ATTC_BIN)")
        self.args = list(args)
        #: What ``client()`` (and the readiness check) connects with: TLS files, a token.
        self.client_kwargs = dict(client_kwargs or {})
        self.name = name
        self.dir = Path(tempfile.mkdtemp(prefix=f"vla-attc-{name}-"))
        self.proc: Optional[subprocess.Popen[bytes]] = None
        self.addr = ""
        self.starts = 0

    @property
    def log_path(self) -> Path:
        return self.dir / f"{self.name}-{self.starts}.log"

    def log(self) -> str:
        try:
            return _ANSI.sub("", self.log_path.read_text(errors="replace"))
        except FileNotFoundError:
            return ""

    def start(self, listen: str = "127.0.0.1:0", timeout: float = 120.0) -> "Server":
        self.starts += 1
        # serve reads VLA_ATTC_<FLAG> for every flag: keep the caller's out of it.
        env = {k: v for k, v in os.environ.items() if not k.startswith("VLA_ATTC_")}
        env.update(NO_COLOR="1", RUST_LOG=os.environ.get("RUST_LOG", "info"))
        with open(self.log_path, "wb") as log:
            self.proc = subprocess.Popen(
                [str(BIN), "serve", "--listen", listen, "--metrics-listen", "127.0.0.1:0", *self.args],
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                cwd=REPO,
            )
        deadline = time.monotonic() + timeout
        addr = None
        while addr is None:
            if self.proc.poll() is not None:
                raise RuntimeError(f"vla-attc serve exited with {self.proc.returncode}:\n{self.log()}")
            if time.monotonic() > deadline:
                self.kill()
                raise RuntimeError(f"vla-attc serve never logged 'listening on':\n{self.log()}")
            m = _LISTEN.search(self.log())
            addr = m.group(1) if m else None
            time.sleep(0.05)
        self.addr = addr
        c = self.client()
        try:
            c.wait_ready(timeout=max(1.0, deadline - time.monotonic()))
        except TimeoutError:
            raise RuntimeError(f"vla-attc serve never SERVING:\n{self.log()}") from None
        finally:
            c.close()
        return self

    @property
    def port(self) -> int:
        return int(self.addr.rsplit(":", 1)[1])

    def client(self, **kwargs: object) -> PolicyClient:
        return PolicyClient(self.addr, **{**self.client_kwargs, **kwargs})  # type: ignore[arg-type]

    def restart(self) -> "Server":
        """Kills the process (SIGKILL: a crash) and starts a new one on the same port."""
        port = self.port
        self.kill()
        return self.start(listen=f"127.0.0.1:{port}")

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)

    def stop(self) -> None:
        """SIGTERM (graceful shutdown), SIGKILL if it takes too long."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)

    def cleanup(self) -> None:
        self.stop()
        shutil.rmtree(self.dir, ignore_errors=True)


def _serve(*args: str, name: str) -> Iterator[Server]:
    s = Server(*args, name=name).start()
    try:
        yield s
    finally:
        s.cleanup()


@pytest.fixture(scope="session")
def demo_server() -> Iterator[Server]:
    """The embedded demo model: random weights, a random critic, a start-up calibration."""
    yield from _serve(name="demo")


@pytest.fixture(scope="session")
def tiny_server() -> Iterator[Server]:
    """The LeRobot fixture checkpoint tests/fixtures/lerobot/tiny_pi0 (no critic, no calibration)."""
    yield from _serve("--model", str(TINY_PI0), name="tiny")


@pytest.fixture(scope="session")
def smolvla_server() -> Iterator[Server]:
    """The LeRobot fixture checkpoint tests/fixtures/lerobot/tiny_smolvla."""
    yield from _serve("--model", str(TINY_SMOLVLA), name="smolvla")


@pytest.fixture(scope="session")
def smolvla(smolvla_server: Server) -> Iterator[PolicyClient]:
    c = smolvla_server.client(timeout=60.0)
    yield c
    c.close()


@pytest.fixture(scope="session")
def demo(demo_server: Server) -> Iterator[PolicyClient]:
    c = demo_server.client(timeout=60.0)
    yield c
    c.close()


@pytest.fixture(scope="session")
def tiny(tiny_server: Server) -> Iterator[PolicyClient]:
    c = tiny_server.client(timeout=60.0)
    yield c
    c.close()
