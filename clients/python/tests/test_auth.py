"""Bearer-token auth (``serve --auth-token-file``) and TLS / mTLS (``--tls-cert``,
``--tls-key``, ``--tls-client-ca``) through PolicyClient's ``token`` / ``tls_*`` arguments."""

from __future__ import annotations

import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Iterator

import pytest
from _util import lerobot_obs
from conftest import TINY_PI0, Server

from vla_attc_client import PolicyError, Unauthenticated, Unavailable

TOKEN = "s3cret-robot-token"


@pytest.fixture(scope="module")
def token_file() -> Iterator[Path]:
    d = Path(tempfile.mkdtemp(prefix="vla-attc-auth-"))
    f = d / "tokens.txt"
    f.write_text(f"# robots\nrobot-1 {TOKEN}\n")
    yield f
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture(scope="module")
def auth_server(token_file: Path) -> Iterator[Server]:
    s = Server("--model", str(TINY_PI0), "--default-threshold", "1000000", "--auth-token-file", str(token_file),
               name="auth").start()
    try:
        yield s
    finally:
        s.cleanup()


def test_no_token_is_refused(auth_server: Server) -> None:
    c = auth_server.client()
    with pytest.raises(Unauthenticated) as e:
        c.info()
    assert isinstance(e.value, PolicyError) and isinstance(e.value, PermissionError)
    assert e.value.code.name == "UNAUTHENTICATED"
    c.close()


def test_a_wrong_token_is_refused(auth_server: Server) -> None:
    c = auth_server.client(token="not-the-token")
    with pytest.raises(Unauthenticated):
        c.info()
    c.close()


def test_the_right_token_is_served(auth_server: Server) -> None:
    c = auth_server.client(token=TOKEN)
    assert c.health() == "SERVING"
    info = c.info()
    r = c.act(lerobot_obs(info), mode="auto", seed=1, num_steps=1)
    assert r.actions.shape == (info.horizon, info.action_dim)
    with c.session(mode="never", num_steps=1) as s:
        assert s.wait(s.observe(lerobot_obs(info)), timeout=60)
        assert s.next_action() is not None
    c.close()


def test_a_session_without_token_reports_unauthenticated(auth_server: Server, tiny) -> None:
    c = auth_server.client()
    # The cameras come from a server that lets us in; the stream itself is refused.
    c._info = tiny.info()
    s = c.session(mode="never", reconnect=False)
    s._thread.join(30)
    assert isinstance(s.last_error, Unauthenticated), s.last_error
    assert s.closed and s.stats().answered == 0
    s.close()
    c.close()


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


@pytest.fixture(scope="module")
def pki() -> Iterator[Path]:
    if shutil.which("openssl") is None:
        pytest.skip("no openssl to make test certificates")
    d = Path(tempfile.mkdtemp(prefix="vla-attc-pki-"))
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", "/CN=test ca",
             "-keyout", "ca.key", "-out", "ca.pem",
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=d)
    for name, ext in [
        ("server", "subjectAltName=DNS:localhost,IP:127.0.0.1\nextendedKeyUsage=serverAuth"),
        ("client", "extendedKeyUsage=clientAuth"),
    ]:
        (d / f"{name}.ext").write_text("basicConstraints=CA:FALSE\n" + ext + "\n")
        _openssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", f"/CN={name}", "-keyout", f"{name}.key",
                 "-out", f"{name}.csr", cwd=d)
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
                 "-days", "2", "-extfile", f"{name}.ext", "-out", f"{name}.pem", cwd=d)
    yield d
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture(scope="module")
def mtls_server(pki: Path, token_file: Path) -> Iterator[Server]:
    s = Server(
        "--model", str(TINY_PI0), "--default-threshold", "1000000",
        "--tls-cert", str(pki / "server.pem"), "--tls-key", str(pki / "server.key"),
        "--tls-client-ca", str(pki / "ca.pem"), "--auth-token-file", str(token_file),
        name="mtls",
        client_kwargs=dict(tls_ca=str(pki / "ca.pem"), tls_cert=str(pki / "client.pem"),
                           tls_key=str(pki / "client.key")),
    ).start()
    try:
        yield s
    finally:
        s.cleanup()


def test_mtls_with_ca_client_certificate_and_token(mtls_server: Server, pki: Path) -> None:
    c = mtls_server.client(token=TOKEN, timeout=30)
    info = c.info()
    r = c.act(lerobot_obs(info), mode="never", seed=3, num_steps=1)
    assert r.actions.shape == (info.horizon, info.action_dim)
    c.close()
    # The same over TLS with the CA given as bytes and the name checked as "localhost".
    c = mtls_server.client(token=TOKEN, tls_ca=(pki / "ca.pem").read_bytes(), tls_server_name="localhost")
    assert c.info().cameras == info.cameras
    c.close()


def test_mtls_refusals(mtls_server: Server, pki: Path) -> None:
    # TLS and a client certificate but no token: UNAUTHENTICATED.
    c = mtls_server.client(timeout=10)
    with pytest.raises(Unauthenticated):
        c.info()
    c.close()
    # No client certificate: the handshake fails.
    c = mtls_server.client(token=TOKEN, tls_cert=None, tls_key=None, timeout=10)
    with pytest.raises(Unavailable):
        c.info()
    c.close()
    # Plaintext to a TLS port.
    from vla_attc_client import PolicyClient

    c = PolicyClient(mtls_server.addr, token=TOKEN, timeout=10)
    with pytest.raises(Unavailable):
        c.info()
    c.close()
