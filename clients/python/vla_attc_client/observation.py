"""LeRobot-style observation dicts -> ``vla_attc.v1.Observation``.

Keys (LeRobot's name, or the short one):

==================================  =============================  =========================
LeRobot key                         short key                      proto field
==================================  =============================  =========================
``observation.images.<camera>``     ``<camera>``                   ``images[i]`` (camera)
``observation.state``               ``state``                      ``state`` (raw, the server
                                                                   normalizes)
``task``                            ``instruction``                ``instruction``
``token_ids`` (optional)                                           ``token_ids``
==================================  =============================  =========================

``<camera>`` is one of the checkpoint's short camera names (``ModelInfo.cameras``). Keys a
LeRobot dataset item carries besides the observation (``action``, ``timestamp``,
``frame_index``, ``episode_index``, ``index``, ``task_index``, ``robot_type``,
``next.*`` and ``*_is_pad``) are ignored, so ``dataset[i]`` can be sent as it is; any
other key is refused, naming it.

Images, converted explicitly on the client:

* ``numpy.uint8`` ``[H, W, 3]`` (HWC, RGB): sent as it is (``rgb8``).
* ``numpy.uint8`` ``[3, H, W]`` (CHW): transposed to HWC. A shape ``[3, H, 3]`` is read as HWC.
* float ``[H, W, 3]`` or ``[3, H, W]`` in ``[0, 1]`` (how LeRobot's tensors come): scaled by
  255 and rounded to uint8 (``round(x * 255)``; LeRobot's uint8-exact frames come back bit
  for bit). Values outside ``[0, 1]`` (by more than 1e-3) are refused: a ``[-1, 1]`` or
  ``0..255`` float image is a mistake the server could not see.
* a leading batch axis of size 1 (``[1, 3, H, W]``, LeRobot after ``to_batch``) is dropped.
* ``bytes`` of a JPEG or PNG file: sent as ``encoded``; the server decodes it.
* torch tensors (``.detach().cpu().numpy()``) and anything ``numpy.asarray`` takes (a PIL
  image) work the same way.

The state is float32 ``[S]`` (or ``[1, S]``); the task a ``str`` (or a list of one ``str``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Optional

import numpy as np

from ._pb import policy_pb2 as pb
from .errors import InvalidArgument

__all__ = [
    "IMAGE_PREFIX",
    "IGNORED_KEYS",
    "build_observation",
    "image_to_proto",
    "noise_to_proto",
    "chunk_to_proto",
    "KeyMap",
]

IMAGE_PREFIX = "observation.images."
STATE_KEYS = ("observation.state", "state")
TEXT_KEYS = ("task", "instruction")
TOKEN_KEYS = ("token_ids",)
#: Dataset-item keys that are not part of an observation; ignored.
IGNORED_KEYS = frozenset(
    {"action", "timestamp", "frame_index", "episode_index", "index", "task_index", "robot_type"}
)

# Float images may stray this far outside [0, 1] (resampling overshoot) and are clipped.
_FLOAT_SLACK = 1e-3


class KeyMap(dict):
    """Proto field path prefix (``observation.images[1]``) -> the observation key it came from."""

    def key_for(self, field: Optional[str]) -> Optional[str]:
        if not field:
            return None
        best = None
        for prefix, key in self.items():
            if field == prefix or field.startswith(prefix + ".") or field.startswith(prefix + "["):
                if best is None or len(prefix) > len(best[0]):
                    best = (prefix, key)
        return best[1] if best else None


def _bad(key: str, rule: str) -> InvalidArgument:
    return InvalidArgument(f"observation key {key!r}: {rule}", key=key)


def _as_numpy(value: Any) -> np.ndarray:
    if isinstance(value, np.ndarray):
        return value
    # torch.Tensor (without importing torch): off the graph, onto the host.
    if hasattr(value, "detach") and hasattr(value, "cpu") and hasattr(value, "numpy"):
        return value.detach().cpu().numpy()
    return np.asarray(value)


def image_to_proto(key: str, camera: str, value: Any) -> Any:
    """One image value (see the module doc) as a proto ``Image`` for ``camera``."""
    if isinstance(value, (bytes, bytearray, memoryview)):
        return pb.Image(camera=camera, encoded=bytes(value))
    arr = _as_numpy(value)
    if arr.ndim == 4 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim != 3:
        raise _bad(key, f"an image must be [H, W, 3] or [3, H, W] (or JPEG/PNG bytes), got shape {list(arr.shape)}")
    if arr.shape[-1] == 3:
        hwc = arr
    elif arr.shape[0] == 3:
        hwc = arr.transpose(1, 2, 0)
    else:
        raise _bad(key, f"an image must have 3 channels first or last (RGB), got shape {list(arr.shape)}")
    if hwc.dtype == np.uint8:
        pass
    elif np.issubdtype(hwc.dtype, np.floating):
        f = hwc.astype(np.float64)
        if not np.isfinite(f).all():
            raise _bad(key, "a float image must be finite")
        lo, hi = float(f.min()), float(f.max())
        if lo < -_FLOAT_SLACK or hi > 1.0 + _FLOAT_SLACK:
            raise _bad(
                key,
                f"a float image must be in [0, 1] (got values in [{lo:g}, {hi:g}]); "
                "send uint8 for 0..255 pixels",
            )
        hwc = np.clip(np.rint(f * 255.0), 0, 255).astype(np.uint8)
    else:
        raise _bad(key, f"an image must be uint8 or float in [0, 1], got dtype {hwc.dtype}")
    h, w = int(hwc.shape[0]), int(hwc.shape[1])
    return pb.Image(camera=camera, height=h, width=w, rgb8=np.ascontiguousarray(hwc).tobytes())


def _state(key: str, value: Any) -> list[float]:
    arr = _as_numpy(value)
    if arr.ndim == 2 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim != 1:
        raise _bad(key, f"the state must be a vector [S] (or [1, S]), got shape {list(arr.shape)}")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise _bad(key, f"the state must be numbers, got dtype {arr.dtype}")
    return arr.astype(np.float32).tolist()


def _text(key: str, value: Any) -> str:
    if isinstance(value, (list, tuple)) and len(value) == 1:
        value = value[0]
    if isinstance(value, bytes):
        value = value.decode("utf-8")
    if not isinstance(value, str):
        raise _bad(key, f"the task must be a str, got {type(value).__name__}")
    return value


def _tokens(key: str, value: Any) -> list[int]:
    arr = _as_numpy(value)
    if arr.ndim == 2 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim != 1 or not (np.issubdtype(arr.dtype, np.integer) or arr.size == 0):
        raise _bad(key, f"token ids must be a vector of ints, got shape {list(arr.shape)} dtype {arr.dtype}")
    if arr.size and int(arr.min()) < 0:
        raise _bad(key, f"token ids must be >= 0, got {int(arr.min())}")
    return [int(t) for t in arr]


def build_observation(obs: Mapping[str, Any], cameras: Optional[Sequence[str]]) -> tuple[Any, KeyMap]:
    """``obs`` as a proto ``Observation`` and the map back from its fields to ``obs``'s keys.

    ``cameras`` (the model's short camera names) decides whether a bare key is a camera;
    without it (the server not reached yet) every unrecognised bare key is taken for one and
    the server checks it.
    """
    if not isinstance(obs, Mapping):
        raise InvalidArgument(f"an observation must be a dict, got {type(obs).__name__}")
    images: list[Any] = []
    keys = KeyMap()
    seen_cameras: dict[str, str] = {}
    state_key = text_key = token_key = None
    state: list[float] = []
    text = ""
    tokens: list[int] = []
    for key, value in obs.items():
        if not isinstance(key, str):
            raise InvalidArgument(f"observation keys must be str, got {key!r}")
        if key in IGNORED_KEYS or key.endswith("_is_pad") or key.startswith("next."):
            continue
        if key in STATE_KEYS:
            if state_key is not None:
                raise _bad(key, f"the state is given twice (also as {state_key!r})")
            state_key, state = key, _state(key, value)
        elif key in TEXT_KEYS:
            if text_key is not None:
                raise _bad(key, f"the task is given twice (also as {text_key!r})")
            text_key, text = key, _text(key, value)
        elif key in TOKEN_KEYS:
            token_key, tokens = key, _tokens(key, value)
        else:
            if key.startswith(IMAGE_PREFIX):
                camera = key[len(IMAGE_PREFIX):]
            elif cameras is None or key in cameras:
                camera = key
            else:
                raise _bad(
                    key,
                    "unknown key; expected observation.images.<camera> or <camera> with a camera "
                    f"in {list(cameras)}, observation.state / state, task / instruction, or token_ids",
                )
            if cameras is not None and camera not in cameras:
                raise _bad(key, f"unknown camera {camera!r}; the model's cameras are {list(cameras)}")
            if camera in seen_cameras:
                raise _bad(key, f"camera {camera!r} is given twice (also as {seen_cameras[camera]!r})")
            seen_cameras[camera] = key
            keys[f"observation.images[{len(images)}]"] = key
            images.append(image_to_proto(key, camera, value))
    if state_key:
        keys["observation.state"] = state_key
    if text_key:
        keys["observation.instruction"] = text_key
    if token_key:
        keys["observation.token_ids"] = token_key
    msg = pb.Observation(images=images, state=state, instruction=text, token_ids=tokens)
    return msg, keys


def noise_to_proto(noise: Any, name: str = "noise") -> Any:
    """Explicit noise, float32 ``[N, horizon, max_action_dim]`` (``[H, D]`` for N = 1)."""
    arr = _as_numpy(noise).astype(np.float32, copy=False)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3:
        raise InvalidArgument(f"{name}: must be [count, horizon, max_action_dim], got shape {list(arr.shape)}", field=name)
    n, h, d = arr.shape
    return pb.Noise(count=n, horizon=h, dim=d, values=np.ascontiguousarray(arr).ravel().tolist())


def chunk_to_proto(chunk: Any, name: str) -> Any:
    """A chunk float ``[horizon, action_dim]`` in robot units as a proto ``Chunk``."""
    arr = _as_numpy(chunk).astype(np.float32, copy=False)
    if arr.ndim != 2:
        raise InvalidArgument(f"{name}: a chunk must be [horizon, action_dim], got shape {list(arr.shape)}", field=name)
    h, a = arr.shape
    return pb.Chunk(horizon=h, action_dim=a, values=np.ascontiguousarray(arr).ravel().tolist())
