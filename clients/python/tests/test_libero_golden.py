"""vla_attc_client.libero_env against LeRobot 0.6.1's recorded outputs: numpy only.

``data/libero_mapping_golden.npz`` holds raw robosuite-style LIBERO observations (one from
LeRobot's own ``LiberoEnv``, the rest seeded: small square and non-square images, the eef
quaternion's edge cases) and what LeRobot 0.6.1 made of each (``LiberoEnv._format_raw_obs`` ->
``preprocess_observation`` -> ``LiberoProcessorStep``, as ``test_libero_mapping.py`` runs it
live). ``make_libero_mapping_golden.py`` writes it, in the full LIBERO profile. This test needs
neither torch nor lerobot, so it runs in CI (scripts/python-client-check.sh, and
scripts/libero-smoke.sh in the lean profile: ``python tests/test_libero_golden.py``).

Same keys, same shapes (LeRobot's ``[1, 3, H, W]`` float32 in [0, 1] is ``[H, W, 3]`` uint8
here, its ``[1, 8]`` state ``[8]``), images bit-equal, the state within 2e-6.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from vla_attc_client import libero_env as le

GOLDEN = Path(__file__).resolve().parent / "data" / "libero_mapping_golden.npz"
ATOL = 2e-6


def _load() -> tuple[dict[str, Any], list[dict[str, Any]]]:
    with np.load(GOLDEN) as z:
        meta = json.loads(str(z["meta"]))
        obs = []
        for o in meta["observations"]:
            name = o["name"]
            raw = {k: z[f"{name}/raw/{k}"] for k in o["raw_keys"]}
            theirs = {k: z[f"{name}/lerobot/{k}"] for k in o["lerobot_keys"] if k != "task"}
            obs.append({"name": name, "raw": raw, "theirs": theirs, "keys": o["lerobot_keys"]})
    return meta, obs


def _compare(name: str, keys: list[str], theirs: dict[str, np.ndarray], ours: dict[str, Any], task: str) -> None:
    assert sorted(ours) == sorted(keys), (name, sorted(ours), sorted(keys))
    assert ours["task"] == task, name
    for key, t in theirs.items():
        o = ours[key]
        where = f"{name} {key}"
        if key.startswith(le.IMAGE_PREFIX):
            assert t.ndim == 4 and t.shape[:2] == (1, 3) and t.dtype == np.float32, (where, t.shape, t.dtype)
            h, w = t.shape[2:]
            assert o.shape == (h, w, 3) and o.dtype == np.uint8, (where, o.shape, o.dtype)
            # LeRobot's float image is exactly the uint8 one / 255 (so each way is bit-equal)
            as_uint8 = np.rint(t[0].transpose(1, 2, 0) * 255.0).astype(np.uint8)
            np.testing.assert_array_equal(o, as_uint8, err_msg=where)
            as_float = o.transpose(2, 0, 1)[None].astype(np.float32) / np.float32(255)
            np.testing.assert_array_equal(as_float, t, err_msg=where)
        else:
            assert key == le.STATE_KEY, where
            assert t.shape == (1, le.STATE_DIM) and t.dtype == np.float32, (where, t.shape, t.dtype)
            assert o.shape == (le.STATE_DIM,) and o.dtype == np.float32, (where, o.shape, o.dtype)
            np.testing.assert_allclose(o, t[0], rtol=0, atol=ATOL, err_msg=where)


def test_golden_fixture_is_lerobots() -> None:
    meta, obs = _load()
    assert meta["lerobot"] == "0.6.1"
    assert "make_libero_mapping_golden.py" in meta["generator"]
    names = [o["name"] for o in obs]
    assert "real" in names and len(names) >= 10
    # the edges are in it: non-square images, |w| = 1 and |w| > 1 quaternions
    shapes = {o["raw"]["agentview_image"].shape for o in obs}
    assert any(h != w for h, w, _ in shapes)
    ws = [float(o["raw"]["robot0_eef_quat"][3]) for o in obs]
    assert 1.0 in ws and -1.0 in ws and max(ws) > 1.0 and min(ws) < -1.0


def test_lerobot_observation_matches_golden() -> None:
    meta, obs = _load()
    task = meta["task"]
    for o in obs:
        _compare(o["name"], o["keys"], o["theirs"], le.lerobot_observation(o["raw"], task), task)


def test_env_observation_and_policy_observation_match_golden() -> None:
    """The harness's entry points: ``LiberoTaskEnv.observation`` and, for a checkpoint with
    LeRobot's camera names, ``policy_observation`` (the identity there)."""
    meta, obs = _load()
    task = meta["task"]
    fake_env = SimpleNamespace(description=task)
    cameras = le.camera_mapping(list(le.LIBERO_CAMERAS.values()))
    for o in obs:
        ours = le.LiberoTaskEnv.observation(fake_env, o["raw"])  # type: ignore[arg-type]
        _compare(o["name"], o["keys"], o["theirs"], ours, task)
        _compare(o["name"], o["keys"], o["theirs"], le.policy_observation(ours, cameras), task)


def test_state_parts_match_golden() -> None:
    """The 8-D state piece by piece (eef pos, axis-angle, gripper), so a failure says which."""
    _, obs = _load()
    for o in obs:
        t = o["theirs"][le.STATE_KEY][0]
        raw = o["raw"]
        np.testing.assert_allclose(le.quat2axisangle(raw["robot0_eef_quat"]), t[3:6], rtol=0, atol=ATOL, err_msg=o["name"])
        np.testing.assert_allclose(le.lerobot_state(raw)[[0, 1, 2, 6, 7]], t[[0, 1, 2, 6, 7]], rtol=0, atol=ATOL, err_msg=o["name"])


if __name__ == "__main__":
    # without pytest (the lean LIBERO profile has none): scripts/libero-smoke.sh runs it so
    for fn in (
        test_golden_fixture_is_lerobots,
        test_lerobot_observation_matches_golden,
        test_env_observation_and_policy_observation_match_golden,
        test_state_parts_match_golden,
    ):
        fn()
    print(f"test_libero_golden: 4 tests passed ({GOLDEN.name}, {len(_load()[1])} observations)")
    sys.exit(0)
