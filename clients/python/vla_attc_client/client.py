"""``PolicyClient``: the unary RPCs of ``vla_attc.v1.PolicyService`` with numpy in and out."""

from __future__ import annotations

import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from os import PathLike
from typing import TYPE_CHECKING, Any, Optional, Union

import grpc
import numpy as np

from ._pb import policy_pb2 as pb
from ._pb import policy_pb2_grpc as pb_grpc
from .errors import InvalidArgument, PolicyError, error_from_rpc
from .observation import KeyMap, build_observation, chunk_to_proto, noise_to_proto
from .results import (
    MODES,
    SELECTORS,
    ActResult,
    ModelInfo,
    PrefillResult,
    SampleResult,
    Timing,
    chunk_array,
)

if TYPE_CHECKING:
    from .session import Session

__all__ = ["PolicyClient", "ActOptions", "SERVICE_NAME"]

#: The name the server registers with the gRPC health service.
SERVICE_NAME = "vla_attc.v1.PolicyService"

Metadata = Sequence[tuple[str, str]]
PathOrBytes = Union[str, "PathLike[str]", bytes]

_HEALTH_STATUS = {0: "UNKNOWN", 1: "SERVING", 2: "NOT_SERVING", 3: "SERVICE_UNKNOWN"}


def _read(source: Optional[PathOrBytes]) -> Optional[bytes]:
    if source is None:
        return None
    if isinstance(source, bytes):
        return source
    with open(source, "rb") as f:
        return f.read()


def _enum(value: Union[str, int, None], table: Mapping[str, int], name: str) -> int:
    if value is None:
        return 0
    if isinstance(value, str):
        key = value.lower()
        for prefix in ("clutch_mode_", "selector_"):
            if key.startswith(prefix):
                key = key[len(prefix):]
        if key not in table:
            raise InvalidArgument(f"{name}: must be one of {sorted(table)}, got {value!r}", field=name)
        return table[key]
    return int(value)


@dataclass(frozen=True)
class ActOptions:
    """How to spend test-time compute on a step (``Clutch``), plus seed / noise / keep_context.

    ``None`` or 0 means the server's default (``ModelInfo.default_clutch``).
    """

    #: "auto" (deliberate above the threshold), "never" (one sample) or "always".
    mode: Union[str, int] = "auto"
    #: Candidates when deliberating (2..max_candidates).
    num_candidates: Optional[int] = None
    #: Uncertainty threshold tau (>= 0); wins over ``percentile``.
    threshold: Optional[float] = None
    #: Percentile of the server's calibration (0..100).
    percentile: Optional[float] = None
    #: Euler steps (1..max_steps).
    num_steps: Optional[int] = None
    #: "default" (critic if loaded, else medoid), "critic" or "medoid".
    selector: Union[str, int, None] = None
    #: Symmetric critic: p(a > b) = 1 - p(b > a).
    symmetric: bool = False
    #: Seed of the server's host-side noise; random when None.
    seed: Optional[int] = None
    #: Explicit noise float32 [count, horizon, max_action_dim]; wins over ``seed``.
    noise: Any = field(default=None, repr=False)
    #: Keep the prefix context server-side (``ActResult.context_id``).
    keep_context: bool = False

    def clutch(self) -> Any:
        mode: Any = _enum(self.mode, MODES, "mode")
        selector: Any = _enum(self.selector, SELECTORS, "selector")
        c = pb.Clutch(
            mode=mode,
            num_candidates=int(self.num_candidates or 0),
            num_steps=int(self.num_steps or 0),
            selector=selector,
            symmetric=bool(self.symmetric),
        )
        if self.threshold is not None:
            c.threshold = float(self.threshold)
        if self.percentile is not None:
            c.percentile = float(self.percentile)
        return c

    def request(self, observation: Any, sequence: int = 0, seed: Optional[int] = None, noise: Any = None) -> Any:
        """An ``ActRequest``; ``seed`` / ``noise`` here win over the options'."""
        req = pb.ActRequest(
            observation=observation,
            clutch=self.clutch(),
            sequence=int(sequence),
            keep_context=bool(self.keep_context),
        )
        seed = self.seed if seed is None else seed
        noise = self.noise if noise is None else noise
        if seed is not None:
            req.seed = int(seed)
        if noise is not None:
            req.noise.CopyFrom(noise_to_proto(noise))
        return req


