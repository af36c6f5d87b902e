"""vla_attc_client.libero_env against LeRobot 0.6.1's own LIBERO code.

Needs the full LIBERO install (``scripts/libero-setup.sh DIR`` without ``--lean``: lerobot,
torch, hf-libero, the assets); skipped where lerobot's LIBERO wrapper does not import.

The same raw robosuite observation goes through LeRobot's path (``LiberoEnv._format_raw_obs``
-> the vector env's batch axis -> ``preprocess_observation`` -> the env preprocessor of
``LiberoEnv`` config, i.e. ``LiberoProcessorStep``) and through ``lerobot_observation``: same
keys, same shapes (LeRobot's ``[1, 3, H, W]`` float in [0, 1] is ``[H, W, 3]`` uint8 here),
same values (images exactly, the state to float32 rounding). A second test compares whole
resets (init state, settle steps) of LeRobot's ``LiberoEnv`` and ``LiberoTaskEnv``.
"""

from __future__ import annotations

import inspect

import numpy as np
import pytest

from vla_attc_client import libero_env as le

SIZE = 64  # render size: the mapping does not depend on it, and small renders are fast
TASK = 0
SUITE = "libero_10"


def _lerobot():
    try:
        le.prepare_runtime()
    except RuntimeError as e:
        pytest.skip(f"LIBERO is not installed: {e}")
    lib = pytest.importorskip("lerobot.envs.libero", reason="needs lerobot[libero]==0.6.1")
    return lib


@pytest.fixture(scope="module")
def lerobot_env():
    lib = _lerobot()
    suite = lib._get_suite(SUITE)
    env = lib.LiberoEnv(
        task_suite=suite,
        task_id=TASK,
        task_suite_name=SUITE,
        obs_type="pixels_agent_pos",
        observation_height=SIZE,
        observation_width=SIZE,
        episode_index=3,
    )
    yield env
    env.close()


def _env_preprocessor():
    from lerobot.envs.configs import LiberoEnv as LiberoEnvConfig

    pre, post = LiberoEnvConfig(observation_height=SIZE, observation_width=SIZE).get_env_processors()
    return pre, post


def _batched(tree):
    """As the vector env hands it to lerobot_eval: a batch axis of 1 on every leaf."""
    if isinstance(tree, dict):
        return {k: _batched(v) for k, v in tree.items()}
    return np.stack([np.asarray(tree)])


def _lerobot_policy_obs(lerobot_env, raw, task):
    from lerobot.envs.utils import preprocess_observation

    obs = preprocess_observation(_batched(lerobot_env._format_raw_obs(raw)))
    obs["task"] = [task]
    pre, _ = _env_preprocessor()
    return pre(obs)


def _policy_inputs(batch):
    """What reaches the policy's preprocessor: the observation keys and the task (the
    pipeline's batch also carries the transition's action / reward / done / info)."""
    return {k: v for k, v in batch.items() if k.startswith("observation.") or k == "task"}


def _compare(theirs, ours):
    theirs = _policy_inputs(theirs)
    assert sorted(theirs) == sorted(ours), (sorted(theirs), sorted(ours))
    for key, value in theirs.items():
        if key == "task":
            assert value == [ours["task"]]
            continue
        t = value.detach().cpu().numpy()
        o = ours[key]
        if key.startswith(le.IMAGE_PREFIX):
            assert t.shape == (1, 3, SIZE, SIZE) and t.dtype == np.float32
            assert o.shape == (SIZE, SIZE, 3) and o.dtype == np.uint8
            as_uint8 = np.rint(t[0].transpose(1, 2, 0) * 255.0).astype(np.uint8)
            np.testing.assert_array_equal(as_uint8, o, err_msg=key)
        else:
            assert key == le.STATE_KEY
            assert t.shape == (1, le.STATE_DIM) and t.dtype == np.float32
            assert o.shape == (le.STATE_DIM,) and o.dtype == np.float32
            np.testing.assert_allclose(o, t[0], rtol=0, atol=2e-6, err_msg=key)


def test_same_raw_observation_maps_like_lerobot(lerobot_env):
    lerobot_env.reset(seed=0)
    raw = lerobot_env._env.env._get_observations()
    rng = np.random.default_rng(0)
    for step in range(3):
        theirs = _lerobot_policy_obs(lerobot_env, raw, lerobot_env.task_description)
        ours = le.lerobot_observation(raw, lerobot_env.task_description)
        _compare(theirs, ours)
        # the flip is LeRobot's 180 degree rotation, not the identity
        a = ours["observation.images.image"]
        assert not np.array_equal(a, raw["agentview_image"])
        np.testing.assert_array_equal(a, raw["agentview_image"][::-1, ::-1])
        raw, *_ = lerobot_env._env.step(rng.uniform(-1, 1, 7).astype(np.float32))


