"""Bad input raises a PolicyError subclass naming the field (the server's message with the
gRPC code), or, for what only the client can see, naming the observation key."""

from __future__ import annotations

import grpc
import numpy as np
import pytest
from _util import lerobot_obs

from vla_attc_client import (
    DeadlineExceeded,
    FailedPrecondition,
    InvalidArgument,
    NotFound,
    PolicyClient,
    PolicyError,
    Unavailable,
)


def test_state_of_the_wrong_length(tiny: PolicyClient) -> None:
    info = tiny.info()
    obs = lerobot_obs(info)
    obs["observation.state"] = np.zeros(3, np.float32)
    with pytest.raises(InvalidArgument) as e:
        tiny.act(obs, mode="never")
    err = e.value
    assert err.code == grpc.StatusCode.INVALID_ARGUMENT
    assert err.field == "observation.state"
    assert err.key == "observation.state"
    assert "state_dim = 8" in err.details and "got 3" in err.details
    assert str(err).startswith("INVALID_ARGUMENT: observation.state: ")
    assert isinstance(err, ValueError)


def test_non_finite_state_names_the_index(tiny: PolicyClient) -> None:
    info = tiny.info()
    obs = lerobot_obs(info)
    obs["state"] = obs.pop("observation.state")
    obs["state"][2] = np.nan
    with pytest.raises(InvalidArgument) as e:
        tiny.act(obs, mode="never")
    assert e.value.field == "observation.state[2]"
    assert e.value.key == "state"


def test_unknown_key_is_refused_by_the_client(tiny: PolicyClient) -> None:
    info = tiny.info()
    obs = lerobot_obs(info)
    obs["observation.imgs.top"] = obs["observation.images.base_0_rgb"]
    with pytest.raises(InvalidArgument) as e:
        tiny.act(obs, mode="never")
    assert e.value.key == "observation.imgs.top"
    assert "'observation.imgs.top'" in str(e.value) and "unknown key" in str(e.value)
    assert "base_0_rgb" in str(e.value)  # lists the model's cameras


def test_unknown_camera_is_refused_by_the_client(tiny: PolicyClient) -> None:
    info = tiny.info()
    obs = lerobot_obs(info)
    obs["observation.images.top"] = obs.pop("observation.images.base_0_rgb")
    with pytest.raises(InvalidArgument, match="unknown camera 'top'") as e:
        tiny.act(obs, mode="never")
    assert e.value.key == "observation.images.top"


def test_the_same_camera_twice(tiny: PolicyClient) -> None:
    info = tiny.info()
    obs = lerobot_obs(info)
    obs["base_0_rgb"] = obs["observation.images.base_0_rgb"]
    with pytest.raises(InvalidArgument, match="given twice"):
        tiny.act(obs, mode="never")


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros((8, 8), np.uint8), r"\[H, W, 3\] or \[3, H, W\]"),
        (np.zeros((8, 8, 4), np.uint8), "3 channels"),
        (np.full((8, 8, 3), 2.0, np.float32), r"in \[0, 1\]"),
        (np.zeros((8, 8, 3), np.int32), "uint8 or float"),
    ],
)
def test_images_the_client_cannot_convert(tiny: PolicyClient, bad: np.ndarray, match: str) -> None:
    info = tiny.info()
    obs = lerobot_obs(info)
    obs["observation.images.left_wrist_0_rgb"] = bad
    with pytest.raises(InvalidArgument, match=match) as e:
        tiny.act(obs, mode="never")
    assert e.value.key == "observation.images.left_wrist_0_rgb"


def test_bad_image_bytes_name_the_field_and_the_key(tiny: PolicyClient) -> None:
    info = tiny.info()
    obs = lerobot_obs(info)
    obs["observation.images.left_wrist_0_rgb"] = b"GIF89a not an image we take"
    with pytest.raises(InvalidArgument) as e:
        tiny.act(obs, mode="never")
    assert e.value.field == "observation.images[1].encoded"
    assert e.value.key == "observation.images.left_wrist_0_rgb"
    assert "observation.images.left_wrist_0_rgb" in str(e.value)


