"""The gRPC stubs of ``vla_attc.v1``, generated from the repository's proto at build time.

``policy_pb2`` / ``policy_pb2_grpc`` are written here by the package's build (``setup.py``
runs ``grpc_tools.protoc``); they are not in git. Importing this package from a source
checkout that was never built fails with a message saying so.
"""

try:
    from . import policy_pb2, policy_pb2_grpc
except ImportError as e:  # pragma: no cover - only in an unbuilt source tree
    if getattr(e, "name", None) not in (f"{__name__}.policy_pb2", f"{__name__}.policy_pb2_grpc"):
        raise
    raise ImportError(
        "vla_attc_client: the generated gRPC stubs are missing. They are made when the "
        "package is built: install it with `pip install clients/python` (or "
        "`pip install -e clients/python`) instead of importing the source tree directly."
    ) from e

__all__ = ["policy_pb2", "policy_pb2_grpc"]
