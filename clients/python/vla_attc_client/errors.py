"""Exceptions: one class per gRPC status the server answers, all under :class:`PolicyError`.

The server's message names the request field and the rule for bad input, e.g.
``observation.state: must have state_dim = 8 values, got 3``; the exception keeps it as
``details``, the field as ``field``, and (for an observation sent by this client) the
observation key the field came from as ``key``. ``str(e)`` is
``"INVALID_ARGUMENT: observation.state: must have state_dim = 8 values, got 3"``.
"""

from __future__ import annotations

import re
from typing import Optional

import grpc

__all__ = [
    "PolicyError",
    "InvalidArgument",
    "FailedPrecondition",
    "ResourceExhausted",
    "DeadlineExceeded",
    "Unavailable",
    "Unauthenticated",
    "PermissionDenied",
    "NotFound",
    "Internal",
    "Cancelled",
    "error_from_rpc",
    "error_from_code",
]

# `field: rule` as the server's validation writes it; a field is a dotted path with indices.
_FIELD_RE = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*(?:\[\d+\])?(?:\.[A-Za-z_][A-Za-z0-9_]*(?:\[\d+\])?)*): ")


class PolicyError(Exception):
    """An RPC (or a Control step) the server did not serve, or input refused by the client.

    Attributes:
        code: the gRPC status code.
        details: the server's message (naming the field for bad input).
        field: the request field named by ``details`` (``observation.images[1].camera``), if any.
        key: the observation key that field came from (``observation.images.wrist``), if known.
    """

    code: grpc.StatusCode = grpc.StatusCode.UNKNOWN

    def __init__(
        self,
        details: str,
        code: Optional[grpc.StatusCode] = None,
        *,
        field: Optional[str] = None,
        key: Optional[str] = None,
    ) -> None:
        if code is not None:
            self.code = code
        self.details = details
        if field is None:
            m = _FIELD_RE.match(details)
            field = m.group(1) if m else None
        self.field = field
        self.key = key
        super().__init__(str(self))

    def __str__(self) -> str:
        text = f"{self.code.name}: {self.details}"
        if self.key is not None and self.key not in self.details:
            text += f" (observation key {self.key!r})"
        return text

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.details!r}, code={self.code.name})"


class InvalidArgument(PolicyError, ValueError):
    """Bad input: the message names the field and the rule."""

    code = grpc.StatusCode.INVALID_ARGUMENT


class FailedPrecondition(PolicyError):
    """The server cannot do this as configured (no critic, no calibration, ...)."""

    code = grpc.StatusCode.FAILED_PRECONDITION


class ResourceExhausted(PolicyError):
    """The server's queue or context memory is full; retry later."""

    code = grpc.StatusCode.RESOURCE_EXHAUSTED


class DeadlineExceeded(PolicyError, TimeoutError):
    """The call's timeout passed before the server answered."""

    code = grpc.StatusCode.DEADLINE_EXCEEDED


class Unavailable(PolicyError, ConnectionError):
    """No server (down, restarting, shutting down); reconnect or retry."""

    code = grpc.StatusCode.UNAVAILABLE


class Unauthenticated(PolicyError, PermissionError):
    """A missing or wrong bearer token (``PolicyClient(token=...)``)."""

    code = grpc.StatusCode.UNAUTHENTICATED


class PermissionDenied(PolicyError, PermissionError):
    code = grpc.StatusCode.PERMISSION_DENIED


class NotFound(PolicyError, LookupError):
    """An unknown, expired or released context id."""

    code = grpc.StatusCode.NOT_FOUND


class Internal(PolicyError):
    """A server bug or model failure (never bad input)."""

    code = grpc.StatusCode.INTERNAL


class Cancelled(PolicyError):
    code = grpc.StatusCode.CANCELLED


_BY_CODE: dict[grpc.StatusCode, type[PolicyError]] = {
    cls.code: cls
    for cls in (
        InvalidArgument,
        FailedPrecondition,
        ResourceExhausted,
        DeadlineExceeded,
        Unavailable,
        Unauthenticated,
        PermissionDenied,
        NotFound,
        Internal,
        Cancelled,
    )
}

_BY_VALUE: dict[int, grpc.StatusCode] = {c.value[0]: c for c in grpc.StatusCode}


def error_from_code(code: grpc.StatusCode | int, details: str, key: Optional[str] = None) -> PolicyError:
    """The exception for a status code (a ``grpc.StatusCode`` or its number, as in ``StepError``)."""
    if isinstance(code, int):
        code = _BY_VALUE.get(code, grpc.StatusCode.UNKNOWN)
    cls = _BY_CODE.get(code, PolicyError)
    return cls(details, code, key=key)


def error_from_rpc(e: grpc.RpcError, key: Optional[str] = None) -> PolicyError:
    """The exception for a failed call."""
    code = e.code() if hasattr(e, "code") else grpc.StatusCode.UNKNOWN
    details = e.details() if hasattr(e, "details") else str(e)
    return error_from_code(code or grpc.StatusCode.UNKNOWN, details or "", key=key)
