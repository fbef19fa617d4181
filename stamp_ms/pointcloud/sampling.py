"""Workspace crop and farthest-point sampling (Open3D) to a fixed number of points."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from stamp_ms.errors import PointCloudError


@dataclass(frozen=True)
class CropBox:
    """Axis-aligned box in world coordinates (metres); points outside are dropped."""

    low: tuple[float, float, float]
    high: tuple[float, float, float]

    def __post_init__(self) -> None:
        if len(self.low) != 3 or len(self.high) != 3 or any(lo >= hi for lo, hi in zip(self.low, self.high)):
            raise ValueError(f"crop box needs 3 lows strictly below 3 highs, got low={self.low} high={self.high}")

    def contains(self, points: np.ndarray) -> np.ndarray:
        lo, hi = np.asarray(self.low), np.asarray(self.high)
        return np.all((points >= lo) & (points <= hi), axis=-1)


@dataclass
class SampledCloud:
    """A cloud of exactly N points; `num_padded` > 0 when the crop held fewer than N."""

    points: np.ndarray  # (N, 3) float32
    rgb: np.ndarray | None  # (N, 3) uint8
    num_padded: int


def crop(points: np.ndarray, box: CropBox, rgb: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    keep = box.contains(points)
    return points[keep], (rgb[keep] if rgb is not None else None)


def farthest_point_sample(points: np.ndarray, num_points: int, rgb: np.ndarray | None = None) -> SampledCloud:
    """Deterministic FPS (Open3D, starting at point 0) to exactly `num_points`.

    With fewer input points than `num_points`, all points are kept and the
    cloud is padded by repeating them in order; `num_padded` says how many.
    """
    n_in = len(points)
    if n_in == 0:
        raise PointCloudError(
            "the point cloud is empty after cropping: the crop box holds no points. "
            "Check the camera name and widen the crop box (--crop-low/--crop-high)."
        )
    if not np.all(np.isfinite(points)):
        raise PointCloudError(
            f"the point cloud has {int((~np.isfinite(points)).any(axis=-1).sum())} non-finite points (NaN/inf); "
            "this usually means an invalid depth render. Nothing was stored."
        )
    if n_in <= num_points:
        idx = np.arange(num_points) % n_in
        pts = points[idx]
        col = rgb[idx] if rgb is not None else None
        return SampledCloud(pts.astype(np.float32), col, num_points - n_in)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    if rgb is not None:
        pcd.colors = o3d.utility.Vector3dVector(rgb.astype(np.float64) / 255.0)
    down = pcd.farthest_point_down_sample(num_points)
    pts = np.asarray(down.points, dtype=np.float32)
    col = np.rint(np.asarray(down.colors) * 255.0).astype(np.uint8) if rgb is not None else None
    return SampledCloud(pts, col, 0)


def make_cloud(points: np.ndarray, box: CropBox, num_points: int, rgb: np.ndarray | None = None) -> SampledCloud:
    """Crop to the workspace, then FPS to `num_points`: the observation every adapter returns."""
    if not np.all(np.isfinite(points)):
        raise PointCloudError("the back-projected cloud has NaN/inf points: the depth image is invalid. Nothing was stored.")
    kept, kept_rgb = crop(points, box, rgb)
    return farthest_point_sample(kept, num_points, kept_rgb)
