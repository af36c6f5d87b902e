"""Result types: frozen dataclasses made from the server's answers, actions as numpy."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

from ._pb import policy_pb2 as pb

__all__ = [
    "Timing",
    "Deliberation",
    "Clutch",
    "ModelInfo",
    "ActResult",
    "PrefillResult",
    "SampleResult",
    "SessionStats",
    "RtcReport",
    "MODES",
    "RTC_SCHEDULES",
    "SELECTORS",
]

# Names accepted for `mode` and `selector`, and the proto values they stand for.
MODES: dict[str, int] = {
    "auto": pb.CLUTCH_MODE_AUTO,
    "never": pb.CLUTCH_MODE_NEVER,
    "always": pb.CLUTCH_MODE_ALWAYS,
}
SELECTORS: dict[str, int] = {
    "default": pb.SELECTOR_DEFAULT,
    "critic": pb.SELECTOR_CRITIC,
    "medoid": pb.SELECTOR_MEDOID,
}
RTC_SCHEDULES: dict[str, int] = {
    "linear": pb.RTC_SCHEDULE_LINEAR,
    "zeros": pb.RTC_SCHEDULE_ZEROS,
    "ones": pb.RTC_SCHEDULE_ONES,
    "exp": pb.RTC_SCHEDULE_EXP,
}
_MODE_NAMES = {v: k for k, v in MODES.items()}
_SELECTOR_NAMES = {v: k for k, v in SELECTORS.items()}


def mode_name(value: int) -> str:
    return _MODE_NAMES.get(value, str(value))


def selector_name(value: int) -> str:
    return _SELECTOR_NAMES.get(value, str(value))


@dataclass(frozen=True)
class Timing:
    """Where the server's time went, in microseconds."""

    queue_us: int = 0
    prefill_us: int = 0
    sample_us: int = 0
    critic_us: int = 0
    total_us: int = 0

    @classmethod
    def from_pb(cls, t: Any) -> "Timing":
        return cls(t.queue_us, t.prefill_us, t.sample_us, t.critic_us, t.total_us)


@dataclass(frozen=True)
class Deliberation:
    """What the clutch did on one step."""

    triggered: bool
    #: DTW distance of the first two samples (0 with one sample).
    uncertainty: float
    threshold: float
    candidates: int
    rounds: int
    comparisons: int
    #: Index of the chosen candidate.
    winner: int
    #: "default", "critic" or "medoid".
    selector: str

    @classmethod
    def from_pb(cls, d: Any) -> "Deliberation":
        return cls(
            triggered=d.triggered,
            uncertainty=d.uncertainty,
            threshold=d.threshold,
            candidates=d.candidates,
            rounds=d.rounds,
            comparisons=d.comparisons,
            winner=d.winner,
            selector=selector_name(d.selector),
        )


@dataclass(frozen=True)
class Clutch:
    """Clutch settings (the server's defaults in :attr:`ModelInfo.default_clutch`)."""

    mode: str
    threshold: Optional[float]
    percentile: Optional[float]
    num_candidates: int
    num_steps: int
    selector: str
    symmetric: bool

    @classmethod
    def from_pb(cls, c: Any) -> "Clutch":
        return cls(
            mode=mode_name(c.mode),
            threshold=c.threshold if c.HasField("threshold") else None,
            percentile=c.percentile if c.HasField("percentile") else None,
            num_candidates=c.num_candidates,
            num_steps=c.num_steps,
            selector=selector_name(c.selector),
            symmetric=c.symmetric,
        )


@dataclass(frozen=True)
class ModelInfo:
    """What the served model is (GetInfo) and the limits the server enforces."""

    model_type: str
    cameras: tuple[str, ...]
    state_dim: int
    action_dim: int
    horizon: int
    #: Padded action dim: the last axis of explicit noise.
    max_action_dim: int
    default_steps: int
    image_size: int
    critic_loaded: bool
    calibration_loaded: bool
    default_clutch: Clutch
    max_candidates: int
    max_samples: int
    max_steps: int
    max_image_side: int
    max_instruction_bytes: int
    vocab_size: int
    max_message_bytes: int
    context_ttl_ms: int

    @classmethod
    def from_pb(cls, m: Any) -> "ModelInfo":
        return cls(
            model_type=m.model_type,
            cameras=tuple(m.cameras),
            state_dim=m.state_dim,
            action_dim=m.action_dim,
            horizon=m.horizon,
            max_action_dim=m.max_action_dim,
            default_steps=m.default_steps,
            image_size=m.image_size,
            critic_loaded=m.critic_loaded,
            calibration_loaded=m.calibration_loaded,
            default_clutch=Clutch.from_pb(m.default_clutch),
            max_candidates=m.max_candidates,
            max_samples=m.max_samples,
            max_steps=m.max_steps,
            max_image_side=m.max_image_side,
            max_instruction_bytes=m.max_instruction_bytes,
            vocab_size=m.vocab_size,
            max_message_bytes=m.max_message_bytes,
            context_ttl_ms=m.context_ttl_ms,
        )


