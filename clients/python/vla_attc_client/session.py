"""``Session``: a robot loop on one ``Control`` stream, run in a background thread.

Data flow::

    robot thread                     session thread(s)                       server
    observe(obs) ─▶ one-slot mailbox ─▶ request iterator ─▶ Control stream ─▶ newest wins
    next_action() ◀─ action queue   ◀─ each answer replaces the queue   ◀── ActResponse

* ``observe`` converts the observation (client-side checks raise here), stamps it with the
  next sequence number and puts it in a one-slot mailbox; it never blocks on the network.
  An observation still unsent when a newer one comes is dropped (``stats().dropped``); the
  server drops the ones it could not serve in time (``stats().superseded``, its count).
* every answer replaces the action queue with the chunk's actions in order (robot units);
  ``next_action`` pops one, or returns None when the queue ran dry.
* a step the server refused comes back in-band: counted in ``stats().errors``, kept as
  ``last_error`` (a :class:`~vla_attc_client.PolicyError` naming the field), logged, passed
  to ``on_error``; the stream goes on.
* when the stream breaks (server restart, network), the session opens a new one after an
  exponential backoff with jitter and goes on; the newest observation that was sent but
  not answered is sent again.
* real-time chunking (``rtc=True``, docs/RTC.md): each observation carries the unexecuted
  rest of the current chunk (the left-over, robot units) as ``rtc.prev_chunk`` and a delay
  d = ceil(max of the last 100 observe-to-answer latencies * control_hz), clamped to the
  left-over (the server estimates it from its own latencies before the first answer). The
  server pulls the new chunk towards the left-over; on the answer the queue drops the actions
  the robot consumed since that observation, as LeRobot's ``ActionQueue`` does. With no
  left-over (the first step, or the queue ran dry) the step is sent without ``rtc``. The left-over
  is sent explicitly rather than left to the stream's memory: the server's last answer may
  still be on its way to the client when the next observation leaves.
"""

from __future__ import annotations

import itertools
import logging
import math
import random
import threading
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Iterator, Optional, Union

import grpc
import numpy as np

from ._pb import policy_pb2 as pb
from .errors import PolicyError, error_from_code, error_from_rpc
from .observation import KeyMap, chunk_to_proto
from .results import RTC_SCHEDULES, ActResult, SessionStats

if TYPE_CHECKING:
    from .client import PolicyClient

__all__ = ["Session", "ActionQueue"]

log = logging.getLogger("vla_attc_client")

_LATENCY_WINDOW = 4096
#: The latencies the RTC delay is estimated from (LeRobot's ``LatencyTracker`` window).
_RTC_DELAY_WINDOW = 100


class ActionQueue:
    """The actions left to execute (not thread-safe; the session locks around it).

    Without RTC each chunk replaces the queue whole. ``replace(actions, delay)`` drops the
    first ``delay`` actions (the ones whose time passed while the chunk was computed: with
    RTC, LeRobot's ``ActionQueue._replace_actions_queue``); ``left_over()`` is the rest of the
    current chunk not executed yet (RTC's ``prev_chunk_left_over``).
    """

    def __init__(self) -> None:
        self._actions: Optional[np.ndarray] = None
        self._index = 0
        #: Actions handed out since the session began (the clock of the delays).
        self.consumed = 0

    def replace(self, actions: np.ndarray, delay: int = 0) -> None:
        self._actions = actions[delay:]
        self._index = 0

    def pop(self) -> Optional[np.ndarray]:
        if self._actions is None or self._index >= len(self._actions):
            return None
        a = self._actions[self._index]
        self._index += 1
        self.consumed += 1
        return a.copy()

    def left_over(self) -> Optional[np.ndarray]:
        if self._actions is None:
            return None
        return self._actions[self._index:]

    def __len__(self) -> int:
        return 0 if self._actions is None else len(self._actions) - self._index


@dataclass
class _Pending:
    sequence: int
    request: Any
    keys: KeyMap
    observed_at: float
    #: ActionQueue.consumed when observed: with RTC, the delay is consumed-now minus this.
    consumed_at: int


class _Stream:
    """One Control call; ``done`` (set under the session lock) stops its request iterator."""

    def __init__(self) -> None:
        self.done = False
        self.call: Any = None


