"""Rollout videos: the camera image beside the point cloud the policy saw, as MP4 (imageio + ffmpeg).

The cloud is drawn from a fixed oblique view (orthographic, far points first,
coloured by height) of the box the episode's points fill (`cloud_bounds` over
all its frames), so a video's frames share their framing and the objects fill
the panel instead of a crop box that may be much larger. Each frame says its
step; a bar on top turns green, with the word "success", once the episode has
succeeded.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from stamp_ms.atomic_files import atomic_path

BACKGROUND = np.array([28, 28, 32], dtype=np.uint8)
SUCCESS_BAR = (np.array([150, 150, 150], dtype=np.uint8), np.array([40, 190, 60], dtype=np.uint8))
_FONT = ImageFont.load_default(size=14)


def _view_rotation(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """World -> view: rows are the view's right, up and depth axes."""
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(el), -np.sin(el)], [0, np.sin(el), np.cos(el)]])
    to_view = np.array([[1, 0, 0], [0, 0, 1], [0, 1, 0]])  # x right, z up, y into the screen
    return to_view @ rx @ rz


def cloud_image(points: np.ndarray, low: Sequence[float], high: Sequence[float], size: int = 256,
                azimuth_deg: float = 150.0, elevation_deg: float = 35.0, radius_px: int = 1) -> np.ndarray:
    """(N, 3) world points inside the box low..high -> (size, size, 3) uint8 picture."""
    from matplotlib import colormaps  # here, not at the top: every evaluating program imports this module

    low, high = np.asarray(low, float), np.asarray(high, float)
    centre, half = (low + high) / 2, 0.6 * float(np.max(high - low))  # the box's longest side, with a margin
    view = (points - centre) @ _view_rotation(azimuth_deg, elevation_deg).T  # (N, 3): right, up, depth
    u = ((view[:, 0] / half + 1) * 0.5 * (size - 1)).round().astype(int)
    v = ((1 - (view[:, 1] / half + 1) * 0.5) * (size - 1)).round().astype(int)
    height = np.clip((points[:, 2] - low[2]) / max(high[2] - low[2], 1e-9), 0, 1)
    colours = (colormaps["viridis"](height)[:, :3] * 255).astype(np.uint8)
    img = np.empty((size, size, 3), dtype=np.uint8)
    img[:] = BACKGROUND
    order = np.argsort(-view[:, 2])  # far first, near points paint over them
    for du in range(-radius_px, radius_px + 1):
        for dv in range(-radius_px, radius_px + 1):
            uu, vv = u[order] + du, v[order] + dv
            ok = (uu >= 0) & (uu < size) & (vv >= 0) & (vv < size)
            img[vv[ok], uu[ok]] = colours[order][ok]
    return img


def cloud_bounds(clouds: Sequence[np.ndarray], margin: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """The box (low, high) that holds every point of `clouds`, grown by `margin` of its size on each side (1 cm at
    least, so a flat or single-point cloud still has a box)."""
    pts = np.concatenate([np.asarray(c, float).reshape(-1, 3) for c in clouds])
    low, high = pts.min(axis=0), pts.max(axis=0)
    pad = np.maximum(margin * (high - low), 0.01)
    return low - pad, high + pad


def _resize_nearest(img: np.ndarray, size: int) -> np.ndarray:
    rows = (np.arange(size) * img.shape[0] / size).astype(int)
    cols = (np.arange(size) * img.shape[1] / size).astype(int)
    return img[rows][:, cols]


def _label(frame: np.ndarray, text: str, xy: tuple[int, int], colour: tuple[int, int, int]) -> None:
    """Draw `text` on a dark box at `xy` (top-left) into `frame`, in place."""
    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    box = draw.textbbox(xy, text, font=_FONT)
    draw.rectangle((box[0] - 3, box[1] - 2, box[2] + 3, box[3] + 2), fill=tuple(int(c) for c in BACKGROUND))
    draw.text(xy, text, fill=colour, font=_FONT)
    frame[:] = np.asarray(image)


def compose_frame(rgb: np.ndarray, points: np.ndarray, low: Sequence[float], high: Sequence[float],
                  success: bool, size: int = 256, step: int | None = None, steps: int | None = None) -> np.ndarray:
    """Camera image | cloud picture, (size, 2*size, 3), with the success bar on top and, given `step` (of `steps`),
    the step counter."""
    frame = np.concatenate([_resize_nearest(rgb, size), cloud_image(points, low, high, size, radius_px=2 if len(points) <= 512 else 1)],
                           axis=1)
    frame[:6] = SUCCESS_BAR[int(bool(success))]
    if step is not None:
        _label(frame, f"step {step}" + (f" / {steps}" if steps else ""), (8, 12), (235, 235, 235))
    if success:
        _label(frame, "success", (size + 8, 12), tuple(int(c) for c in SUCCESS_BAR[1]))
    return frame


def write_video(path: str | os.PathLike, frames: Sequence[np.ndarray], fps: int = 20) -> Path:
    """Encode H.264 MP4 (yuv420p: opens in browsers and players); written under a temp name, then renamed."""
    import imageio.v2 as imageio

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, imageio.get_writer(tmp, fps=fps, codec="libx264", quality=7, macro_block_size=16) as w:
        for f in frames:
            w.append_data(f)
    return Path(path)
