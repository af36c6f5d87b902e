"""Build hook: generates the gRPC stubs from the repository's proto at build time.

Everything static is in pyproject.toml. This file adds two things:

* ``build_py`` runs ``grpc_tools.protoc`` (grpcio-tools is a build requirement) over
  ``vla_attc/v1/policy.proto`` and writes ``policy_pb2.py``, ``policy_pb2.pyi`` and
  ``policy_pb2_grpc.py`` into ``vla_attc_client/_pb/`` of the build (of the source tree for
  an editable install). The proto is read from ``./proto`` (an sdist carries a copy) or else
  from ``../../proto`` (the repository checkout), so ``pip install clients/python`` from the
  repository root, ``pip wheel`` and ``python -m build`` all work. Generated code is never
  committed.
* the runtime requirements: protoc's generated code refuses to import with a protobuf
  runtime older than the protoc that wrote it, and the gRPC stub with an older grpcio, so
  ``protobuf`` and ``grpcio`` get lower bounds read from the generated files themselves.
"""

from __future__ import annotations

import os
import re
import shutil
import sys
import tempfile
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py as _build_py
from setuptools.command.sdist import sdist as _sdist

HERE = Path(__file__).resolve().parent
PROTO_FILE = "vla_attc/v1/policy.proto"
GENERATED = ("policy_pb2.py", "policy_pb2.pyi", "policy_pb2_grpc.py")


def proto_root() -> Path:
    """The directory holding ``vla_attc/v1/policy.proto``: the sdist's copy, else the repo's."""
    candidates = [HERE / "proto", HERE.parent.parent / "proto"]
    env = os.environ.get("VLA_ATTC_PROTO_DIR")
    if env:
        candidates.insert(0, Path(env))
    for root in candidates:
        if (root / PROTO_FILE).is_file():
            return root
    raise SystemExit(
        "vla-attc-client: cannot find "
        + PROTO_FILE
        + " under "
        + " or ".join(str(c) for c in candidates)
        + " (build from the vla-attc repository, from an sdist, or set VLA_ATTC_PROTO_DIR)"
    )


def generate(out_dir: Path) -> None:
    """Runs protoc into ``out_dir`` (the ``_pb`` package), imports made package-relative."""
    from grpc_tools import protoc  # a build requirement (pyproject.toml)

    import grpc_tools

    wkt = Path(grpc_tools.__file__).resolve().parent / "_proto"
    root = proto_root()
    with tempfile.TemporaryDirectory() as tmp:
        args = [
            "grpc_tools.protoc",
            f"-I{root}",
            f"-I{wkt}",
            f"--python_out={tmp}",
            f"--pyi_out={tmp}",
            f"--grpc_python_out={tmp}",
            str(root / PROTO_FILE),
        ]
        if protoc.main(args) != 0:
            raise SystemExit(f"vla-attc-client: protoc failed on {root / PROTO_FILE}")
        out_dir.mkdir(parents=True, exist_ok=True)
        for name in GENERATED:
            text = (Path(tmp) / "vla_attc" / "v1" / name).read_text(encoding="utf-8")
            # protoc writes absolute imports (`from vla_attc.v1 import policy_pb2`); the
            # stubs live inside this package, so make them relative.
            text = text.replace("from vla_attc.v1 import policy_pb2", "from . import policy_pb2")
            (out_dir / name).write_text(text, encoding="utf-8")


def runtime_requirements() -> list[str]:
    """numpy, and protobuf / grpcio no older than the generated code needs."""
    reqs = ["numpy>=1.22"]
    with tempfile.TemporaryDirectory() as tmp:
        generate(Path(tmp))
        pb2 = (Path(tmp) / "policy_pb2.py").read_text(encoding="utf-8")
        grpc_stub = (Path(tmp) / "policy_pb2_grpc.py").read_text(encoding="utf-8")
    m = re.search(r"^# Protobuf Python Version: (\d+)\.(\d+)\.(\d+)", pb2, re.M)
    if m:
        major = int(m.group(1))
        reqs.append(f"protobuf>={m.group(1)}.{m.group(2)}.{m.group(3)},<{major + 1}")
    else:
        reqs.append("protobuf")
    m = re.search(r"^GRPC_GENERATED_VERSION = '([0-9.]+)'", grpc_stub, re.M)
    reqs.append(f"grpcio>={m.group(1)}" if m else "grpcio")
    return reqs


class build_py(_build_py):
    """The usual build_py, then the generated stubs into ``vla_attc_client/_pb``."""

    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            target = HERE / "vla_attc_client" / "_pb"
        else:
            target = Path(self.build_lib) / "vla_attc_client" / "_pb"
        generate(target)
        print(f"vla-attc-client: generated gRPC stubs from {proto_root() / PROTO_FILE} into {target}", file=sys.stderr)

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        outputs = list(super().get_outputs(include_bytecode))
        base = Path(self.build_lib) / "vla_attc_client" / "_pb"
        outputs += [str(base / name) for name in GENERATED]
        return outputs


class sdist(_sdist):
    """An sdist carries its own copy of the proto (``proto/vla_attc/v1/policy.proto``)."""

    def make_release_tree(self, base_dir: str, files: list[str]) -> None:
        super().make_release_tree(base_dir, files)
        dest = Path(base_dir) / "proto" / PROTO_FILE
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(proto_root() / PROTO_FILE, dest)
        # Generated stubs of an editable install in the source tree are not sources.
        pb = Path(base_dir) / "vla_attc_client" / "_pb"
        for name in GENERATED:
            (pb / name).unlink(missing_ok=True)


setup(
    install_requires=runtime_requirements(),
    cmdclass={"build_py": build_py, "sdist": sdist},
)
