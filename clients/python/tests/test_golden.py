"""LeRobot parity through the Python client: the fixture checkpoints tiny_pi0 and tiny_smolvla
served by the binary must give lerobot's own actions (golden_io.safetensors) within 1e-4, as
tests/golden_grpc.rs checks over gRPC from Rust.

The inputs go in as LeRobot hands them over: float CHW images in [0, 1] (the client turns
them into uint8, exactly: the goldens are uint8-exact), the raw state, the task string and
the recorded noise."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
from conftest import TINY_PI0, TINY_SMOLVLA

from vla_attc_client import PolicyClient

safetensors_numpy = pytest.importorskip("safetensors.numpy")

TOL = 1e-4


@pytest.fixture(scope="module")
def golden() -> dict[str, np.ndarray]:
    return safetensors_numpy.load_file(str(TINY_PI0 / "golden_io.safetensors"))


@pytest.fixture(scope="module")
def meta() -> dict[str, Any]:
    return json.loads((TINY_PI0 / "golden_meta.json").read_text())


def observation(golden: dict[str, np.ndarray], meta: dict[str, Any], row: int) -> dict[str, Any]:
    obs: dict[str, Any] = {key: golden[f"in.{key}"][row] for key in meta["cameras"]["present"]}
    obs["observation.state"] = golden["in.state_raw"][row]
    obs["task"] = meta["tasks"][row]
    return obs


def assert_close(what: str, got: np.ndarray, want: np.ndarray) -> None:
    assert got.shape == want.shape, what
    err = np.abs(got.astype(np.float64) - want.astype(np.float64))
    i = int(err.argmax())
    assert err.flat[i] <= TOL, f"{what}: max abs error {err.flat[i]:.3g} at {i} (got {got.flat[i]}, want {want.flat[i]})"


def unnormalize(norm: np.ndarray) -> np.ndarray:
    """PI0's MEAN_STD postprocessor: x * std + mean per action dim."""
    stats = safetensors_numpy.load_file(str(TINY_PI0 / "policy_postprocessor_step_0_unnormalizer_processor.safetensors"))
    return norm * stats["action.std"] + stats["action.mean"]


@pytest.mark.parametrize("row", [0, 1])
def test_act_never_reproduces_lerobot_actions(tiny: PolicyClient, golden, meta, row: int) -> None:
    info = tiny.info()
    assert golden["in.noise"].shape[1:] == (info.horizon, info.max_action_dim)
    r = tiny.act(observation(golden, meta, row), mode="never", noise=golden["in.noise"][row : row + 1])
    assert_close(f"Act out.actions[{row}]", r.actions, golden["out.actions"][row])


def test_prefill_sample_reproduces_lerobot(tiny: PolicyClient, golden, meta) -> None:
    obs = observation(golden, meta, 0)
    p = tiny.prefill(obs)
    # Row 0 with its own noise: lerobot's out.actions[0].
    s = tiny.sample(p.context_id, 1, noise=golden["in.noise"][:1])
    assert_close("Sample out.actions[0]", s.chunks[0], golden["out.actions"][0])
    # Shared prefix, four draws in one batch: lerobot's ttc.actions_norm, unnormalized.
    ttc = golden["ttc.noise"]
    s = tiny.sample(p.context_id, ttc.shape[0], noise=ttc)
    assert_close("Sample ttc.actions", s.chunks, unnormalize(golden["ttc.actions_norm"]))
    tiny.release(p.context_id)


def test_golden_inputs_as_uint8_hwc(tiny: PolicyClient, golden, meta) -> None:
    """The same case with the images converted by hand to uint8 HWC (as golden_grpc.rs does)."""
    obs = observation(golden, meta, 0)
    for key in meta["cameras"]["present"]:
        obs[key] = np.rint(obs[key].transpose(1, 2, 0) * 255).astype(np.uint8)
    r = tiny.act(obs, mode="never", noise=golden["in.noise"][:1])
    assert_close("Act out.actions[0] (uint8 HWC)", r.actions, golden["out.actions"][0])


@pytest.mark.parametrize("row", [0, 1])
def test_smolvla_so100_style_observation_reproduces_lerobot(smolvla: PolicyClient, row: int) -> None:
    """SmolVLA with an SO-100 style observation dict (``observation.images.camera1`` /
    ``camera2`` at their own sizes, 120x160 and 160x120, float CHW; ``observation.state``;
    ``task``): lerobot's ``out.actions``."""
    g = safetensors_numpy.load_file(str(TINY_SMOLVLA / "golden_io.safetensors"))
    m = json.loads((TINY_SMOLVLA / "golden_meta.json").read_text())
    assert smolvla.info().model_type == "smolvla"
    r = smolvla.act(observation(g, m, row), mode="never", noise=g["in.noise"][row : row + 1])
    assert_close(f"SmolVLA Act out.actions[{row}]", r.actions, g["out.actions"][row])
