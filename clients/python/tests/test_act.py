"""Act, Prefill / Sample / Compare / Release and the observation formats, against the real
server: the demo model and the LeRobot fixture checkpoint tiny_pi0."""

from __future__ import annotations

import numpy as np
import pytest
from _util import TASK, encode, lerobot_obs, raw_observation, raw_stub, short_obs

from vla_attc_client import ActResult, NotFound, PolicyClient
from vla_attc_client._pb import policy_pb2 as pb


def check_result(r: ActResult, info) -> None:
    assert isinstance(r.actions, np.ndarray)
    assert r.actions.dtype == np.float32
    assert r.actions.shape == (info.horizon, info.action_dim)
    assert np.isfinite(r.actions).all()
    assert r.timing.total_us > 0


def test_info_demo(demo: PolicyClient) -> None:
    info = demo.info()
    assert info.model_type in ("pi0", "pi05")
    assert len(info.cameras) >= 1
    assert info.state_dim > 0 and info.action_dim > 0 and info.horizon > 0
    assert info.max_action_dim == 32
    assert info.critic_loaded and info.calibration_loaded  # the demo model has both
    assert info.default_clutch.mode == "auto"


def test_info_tiny(tiny: PolicyClient) -> None:
    info = tiny.info()
    assert info.model_type == "pi0"
    assert info.cameras == ("base_0_rgb", "left_wrist_0_rgb")
    assert (info.state_dim, info.action_dim, info.horizon) == (8, 7, 50)
    assert not info.critic_loaded and not info.calibration_loaded


@pytest.mark.parametrize("mode", ["never", "auto", "always"])
def test_act_every_mode_demo(demo: PolicyClient, mode: str) -> None:
    info = demo.info()
    r = demo.act(lerobot_obs(info), mode=mode, num_candidates=3, num_steps=3, seed=7, timeout=60)
    check_result(r, info)
    d = r.deliberation
    if mode == "never":
        assert not d.triggered and d.candidates == 1 and d.uncertainty == 0.0
    elif mode == "always":
        assert d.triggered and d.candidates == 3
        assert d.selector == "critic"  # the demo model's random critic is the default
        assert 0 <= d.winner < 3
    else:
        assert d.uncertainty > 0.0
        assert d.triggered == (d.uncertainty > d.threshold)


@pytest.mark.parametrize("mode", ["never", "auto", "always"])
def test_act_every_mode_tiny(tiny: PolicyClient, mode: str) -> None:
    info = tiny.info()
    # tiny_pi0 has no calibration: AUTO needs an explicit threshold.
    r = tiny.act(lerobot_obs(info), mode=mode, num_candidates=3, num_steps=3, seed=3, threshold=0.0, timeout=60)
    check_result(r, info)
    d = r.deliberation
    if mode == "never":
        assert not d.triggered
    else:
        # Threshold 0: AUTO deliberates whenever the two samples differ; ALWAYS always does.
        assert d.triggered and d.candidates == 3 and d.selector == "medoid"


def test_auto_threshold_decides(tiny: PolicyClient) -> None:
    info = tiny.info()
    obs = lerobot_obs(info)
    low = tiny.act(obs, mode="auto", seed=11, threshold=0.0, num_candidates=3, num_steps=2)
    high = tiny.act(obs, mode="auto", seed=11, threshold=1e9, num_candidates=3, num_steps=2)
    assert low.deliberation.triggered and not high.deliberation.triggered
    assert low.deliberation.uncertainty == high.deliberation.uncertainty
    assert high.deliberation.threshold == pytest.approx(1e9)


