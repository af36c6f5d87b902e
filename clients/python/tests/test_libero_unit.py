"""The LIBERO harness's pure parts: numpy only, no LIBERO, no server.

The mapping against LeRobot's own code is tests/test_libero_mapping.py (needs the full
install); the closed loop against a real server is scripts/libero-smoke.sh.
"""

from __future__ import annotations

import io
import json
import math
import pickle
import threading
import zipfile
from types import SimpleNamespace

import numpy as np
import pytest

from vla_attc_client import eval_libero as ev
from vla_attc_client import libero_env as le


def _axisangle_ref(q):
    q = np.asarray(q, dtype=np.float64)
    w = min(max(q[3], -1.0), 1.0)
    den = math.sqrt(max(1.0 - w * w, 0.0))
    if den <= 1e-10:
        return np.zeros(3)
    return q[:3] / den * 2.0 * math.acos(w)


@pytest.mark.parametrize(
    "quat",
    [[0, 0, 0, 1], [1, 0, 0, 0], [0, 0, 0, -1], [0.3, -0.2, 0.1, 0.927], [0, 0, 1e-12, 1 + 1e-7], [0.0, 0.7071068, 0.0, 0.7071068]],
)
def test_quat2axisangle(quat):
    got = le.quat2axisangle(quat)
    assert got.dtype == np.float32 and got.shape == (3,)
    np.testing.assert_allclose(got, _axisangle_ref(quat), atol=2e-6)


def test_quarter_turn_about_y():
    np.testing.assert_allclose(le.quat2axisangle([0.0, math.sin(math.pi / 4), 0.0, math.cos(math.pi / 4)]), [0, math.pi / 2, 0], atol=1e-6)


def _raw(h=6, w=5):
    rng = np.random.default_rng(0)
    return {
        "agentview_image": rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
        "robot0_eye_in_hand_image": rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
        "robot0_eef_pos": np.array([0.1, -0.2, 0.9]),
        "robot0_eef_quat": np.array([0.0, 0.0, 0.0, 1.0]),
        "robot0_gripper_qpos": np.array([0.04, -0.04]),
        "robot0_joint_pos": np.zeros(7),
    }


def test_lerobot_observation_keys_shapes_flip():
    raw = _raw()
    o = le.lerobot_observation(raw, "put the bowl on the plate")
    assert sorted(o) == ["observation.images.image", "observation.images.image2", "observation.state", "task"]
    img = o["observation.images.image"]
    assert img.shape == (6, 5, 3) and img.dtype == np.uint8 and img.flags["C_CONTIGUOUS"]
    # 180 degrees: the top-left pixel is the raw bottom-right one
    np.testing.assert_array_equal(img[0, 0], raw["agentview_image"][-1, -1])
    np.testing.assert_array_equal(img, np.rot90(raw["agentview_image"], 2))
    np.testing.assert_array_equal(o["observation.images.image2"], raw["robot0_eye_in_hand_image"][::-1, ::-1])
    st = o["observation.state"]
    assert st.dtype == np.float32 and st.shape == (8,)
    np.testing.assert_allclose(st, [0.1, -0.2, 0.9, 0, 0, 0, 0.04, -0.04], atol=1e-7)
    assert o["task"] == "put the bowl on the plate"


def test_flip_refuses_non_images():
    with pytest.raises(ValueError):
        le.flip_image(np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError):
        le.flip_image(np.zeros((4, 4, 3), np.float32))


def test_camera_mapping():
    assert le.camera_mapping(["image", "image2"]) == {"image": "image", "image2": "image2"}
    assert le.camera_mapping(["image2", "image", "extra"]) == {"image": "image", "image2": "image2"}
    # other names: by position, as the openpi libero preset
    assert le.camera_mapping(["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"]) == {"image": "base_0_rgb", "image2": "left_wrist_0_rgb"}
    assert le.camera_mapping(["top"]) == {"image": "top"}
    assert le.camera_mapping(["a", "b"], {"image": "b", "image2": "a"}) == {"image": "b", "image2": "a"}
    with pytest.raises(ValueError, match="no camera 'c'"):
        le.camera_mapping(["a", "b"], {"image": "c"})
    with pytest.raises(ValueError, match="unknown LIBERO camera"):
        le.camera_mapping(["a", "b"], {"wrist": "a"})


def test_policy_observation_renames_and_drops():
    o = le.lerobot_observation(_raw(), "t")
    p = le.policy_observation(o, {"image": "top"})
    assert sorted(p) == ["observation.images.top", "observation.state", "task"]
    assert p["observation.images.top"] is o["observation.images.image"]


def test_env_action():
    a = le.env_action(np.arange(7, dtype=np.float64))
    assert a.dtype == np.float32 and a.shape == (7,)
    np.testing.assert_array_equal(le.env_action(np.arange(32)), np.arange(7))
    with pytest.raises(ValueError):
        le.env_action(np.zeros(6))