def _health_request(service: str) -> bytes:
    # grpc.health.v1.HealthCheckRequest { string service = 1; }, encoded by hand so the
    # client needs no grpcio-health-checking.
    name = service.encode()
    out = bytearray(b"\x0a")
    n = len(name)
    while True:
        b = n & 0x7F
        n >>= 7
        out.append(b | (0x80 if n else 0))
        if not n:
            break
    return bytes(out + name)


def _health_status(data: bytes) -> str:
    # HealthCheckResponse { ServingStatus status = 1; }: a single varint field (or empty).
    if len(data) >= 2 and data[0] == 0x08:
        return _HEALTH_STATUS.get(data[1], str(data[1]))
    return "UNKNOWN"


class PolicyClient:
    """A connection to ``vla-attc serve``.

    Args:
        target: ``host:port`` (``http://`` / ``https://`` prefixes are understood; ``https``
            turns TLS on with the system's roots).
        token: bearer token, sent as ``authorization: Bearer <token>`` on every call.
        tls_ca: PEM file (or bytes) of the CA that signed the server's certificate; turns TLS on.
        tls_cert, tls_key: client certificate chain and key (PEM) for mTLS.
        tls: TLS with the system's root certificates (implied by ``tls_ca`` / ``tls_cert``).
        tls_server_name: the name to check the server's certificate against, when it differs
            from the target's host (e.g. ``localhost`` when dialing 127.0.0.1).
        timeout: default deadline of each unary call, seconds (None: none).
        metadata: extra call metadata sent with every call.
        wait_for_ready: unary calls wait for the connection instead of failing at once
            with ``Unavailable`` while the server is down.
        options: extra ``grpc`` channel options.
    """

    def __init__(
        self,
        target: str,
        token: Optional[str] = None,
        tls_ca: Optional[PathOrBytes] = None,
        *,
        tls_cert: Optional[PathOrBytes] = None,
        tls_key: Optional[PathOrBytes] = None,
        tls: bool = False,
        tls_server_name: Optional[str] = None,
        timeout: Optional[float] = None,
        metadata: Metadata = (),
        wait_for_ready: bool = False,
        options: Sequence[tuple[str, Any]] = (),
    ) -> None:
        if target.startswith("https://"):
            target, tls = target[len("https://"):], True
        elif target.startswith("http://"):
            target = target[len("http://"):]
        self.target = target.rstrip("/")
        if (tls_cert is None) != (tls_key is None):
            raise ValueError("tls_cert and tls_key go together (mTLS client identity)")
        self._secure = bool(tls or tls_ca is not None or tls_cert is not None)
        opts: list[tuple[str, Any]] = [
            ("grpc.max_receive_message_length", 64 << 20),
            ("grpc.max_send_message_length", 64 << 20),
            # Come back quickly after a server restart (gRPC's default starts at 1 s and
            # grows to 120 s).
            ("grpc.initial_reconnect_backoff_ms", 100),
            ("grpc.max_reconnect_backoff_ms", 2000),
        ]
        if tls_server_name:
            opts.append(("grpc.ssl_target_name_override", tls_server_name))
        opts.extend(options)
        if self._secure:
            creds = grpc.ssl_channel_credentials(
                root_certificates=_read(tls_ca),
                private_key=_read(tls_key),
                certificate_chain=_read(tls_cert),
            )
            self._channel = grpc.secure_channel(self.target, creds, opts)
        else:
            self._channel = grpc.insecure_channel(self.target, opts)
        self._stub = pb_grpc.PolicyServiceStub(self._channel)
        self._health = self._channel.unary_unary(
            "/grpc.health.v1.Health/Check", request_serializer=None, response_deserializer=None
        )
        self._metadata: list[tuple[str, str]] = list(metadata)
        if token:
            self._metadata.append(("authorization", f"Bearer {token}"))
        self.timeout = timeout
        self.wait_for_ready = wait_for_ready
        self._info: Optional[ModelInfo] = None

    # -- plumbing ---------------------------------------------------------------------

    def _md(self, metadata: Optional[Metadata]) -> tuple[tuple[str, str], ...]:
        return tuple(self._metadata) + tuple(metadata or ())

    def _call(
        self,
        method: Any,
        request: Any,
        timeout: Optional[float],
        metadata: Optional[Metadata],
        keys: Optional[KeyMap] = None,
    ) -> Any:
        try:
            return method(
                request,
                timeout=self.timeout if timeout is None else timeout,
                metadata=self._md(metadata),
                wait_for_ready=self.wait_for_ready,
            )
        except grpc.RpcError as e:
            err = error_from_rpc(e)
            if keys is not None:
                err.key = keys.key_for(err.field)
            raise err from None

    def _cameras(self, timeout: Optional[float] = None) -> Sequence[str]:
        if self._info is None:
            self.info(timeout=timeout)
        assert self._info is not None
        return self._info.cameras

    def observation(self, obs: Mapping[str, Any]) -> tuple[Any, KeyMap]:
        """``obs`` as a proto ``Observation`` (with the model's camera names once known)."""
        return build_observation(obs, self._info.cameras if self._info else None)

    # -- RPCs -------------------------------------------------------------------------

    def info(self, *, timeout: Optional[float] = None, metadata: Optional[Metadata] = None) -> ModelInfo:
        """GetInfo: the model (type, cameras, dims, horizon, critic, calibration) and limits."""
        m = self._call(self._stub.GetInfo, pb.GetInfoRequest(), timeout, metadata)
        self._info = ModelInfo.from_pb(m)
        return self._info

    def health(self, service: str = SERVICE_NAME, *, timeout: Optional[float] = 5.0) -> str:
        """The gRPC health status: "SERVING", "NOT_SERVING" (loading / shutting down), ..."""
        try:
            data = self._health(_health_request(service), timeout=timeout, metadata=self._md(None))
        except grpc.RpcError as e:
            raise error_from_rpc(e) from None
        return _health_status(data)

    def wait_ready(self, timeout: float = 60.0, poll: float = 0.1) -> None:
        """Blocks until health says SERVING (the model is loaded and warmed up)."""
        deadline = time.monotonic() + timeout
        last: object = None
        while time.monotonic() < deadline:
            try:
                last = self.health(timeout=max(0.1, min(5.0, deadline - time.monotonic())))
                if last == "SERVING":
                    return
            except PolicyError as e:
                last = e
            time.sleep(poll)
        raise TimeoutError(f"{self.target} not SERVING after {timeout:g} s (last: {last})")

    def act(
        self,
        obs: Mapping[str, Any],
        mode: Union[str, int] = "auto",
        num_candidates: Optional[int] = None,
        seed: Optional[int] = None,
        timeout: Optional[float] = None,
        *,
        noise: Any = None,
        threshold: Optional[float] = None,
        percentile: Optional[float] = None,
        num_steps: Optional[int] = None,
        selector: Union[str, int, None] = None,
        symmetric: bool = False,
        keep_context: bool = False,
        sequence: int = 0,
        metadata: Optional[Metadata] = None,
    ) -> ActResult:
        """Act: one whole control step (prefill, the clutch, maybe a tournament).

        Returns the chosen chunk as float32 ``[horizon, action_dim]`` in robot units with
        the deliberation record and the server's timing. ``noise`` is float32
        ``[count, horizon, max_action_dim]`` (count 1 in "never", the candidates otherwise).
        """
        opts = ActOptions(
            mode=mode,
            num_candidates=num_candidates,
            threshold=threshold,
            percentile=percentile,
            num_steps=num_steps,
            selector=selector,
            symmetric=symmetric,
            seed=seed,
            noise=noise,
            keep_context=keep_context,
        )
        return self.act_with(obs, opts, timeout=timeout, sequence=sequence, metadata=metadata)

    def act_with(
        self,
        obs: Mapping[str, Any],
        options: ActOptions,
        *,
        timeout: Optional[float] = None,
        sequence: int = 0,
        metadata: Optional[Metadata] = None,
    ) -> ActResult:
        """``act`` with the options as an :class:`ActOptions`."""
        self._cameras(timeout)
        msg, keys = self.observation(obs)
        req = options.request(msg, sequence)
        return ActResult.from_pb(self._call(self._stub.Act, req, timeout, metadata, keys))

    def prefill(
        self, obs: Mapping[str, Any], *, timeout: Optional[float] = None, metadata: Optional[Metadata] = None
    ) -> PrefillResult:
        """Prefill: runs the VLM once over ``obs``; the context stays server-side."""
        self._cameras(timeout)
        msg, keys = self.observation(obs)
        r = self._call(self._stub.Prefill, pb.PrefillRequest(observation=msg), timeout, metadata, keys)
        return PrefillResult(r.context_id, r.expires_in_ms, r.prefix_tokens, Timing.from_pb(r.timing))

    def sample(
        self,
        context_id: str,
        num_samples: int = 2,
        *,
        num_steps: Optional[int] = None,
        seed: Optional[int] = None,
        noise: Any = None,
        timeout: Optional[float] = None,
        metadata: Optional[Metadata] = None,
    ) -> SampleResult:
        """Sample: ``num_samples`` chunks from a prefilled context in one batched pass.

        ``noise`` float32 ``[num_samples, horizon, max_action_dim]`` wins over ``seed``.
        """
        req = pb.SampleRequest(context_id=context_id, num_samples=int(num_samples), num_steps=int(num_steps or 0))
        if seed is not None:
            req.seed = int(seed)
        if noise is not None:
            req.noise.CopyFrom(noise_to_proto(noise))
        r = self._call(self._stub.Sample, req, timeout, metadata)
        if r.chunks:
            chunks = np.stack([chunk_array(c) for c in r.chunks])
        else:
            chunks = np.zeros((0, 0, 0), np.float32)
        return SampleResult(chunks, r.uncertainty, Timing.from_pb(r.timing))

    def compare(
        self,
        context_id: str,
        pairs: Union[Iterable[tuple[Any, Any]], np.ndarray],
        *,
        symmetric: bool = False,
        timeout: Optional[float] = None,
        metadata: Optional[Metadata] = None,
    ) -> np.ndarray:
        """Compare: the critic's p(a > b) for each pair, float32 ``[P]``.

        ``pairs``: ``(a, b)`` tuples of chunks ``[horizon, action_dim]`` in robot units, or
        one array ``[P, 2, horizon, action_dim]``. Needs ``serve --critic``.
        """
        msgs = []
        for k, pair in enumerate(pairs):
            a, b = pair[0], pair[1]
            msgs.append(pb.ChunkPair(a=chunk_to_proto(a, f"pairs[{k}].a"), b=chunk_to_proto(b, f"pairs[{k}].b")))
        req = pb.CompareRequest(context_id=context_id, pairs=msgs, symmetric=bool(symmetric))
        r = self._call(self._stub.Compare, req, timeout, metadata)
        return np.asarray(list(r.p), dtype=np.float32)

    def release(
        self, context_id: str, *, timeout: Optional[float] = None, metadata: Optional[Metadata] = None
    ) -> None:
        """Release: frees a context now (they also expire after ``ModelInfo.context_ttl_ms``)."""
        self._call(self._stub.Release, pb.ReleaseRequest(context_id=context_id), timeout, metadata)

    def session(
        self,
        control_hz: float = 10.0,
        mode: Union[str, int] = "auto",
        rtc: bool = False,
        **kwargs: Any,
    ) -> "Session":
        """A robot session on one ``Control`` stream; see :class:`~vla_attc_client.Session`."""
        from .session import Session

        return Session(self, control_hz=control_hz, mode=mode, rtc=rtc, **kwargs)

    # -- lifetime ---------------------------------------------------------------------

    def close(self) -> None:
        """Closes the channel (open sessions end with it)."""
        self._channel.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        auth = ", token=***" if any(k == "authorization" for k, _ in self._metadata) else ""
        return f"PolicyClient({self.target!r}{', tls' if self._secure else ''}{auth})"