@pytest.mark.parametrize("server", ["demo", "tiny"])
@pytest.mark.parametrize("mode", ["never", "auto", "always"])
def test_actions_equal_a_raw_grpc_act_bit_for_bit(request, server: str, mode: str) -> None:
    """The client's actions are exactly what a hand-built ActRequest on the generated stub
    gets for the same seed, observation and clutch."""
    s = request.getfixturevalue(f"{server}_server")
    c = s.client()
    info = c.info()
    r = c.act(lerobot_obs(info, k=2), mode=mode, num_candidates=3, num_steps=3, seed=1234, threshold=0.01)
    ch, stub = raw_stub(s.addr)
    raw = stub.Act(
        pb.ActRequest(
            observation=raw_observation(info, k=2),
            clutch=pb.Clutch(
                mode={"never": pb.CLUTCH_MODE_NEVER, "auto": pb.CLUTCH_MODE_AUTO, "always": pb.CLUTCH_MODE_ALWAYS}[mode],
                num_candidates=3,
                num_steps=3,
                threshold=0.01,
            ),
            seed=1234,
        ),
        timeout=60,
    )
    ch.close()
    want = np.array(raw.chunk.values, dtype=np.float32).reshape(raw.chunk.horizon, raw.chunk.action_dim)
    assert r.actions.tobytes() == want.tobytes()
    assert r.deliberation.triggered == raw.deliberation.triggered
    assert r.deliberation.winner == raw.deliberation.winner
    c.close()


def test_same_seed_same_actions_and_random_without(demo: PolicyClient) -> None:
    info = demo.info()
    obs = lerobot_obs(info)
    a = demo.act(obs, mode="never", seed=5, num_steps=2).actions
    b = demo.act(obs, mode="never", seed=5, num_steps=2).actions
    c = demo.act(obs, mode="never", num_steps=2).actions
    assert a.tobytes() == b.tobytes()
    assert a.tobytes() != c.tobytes()


def test_lerobot_keys_and_short_names_are_the_same_request(demo: PolicyClient) -> None:
    info = demo.info()
    a = demo.act(lerobot_obs(info), mode="never", seed=9, num_steps=1).actions
    b = demo.act(short_obs(info), mode="never", seed=9, num_steps=1).actions
    assert a.tobytes() == b.tobytes()


def test_image_layouts_and_dtypes_convert_exactly(demo: PolicyClient) -> None:
    """CHW uint8, float [0,1] HWC and CHW, a leading batch axis, a torch-like [1,S] state
    and a one-element task list all give the HWC-uint8 answer bit for bit."""
    info = demo.info()
    base = lerobot_obs(info)
    want = demo.act(base, mode="never", seed=21, num_steps=1).actions
    variants = {
        "chw_uint8": lambda img: np.ascontiguousarray(img.transpose(2, 0, 1)),
        "hwc_float": lambda img: img.astype(np.float32) / 255.0,
        "chw_float": lambda img: (img.astype(np.float32) / 255.0).transpose(2, 0, 1),
        "batched_chw_float": lambda img: (img.astype(np.float32) / 255.0).transpose(2, 0, 1)[None],
        "float64": lambda img: img.astype(np.float64) / 255.0,
    }
    for name, f in variants.items():
        obs = {k: (f(v) if k.startswith("observation.images.") else v) for k, v in base.items()}
        got = demo.act(obs, mode="never", seed=21, num_steps=1).actions
        assert got.tobytes() == want.tobytes(), name
    batched = dict(base, **{"observation.state": base["observation.state"][None], "task": [TASK]})
    assert demo.act(batched, mode="never", seed=21, num_steps=1).actions.tobytes() == want.tobytes()


def test_png_bytes_equal_rgb8_and_jpeg_bytes_are_served(demo: PolicyClient) -> None:
    info = demo.info()
    base = lerobot_obs(info)
    want = demo.act(base, mode="never", seed=4, num_steps=1).actions
    png = {k: (encode(v, "PNG") if k.startswith("observation.images.") else v) for k, v in base.items()}
    assert demo.act(png, mode="never", seed=4, num_steps=1).actions.tobytes() == want.tobytes()
    jpeg = {k: (encode(v, "JPEG") if k.startswith("observation.images.") else v) for k, v in base.items()}
    r = demo.act(jpeg, mode="never", seed=4, num_steps=1)
    check_result(r, info)