def _torch_style_zip(obj, extra=()):
    """What torch.save writes for a picklable object with no tensors."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as z:
        z.writestr("archive/data.pkl", pickle.dumps(obj, protocol=2))
        z.writestr("archive/version", "3\n")
        for name, data in extra:
            z.writestr(name, data)
    return buf.getvalue()


def test_load_init_states(tmp_path):
    arr = np.random.default_rng(3).normal(size=(50, 123))
    p = tmp_path / "x.pruned_init"
    p.write_bytes(_torch_style_zip(arr))
    got = le.load_init_states(p)
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, arr)


def test_load_init_states_refuses_other_objects(tmp_path):
    p = tmp_path / "evil.pruned_init"
    p.write_bytes(_torch_style_zip(SimpleNamespace(a=1)))
    with pytest.raises((pickle.UnpicklingError, ImportError)):
        le.load_init_states(p)


def test_write_libero_config(tmp_path):
    cfg = le.write_libero_config(tmp_path / "cfg", tmp_path / "site" / "libero" / "libero")
    text = cfg.read_text()
    for key in ("assets", "bddl_files", "benchmark_root", "datasets", "init_states"):
        assert f"{key}: " in text
    assert f"init_states: {tmp_path / 'site' / 'libero' / 'libero' / 'init_files'}" in text
    mtime = cfg.stat().st_mtime_ns
    le.write_libero_config(tmp_path / "cfg", tmp_path / "site" / "libero" / "libero")
    assert cfg.stat().st_mtime_ns == mtime  # unchanged: not rewritten


def test_suite_max_steps():
    assert le.suite_max_steps("libero_10") == 520
    assert le.suite_max_steps("libero_spatial") == 280
    assert le.suite_max_steps("libero_goal") == 300
    assert le.suite_max_steps("unknown") == 500


def test_parse_tasks():
    assert ev.parse_tasks(None, 10) == list(range(10))
    assert ev.parse_tasks("all", 3) == [0, 1, 2]
    assert ev.parse_tasks("0,3,5-7,3", 10) == [0, 3, 5, 6, 7]
    with pytest.raises(ValueError):
        ev.parse_tasks("10", 10)
    with pytest.raises(ValueError):
        ev.parse_tasks("5-3", 10)


def test_mixed_seed_is_stable():
    a = ev.mixed_seed(7, 3, 11, 0)
    assert a == ev.mixed_seed(7, 3, 11, 0)
    assert a != ev.mixed_seed(7, 3, 11, 1)
    assert 0 <= a < 2**63


# -- the episode loop with a fake env and a fake client -------------------------------------


class FakeEnv:
    """Succeeds when the summed x of the actions it got passes `goal`."""

    def __init__(self, goal=None, max_steps=40):
        self.init_states = np.zeros((50, 3))
        self.goal = goal
        self.total = 0.0
        self.steps = 0
        self.resets = []
        self.description = "pick up the thing"

    def reset(self, init_state, seed=None):
        self.resets.append((init_state, seed))
        self.total, self.steps = 0.0, 0
        return _raw()

    def step(self, action):
        assert action.shape[0] >= 7
        self.total += float(action[0])
        self.steps += 1
        return _raw(), self.goal is not None and self.total >= self.goal, False

    def observation(self, raw):
        return le.lerobot_observation(raw, self.description)


class FakeClient:
    def __init__(self, horizon=10, fail=None):
        self.horizon = horizon
        self.calls = []
        self.fail = fail

    def act(self, obs, mode, num_candidates, seed, timeout, **kw):
        self.calls.append((sorted(obs), mode, seed))
        if self.fail is not None:
            raise self.fail
        triggered = mode == "always" or (mode == "auto" and len(self.calls) % 2 == 0)
        return SimpleNamespace(
            actions=np.ones((self.horizon, 7), np.float32),
            deliberation=SimpleNamespace(triggered=triggered, uncertainty=0.5, threshold=0.3, candidates=16 if triggered else 2, winner=1),
            timing=SimpleNamespace(total_us=2000),
        )


def _settings(**kw):
    base = dict(target="x", suite="libero_10", tasks=[0], episodes=1, envs=1, max_steps=23, modes=["auto"], replan_every=5, seed=7, image_size=8, hard_reset=True)
    base.update(kw)
    return ev.Settings(**base)


def test_episode_runs_to_the_cap_replanning_every_k():
    env, client = FakeEnv(), FakeClient()
    rec = ev.run_episode(env, client, _settings(), "auto", 0, 2, {"image": "top", "image2": "wrist"}, threading.Event())
    assert rec["error"] is None and not rec["success"] and not rec["interrupted"]
    assert rec["steps"] == 23 and env.steps == 23
    assert rec["policy_calls"] == 5  # ceil(23 / 5)
    assert rec["deliberations"] == 2
    assert len(rec["latency_ms"]) == len(rec["server_ms"]) == len(rec["triggered"]) == 5
    assert env.resets == [(2, rec["env_seed"])]
    # the model's camera names, LeRobot's other keys
    assert client.calls[0][0] == ["observation.images.top", "observation.images.wrist", "observation.state", "task"]
    # a seed per call, the same in every mode
    env2, client2 = FakeEnv(), FakeClient()
    ev.run_episode(env2, client2, _settings(), "never", 0, 2, {"image": "top"}, threading.Event())
    assert [c[2] for c in client.calls] == [c[2] for c in client2.calls]
    assert len({c[2] for c in client.calls}) == 5


def test_episode_stops_at_success():
    env = FakeEnv(goal=7)
    rec = ev.run_episode(env, FakeClient(), _settings(), "always", 0, 0, {"image": "image"}, threading.Event())
    assert rec["success"] and rec["steps"] == 7 and rec["policy_calls"] == 2 and rec["deliberations"] == 2


def test_episode_error_is_recorded():
    rec = ev.run_episode(FakeEnv(), FakeClient(fail=RuntimeError("boom")), _settings(), "auto", 0, 0, {}, threading.Event())
    assert rec["error"] == "RuntimeError: boom" and rec["steps"] == 0


def test_episode_interrupted():
    stop = threading.Event()
    stop.set()
    rec = ev.run_episode(FakeEnv(), FakeClient(), _settings(), "auto", 0, 0, {}, stop)
    assert rec["interrupted"] and rec["policy_calls"] == 0


def _fake_run():
    eps = []
    for mode in ("never", "auto"):
        for task in (0, 1):
            for e in range(2):
                env, client = FakeEnv(goal=7 if (task == 0 or mode == "auto") and e == 0 else None), FakeClient()
                eps.append(ev._empty_record(ev.run_episode(env, client, _settings(), mode, task, e, {}, threading.Event())))
    eps.append(ev._empty_record({"mode": "auto", "task_id": 1, "episode": 5, "error": "boom"}))
    return eps


def test_report_and_table():
    eps = _fake_run()
    tasks = [{"task_id": 0, "name": "T0", "language": "task zero"}, {"task_id": 1, "name": "T1", "language": "task one"}]
    modes = {m: ev.summarize_mode(m, [e for e in eps if e["mode"] == m], tasks, wall_s=10.0) for m in ("never", "auto")}
    never, auto = modes["never"], modes["auto"]
    assert never["episodes"] == 4 and never["successes"] == 1 and never["success_rate"] == 0.25
    assert auto["episodes"] == 4 and auto["successes"] == 2 and auto["errors"] == 1
    assert [t["success_rate"] for t in auto["per_task"]] == [0.5, 0.5]
    for r in modes.values():
        for key in ("deliberation_rate", "policy_calls_per_s", "actions_per_s", "per_env", "latency_ms", "server_ms", "sim_share", "policy_share", "time_s"):
            assert key in r
        assert r["latency_ms"]["p50"] is not None and r["latency_ms"]["p99"] is not None
        assert r["actions_per_s"] == r["env_steps"] / 10.0
    assert never["deliberation_rate"] == 0.0
    run = ev.Run(_settings(modes=["never", "auto"], tasks=[0, 1], episodes=2), SimpleNamespace(), tasks, None, quiet=True)
    rep = {"settings": run.s.public(), "tasks": tasks, "modes": modes, "partial": True}
    table = ev.format_table(rep)
    assert "NEVER" in table and "AUTO" in table and "[PARTIAL]" in table
    assert "25.0% (1/4)" not in table  # per-task cells are per task
    assert "libero_10 success rate" in table and "25.0%" in table and "50.0%" in table
    assert "token" not in run.s.public()
    json.dumps(rep, default=ev._json_default)


def test_compose_frame():
    pytest.importorskip("PIL")
    from vla_attc_client.libero_video import Decision, compose_frame

    imgs = [np.zeros((64, 64, 3), np.uint8), np.full((64, 64, 3), 255, np.uint8)]
    for d in (None, Decision("auto", 3, True, 0.9, 0.3, 16, 4), Decision("never", 1, False, 0.0, 0.0, 1, 0)):
        f = compose_frame(imgs, 5, 520, d, success=d is None)
        assert f.dtype == np.uint8 and f.shape[0] % 16 == 0 and f.shape[1] % 16 == 0
        assert f.shape[1] == 512 and f.shape[0] >= 256 + 48
        np.testing.assert_array_equal(f[:256, 256:512], 255)  # the wrist tile, upscaled


def test_episode_video_roundtrip(tmp_path):
    av = pytest.importorskip("av")
    pytest.importorskip("PIL")
    from vla_attc_client.libero_video import Decision, EpisodeVideo, compose_frame

    v = EpisodeVideo(tmp_path / "auto")
    imgs = [np.zeros((32, 32, 3), np.uint8), np.zeros((32, 32, 3), np.uint8)]
    for i in range(6):
        v.add(compose_frame(imgs, i + 1, 6, Decision("auto", 1, i % 2 == 0, 0.4, 0.3, 16, 2)))
    out = v.finish("task00_ep000_fail.mp4")
    assert out.is_file() and not list((tmp_path / "auto").glob(".episode-*"))
    with av.open(str(out)) as c:
        frames = list(c.decode(video=0))
    assert len(frames) == 6 and frames[0].width == 512