def test_no_image_at_all(tiny: PolicyClient) -> None:
    info = tiny.info()
    with pytest.raises(InvalidArgument) as e:
        tiny.act({"observation.state": np.zeros(info.state_dim, np.float32), "task": "x"}, mode="never")
    assert e.value.field == "observation.images"


@pytest.mark.parametrize("n", [1, 65])
def test_num_candidates_out_of_range(tiny: PolicyClient, n: int) -> None:
    info = tiny.info()
    with pytest.raises(InvalidArgument) as e:
        tiny.act(lerobot_obs(info), mode="always", num_candidates=n)
    assert e.value.field == "clutch.num_candidates"


def test_bad_clutch_values(tiny: PolicyClient) -> None:
    obs = lerobot_obs(tiny.info())
    with pytest.raises(InvalidArgument) as e:
        tiny.act(obs, mode="auto", threshold=-1.0)
    assert e.value.field == "clutch.threshold"
    with pytest.raises(InvalidArgument) as e:
        tiny.act(obs, mode="auto", percentile=101.0)
    assert e.value.field == "clutch.percentile"
    with pytest.raises(InvalidArgument) as e:
        tiny.act(obs, mode="never", num_steps=1000)
    assert e.value.field == "clutch.num_steps"
    with pytest.raises(InvalidArgument, match="mode: must be one of"):
        tiny.act(obs, mode="sometimes")


def test_noise_of_the_wrong_shape(tiny: PolicyClient) -> None:
    info = tiny.info()
    obs = lerobot_obs(info)
    with pytest.raises(InvalidArgument) as e:
        tiny.act(obs, mode="always", num_candidates=4, noise=np.zeros((3, info.horizon, 32), np.float32))
    assert e.value.field == "noise.count"
    with pytest.raises(InvalidArgument) as e:
        tiny.act(obs, mode="never", noise=np.zeros((1, info.horizon, 7), np.float32))
    assert e.value.field == "noise.dim"


def test_preconditions_without_calibration_or_critic(tiny: PolicyClient) -> None:
    obs = lerobot_obs(tiny.info())
    with pytest.raises(FailedPrecondition, match="--calibration"):
        tiny.act(obs, mode="auto")  # no threshold, no calibration, no --default-threshold
    with pytest.raises(FailedPrecondition, match="--calibration"):
        tiny.act(obs, mode="auto", percentile=50)
    with pytest.raises(FailedPrecondition, match="--critic"):
        tiny.act(obs, mode="always", selector="critic")


def test_compare_without_a_critic(tiny: PolicyClient) -> None:
    info = tiny.info()
    p = tiny.prefill(lerobot_obs(info))
    chunk = np.zeros((info.horizon, info.action_dim), np.float32)
    with pytest.raises(FailedPrecondition, match="--critic"):
        tiny.compare(p.context_id, [(chunk, chunk)])
    tiny.release(p.context_id)


def test_compare_chunk_of_the_wrong_shape(demo: PolicyClient) -> None:
    info = demo.info()
    p = demo.prefill(lerobot_obs(info))
    good = np.zeros((info.horizon, info.action_dim), np.float32)
    with pytest.raises(InvalidArgument) as e:
        demo.compare(p.context_id, [(good, good), (good, good[:-1])])
    assert e.value.field == "pairs[1].b.horizon"
    demo.release(p.context_id)


def test_unknown_context(tiny: PolicyClient) -> None:
    with pytest.raises(NotFound):
        tiny.sample("0" * 32, 1)
    with pytest.raises(InvalidArgument) as e:
        tiny.sample("", 1)
    assert e.value.field == "context_id"
    with pytest.raises(InvalidArgument) as e:
        tiny.sample("0" * 32, 0)
    assert e.value.field == "num_samples"


def test_deadline(tiny: PolicyClient) -> None:
    info = tiny.info()
    with pytest.raises(DeadlineExceeded) as e:
        tiny.act(lerobot_obs(info), mode="always", num_candidates=16, num_steps=100, threshold=0, timeout=0.005)
    assert isinstance(e.value, TimeoutError)


def test_no_server_is_unavailable() -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    c = PolicyClient(f"127.0.0.1:{port}", timeout=2)
    with pytest.raises(Unavailable) as e:
        c.info()
    assert isinstance(e.value, PolicyError) and isinstance(e.value, ConnectionError)
    c.close()
