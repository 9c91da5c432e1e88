"""Rollout frames as animated GIFs (Pillow): to files and to TensorBoard image summaries."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from PIL import Image


def gif_bytes(frames: list[np.ndarray], fps: int = 20, every: int = 2) -> bytes:
    """frames: (H, W, 3) uint8 each; every ``every``-th frame is kept."""
    images = [Image.fromarray(f) for f in frames[::every]]
    buffer = io.BytesIO()
    images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 * every / fps), loop=0)
    return buffer.getvalue()


def write_gif(path: str | Path, frames: list[np.ndarray], fps: int = 20) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(gif_bytes(frames, fps))


def add_gif_summary(writer, tag: str, frames: list[np.ndarray], step: int, fps: int = 20) -> None:
    """What SummaryWriter.add_video writes (an animated GIF image summary), without moviepy."""
    from tensorboard.compat.proto.summary_pb2 import Summary

    height, width = frames[0].shape[:2]
    image = Summary.Image(height=height, width=width, colorspace=3, encoded_image_string=gif_bytes(frames, fps))
    writer._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), step)
