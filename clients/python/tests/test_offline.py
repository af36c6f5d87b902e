"""What needs no server: observation conversion, the error types, the action queue."""

from __future__ import annotations

import grpc
import numpy as np
import pytest

from vla_attc_client import (
    ActionQueue,
    InvalidArgument,
    NotFound,
    PolicyError,
    Unavailable,
    build_observation,
)
from vla_attc_client.errors import error_from_code


def test_conversion_without_camera_names_takes_bare_keys_for_cameras() -> None:
    img = np.zeros((4, 6, 3), np.uint8)
    msg, keys = build_observation({"wrist": img, "state": [1, 2], "instruction": "go"}, cameras=None)
    assert [i.camera for i in msg.images] == ["wrist"]
    assert (msg.images[0].height, msg.images[0].width) == (4, 6)
    assert list(msg.state) == [1.0, 2.0] and msg.instruction == "go"
    assert keys.key_for("observation.images[0].rgb8") == "wrist"
    assert keys.key_for("observation.state[1]") == "state"
    assert keys.key_for("clutch.mode") is None


def test_float_images_round_to_uint8() -> None:
    k = np.arange(256, dtype=np.float32).reshape(16, 16)
    chw = np.stack([k, 255 - k, k]) / np.float32(255)
    msg, _ = build_observation({"observation.images.cam": chw}, cameras=["cam"])
    got = np.frombuffer(msg.images[0].rgb8, np.uint8).reshape(16, 16, 3)
    assert (got[..., 0] == k.astype(np.uint8)).all()
    assert (got[..., 1] == (255 - k).astype(np.uint8)).all()


def test_encoded_bytes_pass_through() -> None:
    msg, _ = build_observation({"cam": b"\x89PNG..."}, cameras=["cam"])
    assert msg.images[0].encoded == b"\x89PNG..." and msg.images[0].height == 0


def test_the_state_or_task_twice() -> None:
    with pytest.raises(InvalidArgument, match="twice"):
        build_observation({"state": [1.0], "observation.state": [1.0]}, cameras=[])
    with pytest.raises(InvalidArgument, match="twice"):
        build_observation({"task": "a", "instruction": "b"}, cameras=[])


def test_errors_map_codes_and_parse_the_field() -> None:
    e = error_from_code(3, "observation.images[1].camera: unknown camera \"x\"")
    assert isinstance(e, InvalidArgument) and isinstance(e, ValueError)
    assert e.field == "observation.images[1].camera"
    assert str(e) == 'INVALID_ARGUMENT: observation.images[1].camera: unknown camera "x"'
    assert isinstance(error_from_code(grpc.StatusCode.NOT_FOUND, "context"), NotFound)
    assert isinstance(error_from_code(14, "down"), Unavailable)
    other = error_from_code(grpc.StatusCode.ABORTED, "why")
    assert type(other) is PolicyError and other.code == grpc.StatusCode.ABORTED and other.field is None


def test_action_queue_replace_pop_left_over() -> None:
    q = ActionQueue()
    assert q.pop() is None and len(q) == 0 and q.left_over() is None
    q.replace(np.arange(12, dtype=np.float32).reshape(4, 3))
    assert q.pop().tolist() == [0, 1, 2]
    assert q.left_over().shape == (3, 3) and len(q) == 3
    q.replace(np.zeros((5, 3), np.float32) + 7, delay=2)  # RTC: the first 2 are in the past
    assert len(q) == 3 and q.pop().tolist() == [7, 7, 7] and q.consumed == 2
