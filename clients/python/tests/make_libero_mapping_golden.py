"""Writes tests/data/libero_mapping_golden.npz: raw LIBERO observations and what LeRobot makes of them.

Run it in the full LIBERO profile (``scripts/libero-setup.sh DIR`` without ``--lean``:
lerobot[libero]==0.6.1, torch, hf-libero, the assets), from the repository root:

    DIR/bin/python clients/python/tests/make_libero_mapping_golden.py

``tests/test_libero_golden.py`` (numpy only) then checks ``vla_attc_client.libero_env`` against
the recorded outputs wherever the client runs, CI included, where torch / lerobot are not
installed. ``tests/test_libero_mapping.py`` does the same against a live lerobot.

LeRobot's path is the one ``test_libero_mapping.py`` uses: ``LiberoEnv._format_raw_obs`` -> the
vector env's batch axis of 1 -> ``preprocess_observation`` -> the env preprocessor of the
``LiberoEnv`` config (``LiberoProcessorStep``). The observations:

* ``real``: a raw robosuite observation of LeRobot's own ``LiberoEnv`` (libero_10 task 0,
  init state 3, seed 0, 64 x 64 renders), every key of it;
* ``synthetic_*``: seeded (numpy ``default_rng``) robosuite-style observations: random uint8
  images of small, square and non-square, odd sizes (LeRobot's path takes any H, W > 3), the
  full 0 / 255 range; eef positions, gripper qpos / qvel, joints as float64; eef quaternions
  (x, y, z, w) at the edges of the axis-angle conversion: identity, w = -1, w = 0 (180 deg),
  |w| slightly above 1 (clamped), w within float32 rounding of +-1, tiny angles, negative w,
  non-unit norms, plus random unit quaternions.

LeRobot's outputs are stored as they come (images float32 [1, 3, H, W] in [0, 1], the state
float32 [1, 8]); the metadata (``meta``: JSON) records lerobot's version, the command, the keys.
Only ``vla_attc_client.libero_env.prepare_runtime`` is used from this repository (loaded from
its source file: LIBERO's config and assets), never its mapping.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "data" / "libero_mapping_golden.npz"
CLIENT_SRC = HERE.parent / "vla_attc_client" / "libero_env.py"
SUITE = "libero_10"
TASK = 0
INIT_STATE = 3
SEED = 0
REAL_SIZE = 64
#: (H, W) of the synthetic observations' renders (both cameras)
SIZES = [(8, 8), (4, 5), (17, 23), (32, 24), (12, 12), (6, 9)]
#: eef quaternions (x, y, z, w), the conversion's edge cases; random unit ones are added
EDGE_QUATS = [
    [0.0, 0.0, 0.0, 1.0],  # identity: sin(angle / 2) = 0
    [0.0, 0.0, 0.0, -1.0],  # w = -1
    [1.0, 0.0, 0.0, 0.0],  # 180 deg about x (w = 0)
    [0.0, -0.70710678, 0.0, 0.70710678],  # 90 deg about -y
    [0.0, 0.0, 1e-12, 1.0 + 1e-7],  # w > 1: clamped
    [1e-9, 0.0, 0.0, -1.0 - 1e-7],  # w < -1: clamped
    [2e-4, -1e-4, 3e-4, 0.99999993],  # w rounds to 1 in float32
    [1e-4, 2e-4, -1e-4, 0.99999997],  # w within one float32 ulp of 1
    [-5e-4, 0.0, 5e-4, -0.99999975],  # w near -1
    [0.0, 0.0, np.sin(5e-4), np.cos(5e-4)],  # a 1 mrad rotation
    [0.3, -0.2, 0.1, 0.927],  # not quite unit norm
    [0.6, 0.0, -0.8, -0.3],  # negative w, norm > 1
]
N_RANDOM_QUATS = 6


def _lerobot_env(size: int):
    spec = importlib.util.spec_from_file_location("_vla_attc_libero_env", CLIENT_SRC)
    assert spec is not None and spec.loader is not None
    le = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(le)
    le.prepare_runtime()  # MUJOCO_GL=egl, LIBERO's config and assets (before libero imports)
    import lerobot.envs.libero as lib

    suite = lib._get_suite(SUITE)
    return lib.LiberoEnv(
        task_suite=suite,
        task_id=TASK,
        task_suite_name=SUITE,
        obs_type="pixels_agent_pos",
        observation_height=size,
        observation_width=size,
        episode_index=INIT_STATE,
    )


def _batched(tree):
    """As the vector env hands it to lerobot_eval: a batch axis of 1 on every leaf."""
    if isinstance(tree, dict):
        return {k: _batched(v) for k, v in tree.items()}
    return np.stack([np.asarray(tree)])


def _lerobot_policy_obs(env, raw, task):
    from lerobot.envs.configs import LiberoEnv as LiberoEnvConfig
    from lerobot.envs.utils import preprocess_observation

    obs = preprocess_observation(_batched(env._format_raw_obs(raw)))
    obs["task"] = [task]
    pre, _ = LiberoEnvConfig(observation_height=REAL_SIZE, observation_width=REAL_SIZE).get_env_processors()
    out = pre(obs)
    # what reaches the policy's preprocessor (the batch also carries action / reward / done / info)
    return {k: v for k, v in out.items() if k.startswith("observation.") or k == "task"}


def _synthetic(rng: np.random.Generator, index: int, size: tuple[int, int], quat) -> dict[str, np.ndarray]:
    h, w = size
    images = {}
    for cam in ("agentview_image", "robot0_eye_in_hand_image"):
        img = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
        img[0, 0] = 0
        img[-1, -1] = 255
        images[cam] = img
    return {
        **images,
        "robot0_eef_pos": rng.normal(0.0, 0.3, 3) + np.array([-0.2, 0.0, 1.2]),
        "robot0_eef_quat": np.asarray(quat, dtype=np.float64),
        "robot0_gripper_qpos": rng.uniform(-0.04, 0.04, 2),
        "robot0_gripper_qvel": rng.normal(0.0, 0.01, 2),
        "robot0_joint_pos": rng.uniform(-2.0, 2.0, 7),
        "robot0_joint_vel": rng.normal(0.0, 0.1, 7),
        "robot0_joint_pos_cos": rng.uniform(-1.0, 1.0, 7),
        "robot0_joint_pos_sin": rng.uniform(-1.0, 1.0, 7),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args()

    import lerobot
    import torch

    env = _lerobot_env(REAL_SIZE)
    try:
        env.reset(seed=SEED)
        assert env._env is not None
        raws: dict[str, dict[str, np.ndarray]] = {"real": dict(env._env.env._get_observations())}
        task = env.task_description
        rng = np.random.default_rng(20)
        q = rng.normal(size=(N_RANDOM_QUATS, 4))
        quats = EDGE_QUATS + list(q / np.linalg.norm(q, axis=1, keepdims=True))
        for i, quat in enumerate(quats):
            raws[f"synthetic_{i:02d}"] = _synthetic(rng, i, SIZES[i % len(SIZES)], quat)
        # _format_raw_obs reads eef.mat from the live env's controller; LiberoProcessorStep drops it
        outs = {name: _lerobot_policy_obs(env, raw, task) for name, raw in raws.items()}
    finally:
        env.close()

    arrays: dict[str, np.ndarray] = {}
    observations = []
    for name, raw in raws.items():
        out = outs[name]
        raw_keys = sorted(raw)
        for k in raw_keys:
            arrays[f"{name}/raw/{k}"] = np.asarray(raw[k])
        out_keys = sorted(k for k in out if k != "task")
        for k in out_keys:
            arrays[f"{name}/lerobot/{k}"] = out[k].detach().cpu().numpy()
        assert out["task"] == [task], out["task"]
        observations.append({"name": name, "raw_keys": raw_keys, "lerobot_keys": sorted(out)})

    cmd = "python clients/python/tests/make_libero_mapping_golden.py"
    if args.out != DEFAULT_OUT:
        cmd += f" --out {args.out}"
    meta = {
        "what": "raw LIBERO observations and LeRobot's policy inputs for them (tests/test_libero_golden.py)",
        "lerobot_path": "LiberoEnv._format_raw_obs -> batch axis 1 -> preprocess_observation -> "
        "LiberoEnv config env preprocessor (LiberoProcessorStep)",
        "lerobot": lerobot.__version__,
        "torch": torch.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "generator": cmd + "  (in the full profile: scripts/libero-setup.sh DIR, no --lean)",
        "real": {"suite": SUITE, "task": TASK, "init_state": INIT_STATE, "seed": SEED, "size": REAL_SIZE},
        "task": task,
        "observations": observations,
    }
    arrays["meta"] = np.array(json.dumps(meta, indent=1))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **arrays)
    print(f"wrote {args.out}: {len(observations)} observations, {args.out.stat().st_size} bytes, lerobot {lerobot.__version__}")


if __name__ == "__main__":
    sys.exit(main())