class Session:
    """A robot session: ``observe`` observations, ``next_action`` actions.

    Made by :meth:`PolicyClient.session`; the keyword arguments are the clutch options of
    :class:`~vla_attc_client.ActOptions` (``num_candidates``, ``threshold``, ``percentile``,
    ``num_steps``, ``selector``, ``symmetric``, ``seed``, ``keep_context``) plus:

    Args:
        control_hz: the robot's control rate. It is not used to pace anything (the robot
            calls ``next_action`` at its own rate); it turns latencies into control steps
            (``latency_steps``) and sizes RTC's delay.
        rtc: real-time chunking: send the left-over, drop the delayed actions (see above).
        rtc_execution_horizon: how far into the new chunk the left-over guides. None (the
            default): all of it; past this many steps nothing pulls, so keep it above the
            delay (LeRobot's default 10 suits delays of a few steps).
        rtc_schedule: the prefix weights, "linear" (default), "exp", "ones" or "zeros".
        rtc_max_guidance_weight: the cap of the guidance weight (None = the server's, 10).
        reconnect: open a new stream when one breaks (default True).
        backoff_initial, backoff_max: seconds; the wait before reconnect attempt k is
            ``min(backoff_max, backoff_initial * 2**k)`` times a random factor in [0.5, 1].
        on_error: called (in the session thread) with each in-band step error and each
            stream break, a :class:`PolicyError`.
        on_result: called (in the session thread) with each answer, an :class:`ActResult`,
            after the queue was replaced.
        resend: send the newest unanswered observation again after a reconnect (default True).
    """

    def __init__(
        self,
        client: "PolicyClient",
        *,
        control_hz: float = 10.0,
        mode: Union[str, int] = "auto",
        rtc: bool = False,
        rtc_execution_horizon: Optional[int] = None,
        rtc_schedule: str = "linear",
        rtc_max_guidance_weight: Optional[float] = None,
        reconnect: bool = True,
        backoff_initial: float = 0.05,
        backoff_max: float = 2.0,
        on_error: Optional[Callable[[PolicyError], None]] = None,
        on_result: Optional[Callable[[ActResult], None]] = None,
        resend: bool = True,
        metadata: Any = None,
        **clutch: Any,
    ) -> None:
        from .client import ActOptions

        if rtc_schedule not in RTC_SCHEDULES:
            raise ValueError(f"rtc_schedule must be one of {sorted(RTC_SCHEDULES)}, got {rtc_schedule!r}")
        if rtc_execution_horizon is not None and not (
            isinstance(rtc_execution_horizon, int) and rtc_execution_horizon >= 1
        ):
            raise ValueError(f"rtc_execution_horizon must be None or an int >= 1, got {rtc_execution_horizon!r}")
        self._rtc_settings = (rtc_execution_horizon, RTC_SCHEDULES[rtc_schedule], rtc_max_guidance_weight)
        if not (control_hz > 0 and math.isfinite(control_hz)):
            raise ValueError(f"control_hz must be a positive number, got {control_hz!r}")
        self.control_hz = float(control_hz)
        self.rtc = bool(rtc)
        self.options = ActOptions(mode=mode, **clutch)
        self.options.clutch()  # bad mode / selector names fail here, not in the thread
        self._client = client
        self._metadata = client._md(metadata)
        self._reconnect = reconnect
        self._backoff_initial = backoff_initial
        self._backoff_max = backoff_max
        self._on_error = on_error
        self._on_result = on_result
        self._resend = resend

        self._cv = threading.Condition()
        self._mailbox: Optional[_Pending] = None
        self._inflight: dict[int, _Pending] = {}
        self._queue = ActionQueue()
        self._seq = 0
        self._closed = False
        self._wake = threading.Event()
        self._stream: Optional[_Stream] = None
        # Counters (under _cv).
        self._observed = 0
        self._answered = 0
        self._superseded_done = 0  # summed over finished streams
        self._superseded_stream = 0  # the current stream's running count
        self._dropped = 0
        self._errors = 0
        self._lost = 0
        self._reconnects = 0
        self._deliberated = 0
        self._queue_empty = 0
        self._latencies: deque[float] = deque(maxlen=_LATENCY_WINDOW)
        self._done_seq = 0  # the newest sequence answered (actions or error)
        self.last_result: Optional[ActResult] = None
        self.last_error: Optional[PolicyError] = None

        self._thread = threading.Thread(target=self._run, name="vla-attc-session", daemon=True)
        self._thread.start()

    # -- the robot's side -------------------------------------------------------------

    def observe(self, obs: Mapping[str, Any], *, seed: Optional[int] = None, noise: Any = None) -> int:
        """Hands the newest observation to the session; returns its sequence number.

        Never waits for the network: the observation replaces any older one not sent yet.
        Client-side problems (an unknown key, an image that is not RGB) raise here.
        ``seed`` / ``noise`` override the session's for this step.
        """
        msg, keys = self._client.observation(obs)
        with self._cv:
            if self._closed:
                raise RuntimeError("the session is closed")
            self._seq += 1
            seq = self._seq
            req = self.options.request(msg, seq, seed=seed, noise=noise)
            if self.rtc:
                self._attach_rtc(req)
            if self._mailbox is not None:
                self._dropped += 1
            self._mailbox = _Pending(seq, req, keys, time.monotonic(), self._queue.consumed)
            self._observed += 1
            self._cv.notify_all()
        return seq

    def _attach_rtc(self, req: Any) -> None:
        """Under the lock: the left-over and the delay estimate onto an ``ActRequest``."""
        left = self._queue.left_over()
        if left is None or len(left) == 0:
            return  # nothing to continue: an unguided step, as LeRobot without a left-over
        horizon, schedule, max_w = self._rtc_settings
        rtc = req.rtc
        rtc.prev_chunk.CopyFrom(chunk_to_proto(left, "rtc.prev_chunk"))
        rtc.control_period_s = 1.0 / self.control_hz
        rtc.execution_horizon = len(left) if horizon is None else horizon
        rtc.schedule = schedule
        if max_w is not None:
            rtc.max_guidance_weight = float(max_w)
        if self._latencies:
            worst = max(itertools.islice(reversed(self._latencies), _RTC_DELAY_WINDOW))
            rtc.inference_delay = min(len(left), math.ceil(worst * self.control_hz))

    def next_action(self) -> Optional[np.ndarray]:
        """The next action, float32 ``[action_dim]`` in robot units; None when the queue is dry."""
        with self._cv:
            a = self._queue.pop()
            if a is None:
                self._queue_empty += 1
            return a

    def queue_size(self) -> int:
        """Actions left in the queue."""
        with self._cv:
            return len(self._queue)

    def wait(self, sequence: Optional[int] = None, timeout: Optional[float] = None) -> bool:
        """Blocks until observation ``sequence`` (default: the newest observed) or a newer one
        has been answered (with actions or an error); False on timeout."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cv:
            want = self._seq if sequence is None else sequence
            while self._done_seq < want:
                if self._closed and not self._thread.is_alive():
                    return False
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._cv.wait(0.1 if left is None else min(0.1, left))
            return True

    def stats(self) -> SessionStats:
        """Counts so far; see :class:`~vla_attc_client.SessionStats`."""
        with self._cv:
            lat = np.asarray(self._latencies, dtype=np.float64) * 1e3
            p50 = float(np.percentile(lat, 50)) if lat.size else math.nan
            p99 = float(np.percentile(lat, 99)) if lat.size else math.nan
            return SessionStats(
                observed=self._observed,
                answered=self._answered,
                superseded=self._superseded_done + self._superseded_stream,
                dropped=self._dropped,
                errors=self._errors,
                lost=self._lost,
                reconnects=self._reconnects,
                latency_p50_ms=p50,
                latency_p99_ms=p99,
                deliberation_rate=self._deliberated / self._answered if self._answered else 0.0,
                queue_empty=self._queue_empty,
            )

    def latency_steps(self) -> float:
        """The median observe-to-answer latency in control steps (``control_hz``)."""
        return self.stats().latency_p50_ms * 1e-3 * self.control_hz

    def close(self, timeout: float = 5.0) -> None:
        """Ends the session: half-closes the stream (the server finishes its step in
        flight), waits up to ``timeout`` seconds for the stream to end, then cancels it."""
        with self._cv:
            if self._closed:
                return
            self._closed = True
            if self._mailbox is not None:
                self._dropped += 1
                self._mailbox = None
            stream = self._stream
            self._cv.notify_all()
        self._wake.set()
        self._thread.join(timeout)
        if self._thread.is_alive():
            if stream is not None and stream.call is not None:
                stream.call.cancel()
            self._thread.join(2.0)

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "Session":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the session thread -----------------------------------------------------------

    def _requests(self, stream: _Stream) -> Iterator[Any]:
        """The stream's requests: the mailbox's newest, as they come; ends on close."""
        while True:
            with self._cv:
                while self._mailbox is None and not self._closed and not stream.done:
                    self._cv.wait(0.1)
                if stream.done or self._closed:
                    return
                p = self._mailbox
                assert p is not None
                self._mailbox = None
                self._inflight[p.sequence] = p
            yield p.request

    def _run(self) -> None:
        backoff = self._backoff_initial
        stub = self._client._stub
        if self._client._info is None:
            # The camera names let ``observe`` check keys on the client; without them the
            # server checks (in-band). Best effort: the stream below retries on its own.
            try:
                self._client.info(timeout=5.0)
            except PolicyError:
                pass
        while True:
            stream = _Stream()
            with self._cv:
                if self._closed:
                    return
                self._stream = stream
            broke: Optional[grpc.RpcError] = None
            try:
                stream.call = stub.Control(self._requests(stream), metadata=self._metadata, wait_for_ready=True)
                for resp in stream.call:
                    self._on_response(resp)
                    backoff = self._backoff_initial
            except grpc.RpcError as e:
                broke = e
            except Exception:  # pragma: no cover - a bug; keep the robot's session going
                log.exception("vla-attc session: unexpected error on the Control stream")
                broke = None
            with self._cv:
                stream.done = True
                self._end_stream()
                closed = self._closed
                self._cv.notify_all()
            if closed:
                return
            err = error_from_rpc(broke) if broke is not None else None
            if err is not None:
                self.last_error = err
                log.warning(
                    "vla-attc session: the Control stream broke (%s)%s",
                    err,
                    "; reconnecting" if self._reconnect else "; not reconnecting (reconnect=False)",
                )
                self._report(err)
            if not self._reconnect:
                with self._cv:
                    self._closed = True
                    self._cv.notify_all()
                return
            with self._cv:
                self._reconnects += 1
            delay = min(self._backoff_max, backoff) * random.uniform(0.5, 1.0)
            backoff = min(self._backoff_max, backoff * 2)
            if self._wake.wait(delay):
                return

    def _end_stream(self) -> None:
        """Under the lock, after a stream ended: its unanswered observations are lost or resent."""
        self._superseded_done += self._superseded_stream
        self._superseded_stream = 0
        if not self._inflight:
            return
        pending = sorted(self._inflight.values(), key=lambda p: p.sequence)
        self._inflight.clear()
        newest = pending[-1]
        if self._resend and not self._closed and self._mailbox is None:
            self._mailbox = newest
            pending = pending[:-1]
        self._lost += len(pending)

    def _on_response(self, resp: Any) -> None:
        now = time.monotonic()
        err: Optional[PolicyError] = None
        result: Optional[ActResult] = None
        with self._cv:
            p = self._inflight.pop(resp.sequence, None)
            # Older unanswered ones were superseded on the server (its count says how many).
            for seq in [s for s in self._inflight if s < resp.sequence]:
                del self._inflight[seq]
            self._superseded_stream = resp.superseded
            if resp.HasField("error"):
                keys = p.keys if p is not None else KeyMap()
                err = error_from_code(resp.error.code, resp.error.message)
                err.key = keys.key_for(err.field)
                self._errors += 1
                self.last_error = err
            else:
                result = ActResult.from_pb(resp)
                # Without RTC the chunk replaces the queue whole; with RTC its first actions
                # stand for the time the robot went on meanwhile: drop as many as it consumed
                # since the observation (LeRobot's ActionQueue._replace_actions_queue).
                delay = self._queue.consumed - p.consumed_at if self.rtc and p is not None else 0
                self._queue.replace(result.actions, delay)
                self.last_result = result
                self._answered += 1
                self._deliberated += int(result.deliberation.triggered)
                if p is not None:
                    self._latencies.append(now - p.observed_at)
        # The callbacks run outside the lock (observe never waits for them), and before
        # `wait` sees the step answered.
        if err is not None:
            log.warning("vla-attc session: step %d refused: %s", resp.sequence, err)
            self._report(err)
        if result is not None and self._on_result is not None:
            try:
                self._on_result(result)
            except Exception:  # pragma: no cover - the user's callback
                log.exception("vla-attc session: on_result raised")
        with self._cv:
            self._done_seq = max(self._done_seq, resp.sequence)
            self._cv.notify_all()

    def _report(self, err: PolicyError) -> None:
        if self._on_error is not None:
            try:
                self._on_error(err)
            except Exception:  # pragma: no cover - the user's callback
                log.exception("vla-attc session: on_error raised")

    def __repr__(self) -> str:
        s = self.stats()
        return (
            f"Session({self._client.target!r}, answered={s.answered}, superseded={s.superseded}, "
            f"errors={s.errors}, reconnects={s.reconnects}{', closed' if self._closed else ''})"
        )