def test_dataset_item_keys_are_ignored(demo: PolicyClient) -> None:
    info = demo.info()
    obs = lerobot_obs(info)
    item = dict(
        obs,
        action=np.zeros(info.action_dim, np.float32),
        timestamp=np.float32(0.1),
        frame_index=3,
        episode_index=0,
        index=3,
        task_index=0,
        **{"action_is_pad": np.zeros(1, bool)},
    )
    got = demo.act(item, mode="never", seed=2, num_steps=1).actions
    assert got.tobytes() == demo.act(obs, mode="never", seed=2, num_steps=1).actions.tobytes()


def test_token_ids_replace_the_instruction(tiny: PolicyClient) -> None:
    info = tiny.info()
    obs = lerobot_obs(info)
    # tiny_pi0's word-level tokenizer: pick=4 up=5 the=6 red=7 cube=8 (README of the fixture).
    with_ids = dict(obs, token_ids=np.array([4, 5, 6, 7, 8], np.int64))
    with_ids["task"] = "ignored when token ids are given"
    a = tiny.act(with_ids, mode="never", seed=1, num_steps=1).actions
    b = tiny.act(obs, mode="never", seed=1, num_steps=1).actions
    assert a.tobytes() == b.tobytes()


def test_explicit_noise_for_act(tiny: PolicyClient) -> None:
    info = tiny.info()
    obs = lerobot_obs(info)
    noise = np.random.default_rng(0).standard_normal((3, info.horizon, info.max_action_dim)).astype(np.float32)
    a = tiny.act(obs, mode="always", num_candidates=3, num_steps=2, noise=noise)
    b = tiny.act(obs, mode="always", num_candidates=3, num_steps=2, noise=noise, seed=999)  # noise wins over seed
    assert a.actions.tobytes() == b.actions.tobytes()
    # NEVER takes one row of noise; its chunk is sample 0 of the same noise.
    n = tiny.act(obs, mode="never", num_steps=2, noise=noise[:1])
    p = tiny.prefill(obs)
    s = tiny.sample(p.context_id, 3, num_steps=2, noise=noise)
    assert s.chunks.shape == (3, info.horizon, info.action_dim)
    assert n.actions.tobytes() == s.chunks[0].tobytes()
    assert a.actions.tobytes() == s.chunks[a.deliberation.winner].tobytes()
    tiny.release(p.context_id)


def test_prefill_sample_compare_release(demo: PolicyClient) -> None:
    info = demo.info()
    p = demo.prefill(lerobot_obs(info))
    assert len(p.context_id) == 32 and p.expires_in_ms > 0 and p.prefix_tokens > 0
    s1 = demo.sample(p.context_id, 3, seed=8, num_steps=2)
    s2 = demo.sample(p.context_id, 3, seed=8, num_steps=2)
    assert s1.chunks.shape == (3, info.horizon, info.action_dim)
    assert s1.chunks.tobytes() == s2.chunks.tobytes()
    assert s1.uncertainty > 0
    probs = demo.compare(p.context_id, [(s1.chunks[0], s1.chunks[1]), (s1.chunks[1], s1.chunks[2])])
    assert probs.shape == (2,) and probs.dtype == np.float32
    assert ((probs > 0) & (probs < 1)).all()
    sym = demo.compare(p.context_id, np.stack([s1.chunks[[0, 1]], s1.chunks[[1, 0]]]), symmetric=True)
    assert sym[0] + sym[1] == pytest.approx(1.0, abs=1e-6)
    demo.release(p.context_id)
    with pytest.raises(NotFound):
        demo.sample(p.context_id, 1)


def test_act_keep_context_then_sample(demo: PolicyClient) -> None:
    info = demo.info()
    obs = lerobot_obs(info)
    r = demo.act(obs, mode="never", seed=17, num_steps=1, keep_context=True)
    assert r.context_id
    s = demo.sample(r.context_id, 1, seed=17, num_steps=1)
    assert s.chunks[0].tobytes() == r.actions.tobytes()
    demo.release(r.context_id)
    assert demo.act(obs, mode="never", seed=17, num_steps=1).context_id is None


def test_health_and_repr(demo_server) -> None:
    c = demo_server.client(token="hidden")
    assert c.health() == "SERVING"
    assert "hidden" not in repr(c) and "***" in repr(c)
    c.close()