def test_axis_angle_edge_cases_match_lerobot():
    _lerobot()
    import torch
    from lerobot.processor.env_processor import LiberoProcessorStep

    step = LiberoProcessorStep()
    quats = [
        [0.0, 0.0, 0.0, 1.0],  # identity: den 0
        [1.0, 0.0, 0.0, 0.0],  # 180 deg about x
        [0.0, 0.0, 0.0, -1.0],
        [0.3, -0.2, 0.1, 0.927],
        [0.0, 0.0, 1e-12, 1.0 + 1e-7],  # |w| > 1 is clamped
    ]
    rng = np.random.default_rng(1)
    q = rng.normal(size=(64, 4))
    quats += list(q / np.linalg.norm(q, axis=1, keepdims=True))
    for quat in quats:
        theirs = step._quat2axisangle(torch.tensor(np.asarray([quat], dtype=np.float64))).numpy()[0]
        np.testing.assert_allclose(le.quat2axisangle(quat), theirs, rtol=0, atol=2e-6)


def test_reset_matches_lerobot_libero_env(lerobot_env):
    """Init state 3 + settle steps, LeRobot's wrapper vs ours: the same policy observation."""
    lerobot_env.init_state_id = 3
    theirs_obs, _ = lerobot_env.reset(seed=7)
    pre, _ = _env_preprocessor()
    from lerobot.envs.utils import preprocess_observation

    theirs = preprocess_observation(_batched(theirs_obs))
    theirs["task"] = [lerobot_env.task_description]
    theirs = pre(theirs)

    ours_env = le.LiberoTaskEnv(SUITE, TASK, image_size=SIZE)
    try:
        raw = ours_env.reset(3, seed=7)
        _compare(theirs, ours_env.observation(raw))
        assert ours_env.description == lerobot_env.task_description
        assert ours_env.max_steps == lerobot_env._max_episode_steps
        # the same action gives the same next observation and success flag
        action = np.array([0.1, -0.2, 0.05, 0.0, 0.1, -0.1, 1.0], dtype=np.float32)
        t_obs, _, t_term, _, t_info = lerobot_env.step(action)
        raw, success, _ = ours_env.step(action)
        t = pre({**preprocess_observation(_batched(t_obs)), "task": [lerobot_env.task_description]})
        _compare(t, ours_env.observation(raw))
        assert success == bool(t_info["is_success"])
    finally:
        ours_env.close()


def test_init_states_equal_torch_load():
    lib = _lerobot()
    suite = lib._get_suite(SUITE)
    for tid in (0, 9):
        theirs = lib.get_task_init_states(suite, tid)
        ours = le.task_init_states(suite, tid)
        assert ours.dtype == theirs.dtype and ours.shape == theirs.shape
        np.testing.assert_array_equal(ours, theirs)


def test_constants_match_lerobot():
    lib = _lerobot()
    from lerobot.envs.configs import LiberoEnv as LiberoEnvConfig
    from lerobot.utils.constants import LIBERO_KEY_PIXELS_AGENTVIEW, LIBERO_KEY_PIXELS_EYE_IN_HAND

    cfg = LiberoEnvConfig()
    assert cfg.features_map[LIBERO_KEY_PIXELS_AGENTVIEW] == le.IMAGE_PREFIX + le.LIBERO_CAMERAS["agentview_image"]
    assert (
        cfg.features_map[LIBERO_KEY_PIXELS_EYE_IN_HAND]
        == le.IMAGE_PREFIX + le.LIBERO_CAMERAS["robot0_eye_in_hand_image"]
    )
    assert cfg.features["action"].shape == (le.ACTION_DIM,)
    assert cfg.fps == le.CONTROL_FREQ and cfg.control_mode == "relative"
    assert lib.TASK_SUITE_MAX_STEPS == le.SUITE_MAX_STEPS
    assert list(lib.get_libero_dummy_action()) == list(le.DUMMY_ACTION)
    params = inspect.signature(lib.LiberoEnv.__init__).parameters
    assert params["num_steps_wait"].default == le.NUM_STEPS_WAIT
    assert params["control_freq"].default == le.CONTROL_FREQ
    # LIBERO's env postprocessor is empty: the policy's action goes to env.step as it is
    _, post = _env_preprocessor()
    assert len(post.steps) == 0
    from lerobot.processor.env_processor import LiberoProcessorStep
    from lerobot.configs import FeatureType, PolicyFeature

    feats = LiberoProcessorStep().transform_features({FeatureType.STATE: {"x": PolicyFeature(FeatureType.STATE, (3,))}})
    assert feats[FeatureType.STATE][le.STATE_KEY].shape == (le.STATE_DIM,)