def chunk_array(c: Any) -> np.ndarray:
    """A proto ``Chunk`` as float32 ``[horizon, action_dim]`` (exact: the wire is f32)."""
    values = np.fromiter(c.values, dtype=np.float32, count=len(c.values))
    return values.reshape(c.horizon, c.action_dim)


@dataclass(frozen=True)
class RtcReport:
    """What real-time chunking did for one answer."""

    #: False when the step was answered unguided; ``reason`` says why.
    guided: bool
    #: The d used: the robot executed that many actions while the chunk was computed.
    inference_delay: int
    #: The execution horizon used, after clamping to the left-over.
    execution_horizon: int
    #: Steps of the left-over the guidance read.
    left_over: int
    reason: str

    @classmethod
    def from_pb(cls, r: Any) -> "RtcReport":
        return cls(r.guided, r.inference_delay, r.execution_horizon, r.left_over, r.reason)


@dataclass(frozen=True)
class ActResult:
    """One served step: the chosen chunk and how it was chosen."""

    #: float32 ``[horizon, action_dim]``, robot units (unnormalized), in time order.
    actions: np.ndarray
    deliberation: Deliberation
    timing: Timing
    #: The request's sequence (Control), else 0.
    sequence: int = 0
    #: Control only: the stream's running count of superseded observations.
    superseded: int = 0
    #: The kept prefix context (``keep_context=True``), else None.
    context_id: Optional[str] = None
    #: The request asked for real-time chunking: what it did; else None.
    rtc: Optional[RtcReport] = None

    @classmethod
    def from_pb(cls, r: Any) -> "ActResult":
        return cls(
            actions=chunk_array(r.chunk),
            deliberation=Deliberation.from_pb(r.deliberation),
            timing=Timing.from_pb(r.timing),
            sequence=r.sequence,
            superseded=r.superseded,
            context_id=r.context_id or None,
            rtc=RtcReport.from_pb(r.rtc) if r.HasField("rtc") else None,
        )


@dataclass(frozen=True)
class PrefillResult:
    """A prefilled context kept server-side for :meth:`PolicyClient.sample` / ``compare``."""

    context_id: str
    expires_in_ms: int
    #: Valid prefix tokens (image tokens of the present cameras + text tokens).
    prefix_tokens: int
    timing: Timing


@dataclass(frozen=True)
class SampleResult:
    """Chunks drawn from one context."""

    #: float32 ``[num_samples, horizon, action_dim]``, robot units.
    chunks: np.ndarray
    #: DTW of the first two chunks on the normalized actions (0 with one sample).
    uncertainty: float
    timing: Timing


@dataclass(frozen=True)
class SessionStats:
    """Counts of a :class:`~vla_attc_client.Session` so far (all its streams together).

    Every observation handed to ``observe`` ends up in exactly one of ``answered``,
    ``superseded``, ``dropped``, ``errors`` or ``lost`` (or is still pending).
    """

    #: Observations handed to ``observe``.
    observed: int
    #: Observations answered with actions.
    answered: int
    #: Dropped by the server for a newer one (the server's count, summed over streams).
    superseded: int
    #: Replaced in the client's one-slot mailbox before they were sent.
    dropped: int
    #: Observations answered with an in-band error (``last_error`` has the newest).
    errors: int
    #: Sent on a stream that broke before answering them (and not re-sent).
    lost: int
    #: Streams opened again after one broke.
    reconnects: int
    #: Observe-to-answer latency, milliseconds (NaN before the first answer).
    latency_p50_ms: float
    latency_p99_ms: float
    #: Fraction of answered steps that deliberated.
    deliberation_rate: float
    #: Times ``next_action`` found the queue empty.
    queue_empty: int
