"""Shared helpers of the tests: observations shaped by GetInfo, and a raw gRPC stub."""

from __future__ import annotations

import io
from typing import Any

import grpc
import numpy as np

from vla_attc_client import ModelInfo
from vla_attc_client._pb import policy_pb2 as pb
from vla_attc_client._pb import policy_pb2_grpc as pb_grpc

TASK = "pick up the red cube"


def image(info: ModelInfo, k: int, size: int = 0) -> np.ndarray:
    """A deterministic uint8 HWC RGB image (different per camera and k)."""
    size = size or info.image_size or 224
    yy, xx = np.mgrid[0:size, 0:size]
    return np.stack([(xx * 3 + k) % 256, (yy * 5 + 2 * k) % 256, (xx + yy + 7 * k) % 256], -1).astype(np.uint8)


def state(info: ModelInfo, k: int = 0) -> np.ndarray:
    return (0.1 * np.cos(np.arange(info.state_dim) + k)).astype(np.float32)


def lerobot_obs(info: ModelInfo, k: int = 0, task: str = TASK) -> dict[str, Any]:
    """LeRobot's keys: observation.images.<camera>, observation.state, task."""
    obs: dict[str, Any] = {f"observation.images.{c}": image(info, k + i) for i, c in enumerate(info.cameras)}
    obs["observation.state"] = state(info, k)
    obs["task"] = task
    return obs


def short_obs(info: ModelInfo, k: int = 0, task: str = TASK) -> dict[str, Any]:
    """The short names: <camera>, state, instruction."""
    obs: dict[str, Any] = {c: image(info, k + i) for i, c in enumerate(info.cameras)}
    obs["state"] = state(info, k)
    obs["instruction"] = task
    return obs


def raw_observation(info: ModelInfo, k: int = 0, task: str = TASK) -> Any:
    """The same observation as ``lerobot_obs`` built by hand as a proto (rgb8)."""
    images = []
    for i, c in enumerate(info.cameras):
        img = image(info, k + i)
        images.append(pb.Image(camera=c, height=img.shape[0], width=img.shape[1], rgb8=img.tobytes()))
    return pb.Observation(images=images, state=state(info, k).tolist(), instruction=task)


def raw_stub(addr: str) -> tuple[grpc.Channel, Any]:
    ch = grpc.insecure_channel(addr)
    return ch, pb_grpc.PolicyServiceStub(ch)


def encode(img: np.ndarray, fmt: str) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format=fmt)
    return buf.getvalue()
