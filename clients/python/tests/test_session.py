"""Session: one Control stream in a background thread, the newest observation wins, each
answer replaces the action queue, in-band errors, reconnect after a server restart."""

from __future__ import annotations

import math
import threading
import time
from typing import Iterator

import numpy as np
import pytest
from _util import lerobot_obs, short_obs
from conftest import TINY_PI0, Server

from vla_attc_client import ActResult, InvalidArgument, NotFound, PolicyClient


def until(what: str, cond, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, f"timed out: {what}"
        time.sleep(0.02)


def test_answers_fill_the_queue_in_order_and_match_act(demo: PolicyClient) -> None:
    info = demo.info()
    obs1, obs2 = lerobot_obs(info, k=1), short_obs(info, k=2)
    want1 = demo.act(obs1, mode="never", seed=31, num_steps=2).actions
    want2 = demo.act(obs2, mode="never", seed=32, num_steps=2).actions
    with demo.session(control_hz=10, mode="never", num_steps=2) as s:
        assert s.next_action() is None  # nothing answered yet
        seq1 = s.observe(obs1, seed=31)
        assert s.wait(seq1, timeout=60)
        assert s.last_result is not None and s.last_result.sequence == seq1
        assert s.queue_size() == info.horizon
        got = [s.next_action() for _ in range(3)]
        for a, w in zip(got, want1[:3]):
            assert a is not None and a.dtype == np.float32 and a.shape == (info.action_dim,)
            assert a.tobytes() == w.tobytes()
        assert s.queue_size() == info.horizon - 3
        seq2 = s.observe(obs2, seed=32)
        assert seq2 == seq1 + 1
        assert s.wait(seq2, timeout=60)
        assert s.queue_size() == info.horizon  # replaced, not appended
        rest = [s.next_action() for _ in range(info.horizon)]
        assert np.stack(rest).tobytes() == want2.tobytes()
        assert s.next_action() is None  # ran dry
        st = s.stats()
    assert st.answered == 2 and st.errors == 0 and st.superseded == 0 and st.dropped == 0
    assert st.queue_empty == 2
    assert st.latency_p50_ms > 0 and st.latency_p99_ms >= st.latency_p50_ms
    assert st.deliberation_rate == 0.0


def test_fast_observe_loop_is_superseded_in_order(demo: PolicyClient) -> None:
    """Observations at 200 Hz against slow steps: answers come in order, the newest is always
    served, and every observation is answered, superseded (server) or dropped (client)."""
    info = demo.info()
    answered: list[int] = []
    lock = threading.Lock()

    def on_result(r: ActResult) -> None:
        with lock:
            answered.append(r.sequence)

    sent = 40
    with demo.session(control_hz=200, mode="never", num_steps=2, on_result=on_result) as s:
        seqs = [s.observe(lerobot_obs(info, k=i), seed=i) for i in range(1, 2)]
        for i in range(2, sent + 1):
            time.sleep(0.005)
            seqs.append(s.observe(lerobot_obs(info, k=i), seed=i))
        assert seqs == list(range(1, sent + 1))
        assert s.wait(sent, timeout=120)
        st = s.stats()
        last = s.last_result
    assert answered == sorted(answered) and len(set(answered)) == len(answered), answered
    assert answered[-1] == sent and last is not None and last.sequence == sent
    assert st.errors == 0 and st.lost == 0 and st.reconnects == 0
    assert st.answered == len(answered)
    assert st.answered + st.superseded + st.dropped == sent, st
    assert st.superseded >= 1, st
    assert last.superseded == st.superseded
    assert st.deliberation_rate == 0.0


def test_an_in_band_error_names_the_field_and_the_stream_goes_on(tiny: PolicyClient) -> None:
    info = tiny.info()
    errors = []
    with tiny.session(mode="never", num_steps=1, on_error=errors.append) as s:
        bad = lerobot_obs(info)
        bad["observation.state"] = np.zeros(2, np.float32)
        seq = s.observe(bad)
        assert s.wait(seq, timeout=60)
        assert s.next_action() is None
        err = s.last_error
        assert isinstance(err, InvalidArgument)
        assert err.field == "observation.state" and err.key == "observation.state"
        assert errors == [err]
        seq = s.observe(lerobot_obs(info))
        assert s.wait(seq, timeout=60)
        assert s.next_action() is not None
        st = s.stats()
    assert (st.errors, st.answered) == (1, 1)


def test_client_side_errors_raise_from_observe(tiny: PolicyClient) -> None:
    info = tiny.info()
    with tiny.session(mode="never") as s:
        with pytest.raises(InvalidArgument, match="unknown key"):
            s.observe(dict(lerobot_obs(info), wrist=np.zeros((4, 4, 3), np.uint8)))
        assert s.stats().observed == 0


def test_rtc_sends_the_left_over_and_drops_the_delayed_actions(demo: PolicyClient) -> None:
    info = demo.info()
    obs = lerobot_obs(info, k=1)
    unguided = demo.act(obs, mode="never", seed=42).actions
    with demo.session(control_hz=10, mode="never", rtc=True) as s:
        seq1 = s.observe(obs, seed=41)
        assert s.wait(seq1, timeout=60)
        first = s.last_result
        assert first is not None and first.rtc is None  # no left-over yet: sent without rtc
        assert s.queue_size() == info.horizon
        for _ in range(3):
            assert s.next_action() is not None
        latency_s = s.stats().latency_p99_ms * 1e-3  # the one answer so far
        seq2 = s.observe(obs, seed=42)
        # Consumed while the chunk is computed: dropped from the new chunk's front (or, if
        # the answer came first, popped from it): the queue is the new chunk minus one.
        assert s.next_action() is not None
        assert s.wait(seq2, timeout=60)
        r = s.last_result
        assert r is not None and r.sequence == seq2
        assert r.rtc is not None and r.rtc.guided and r.rtc.reason == ""
        assert r.rtc.left_over == info.horizon - 3
        assert r.rtc.execution_horizon == info.horizon - 3  # all of the left-over
        assert r.rtc.inference_delay == min(info.horizon - 3, math.ceil(latency_s * 10))
        assert s.queue_size() == info.horizon - 1
    # Same seed, same observation: the guidance is what changed the chunk.
    assert r.actions.shape == unguided.shape and not np.array_equal(r.actions, unguided)


def test_bad_options_fail_at_once(demo: PolicyClient) -> None:
    with pytest.raises(InvalidArgument, match="selector"):
        demo.session(selector="best")
    with pytest.raises(ValueError, match="control_hz"):
        demo.session(control_hz=0)
    with pytest.raises(ValueError, match="rtc_schedule"):
        demo.session(rtc=True, rtc_schedule="cubic")


def test_close_is_clean_and_final(demo: PolicyClient) -> None:
    info = demo.info()
    s = demo.session(mode="never")
    s.observe(lerobot_obs(info))
    s.close()
    assert s.closed and not s._thread.is_alive()
    with pytest.raises(RuntimeError, match="closed"):
        s.observe(lerobot_obs(info))
    s.close()  # twice is fine


@pytest.fixture(scope="module")
def restartable() -> Iterator[Server]:
    s = Server("--model", str(TINY_PI0), "--default-threshold", "1000000", name="restart").start()
    try:
        yield s
    finally:
        s.cleanup()


@pytest.mark.parametrize("how", ["kill", "sigterm"])
def test_reconnects_after_a_server_restart(restartable: Server, how: str) -> None:
    """The server dies (SIGKILL) or shuts down (SIGTERM: the stream ends with UNAVAILABLE),
    a new one comes up on the same port, and the session goes on answering."""
    c = restartable.client()
    info = c.info()
    with c.session(control_hz=20, mode="auto", num_steps=1, backoff_max=0.5) as s:
        assert s.wait(s.observe(lerobot_obs(info, k=1)), timeout=60)
        before = s.stats().answered
        port = restartable.port
        if how == "kill":
            restartable.kill()
        else:
            restartable.stop()
        # The robot keeps observing while the server is away.
        for k in range(5):
            s.observe(lerobot_obs(info, k=k))
            time.sleep(0.05)
        restartable.start(listen=f"127.0.0.1:{port}")
        assert restartable.port == port
        deadline = time.monotonic() + 60
        while s.stats().answered <= before:
            assert time.monotonic() < deadline, f"the session never answered again: {s.stats()}"
            s.observe(lerobot_obs(info, k=9))
            time.sleep(0.1)
        seq = s.observe(lerobot_obs(info, k=10))
        assert s.wait(seq, timeout=60)
        st = s.stats()
    assert st.reconnects >= 1, st
    assert st.answered > before
    # Every observation is accounted for once the newest was answered.
    assert st.observed == st.answered + st.superseded + st.dropped + st.errors + st.lost, st
    c.close()


def test_keep_context_on_a_stream_keeps_the_two_newest(demo: PolicyClient) -> None:
    info = demo.info()
    ids: list[str] = []
    with demo.session(mode="never", num_steps=1, keep_context=True, on_result=lambda r: ids.append(r.context_id)) as s:
        for k in range(3):
            assert s.wait(s.observe(lerobot_obs(info, k=k)), timeout=60)
        assert len(ids) == 3 and all(ids) and len(set(ids)) == 3
        with pytest.raises(NotFound):
            demo.sample(ids[0], 1, num_steps=1)  # released when the third came
        assert demo.sample(ids[2], 1, num_steps=1).chunks.shape == (1, info.horizon, info.action_dim)
    with pytest.raises(NotFound):
        demo.sample(ids[2], 1, num_steps=1)  # all freed when the stream ended
