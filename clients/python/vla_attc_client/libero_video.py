"""Episode videos for ``eval_libero --video DIR``: one MP4 per episode, the clutch drawn in.

Each frame is the agentview and the wrist camera as the policy sees them (rotated upright,
as LeRobot's ``LiberoEnv.render``), scaled to at least 256 px, over a status bar: the mode,
the step and the policy call, whether the chunk being executed was deliberated (orange) or
not (grey), its uncertainty against the threshold (a meter with the threshold's tick), the
candidate count and the winner. Written with PyAV (its wheel bundles FFmpeg with libx264),
H.264, 20 fps (LIBERO's control rate).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

BAR = 56  # status bar height, px
MIN_SIDE = 256


@dataclass
class Decision:
    """What the clutch did for the chunk being executed."""

    mode: str
    call: int
    triggered: bool
    uncertainty: float
    threshold: float
    candidates: int
    winner: int


def _upscale(img: np.ndarray, side: int) -> np.ndarray:
    f = max(1, -(-side // img.shape[0]))
    return img if f == 1 else np.repeat(np.repeat(img, f, axis=0), f, axis=1)


def _font(size: int) -> Any:
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size)
    except TypeError:  # Pillow < 10.1: the fixed bitmap font
        return ImageFont.load_default()


def compose_frame(
    images: Sequence[np.ndarray],
    step: int,
    max_steps: int,
    decision: Optional[Decision],
    success: bool = False,
) -> np.ndarray:
    """One video frame (HxWx3 uint8, sides multiples of 16)."""
    from PIL import Image, ImageDraw

    side = max(MIN_SIDE, max(i.shape[0] for i in images))
    tiles = [_upscale(np.asarray(i), side)[:side, :side] for i in images]
    top = np.concatenate(tiles, axis=1)
    w = top.shape[1]
    w16 = -(-w // 16) * 16
    h16 = -(-(side + BAR) // 16) * 16
    frame = np.zeros((h16, w16, 3), dtype=np.uint8)
    frame[:side, :w] = top
    im = Image.fromarray(frame)
    d = ImageDraw.Draw(im)
    y0 = side
    small, big = _font(13), _font(16)
    if decision is None:
        color, label = (60, 60, 60), "no policy call yet"
    elif decision.triggered:
        color, label = (214, 110, 0), f"DELIBERATED  {decision.candidates} candidates, winner {decision.winner}"
    else:
        color, label = (70, 70, 70), "not deliberated (first sample)"
    d.rectangle([0, y0, w16, h16], fill=color)
    head = f"{decision.mode.upper() if decision else ''}  step {step}/{max_steps}"
    if decision is not None:
        head += f"  call {decision.call}"
    if success:
        head += "  SUCCESS"
    d.text((6, y0 + 3), head, fill=(255, 255, 255), font=big)
    d.text((6, y0 + 23), label, fill=(255, 255, 255), font=small)
    if decision is not None and decision.mode == "always":
        d.text((w16 - 190, y0 + 23), f"u={float(decision.uncertainty):.3g}", fill=(255, 255, 255), font=small)
    elif decision is not None and decision.mode == "auto":
        # uncertainty meter: full scale = 2 x threshold (or the value itself), tick at the threshold
        u, thr = float(decision.uncertainty), float(decision.threshold)
        scale = max(2.0 * thr, u, 1e-9)
        mx0, mx1, my0, my1 = 6, w16 - 6, y0 + 41, y0 + 51
        d.rectangle([mx0, my0, mx1, my1], outline=(255, 255, 255), fill=(30, 30, 30))
        fill_to = mx0 + int((mx1 - mx0) * min(u / scale, 1.0))
        d.rectangle([mx0, my0, fill_to, my1], fill=(255, 60, 40) if u > thr else (80, 200, 120))
        tx = mx0 + int((mx1 - mx0) * min(thr / scale, 1.0))
        d.line([tx, my0 - 3, tx, my1 + 3], fill=(255, 255, 0), width=2)
        d.text((w16 - 190, y0 + 23), f"u={u:.3g}  thr={thr:.3g}", fill=(255, 255, 255), font=small)
    return np.asarray(im)


class EpisodeVideo:
    """An MP4 being written; ``finish(name)`` closes it and renames it into place.

    Encoded in-process with PyAV (H.264, yuv420p): no ffmpeg subprocess is forked beside the
    env's gRPC channel (a fork there broke the channel's poller in a trial with imageio).
    """

    def __init__(self, directory: str | Path, fps: int = 20) -> None:
        import av

        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.tmp = self.dir / f".episode-{os.getpid()}-{id(self)}.mp4"
        self._container = av.open(str(self.tmp), mode="w")
        self._fps = fps
        self._stream: Any = None
        self.frames = 0

    def add(self, frame: np.ndarray) -> None:
        import av

        if self._stream is None:
            codec = "libx264" if "libx264" in av.codecs_available else "mpeg4"
            self._stream = self._container.add_stream(codec, rate=self._fps)
            self._stream.width = frame.shape[1]
            self._stream.height = frame.shape[0]
            self._stream.pix_fmt = "yuv420p"
            if codec == "libx264":
                self._stream.options = {"crf": "23", "preset": "veryfast"}
        vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
        for packet in self._stream.encode(vf):
            self._container.mux(packet)
        self.frames += 1

    def _close(self) -> None:
        if self._stream is not None:
            for packet in self._stream.encode():
                self._container.mux(packet)
        self._container.close()

    def finish(self, name: str) -> Path:
        self._close()
        out = self.dir / name
        os.replace(self.tmp, out)
        return out

    def abort(self) -> None:
        try:
            self._container.close()
        finally:
            self.tmp.unlink(missing_ok=True)


def check_video_support() -> None:
    """Raises a clear error when PyAV or Pillow is missing."""
    try:
        import av  # noqa: F401
        import PIL  # noqa: F401
    except Exception as e:  # noqa: BLE001
        raise RuntimeError(f"--video needs av (PyAV) and pillow: pip install av pillow ({e})") from e
