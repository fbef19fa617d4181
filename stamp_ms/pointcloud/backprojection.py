"""Depth image -> 3-D points in the world frame, from the camera's own model parameters.

Conventions are MuJoCo's (and OpenGL's): the camera looks along its -z axis,
+y is up in the image and +x to the right; `cam_xmat` maps camera axes to world
axes. Using the simulator's camera pose directly (instead of a hand-tuned
rotation, as DP3 does because of a camera-index bug) keeps clouds in the
world frame for every camera.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class CameraPose:
    """A pinhole camera: intrinsics and the world pose of its optical frame."""

    name: str
    width: int
    height: int
    fovy_deg: float
    position: tuple[float, float, float]  # world position of the optical centre
    rotation: tuple[tuple[float, float, float], ...]  # 3x3, columns are camera x, y, z in world

    @property
    def intrinsics(self) -> np.ndarray:
        return pinhole_intrinsics(self.fovy_deg, self.height, self.width)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["intrinsics"] = self.intrinsics.tolist()
        d["convention"] = "mujoco: camera looks along -z, +y up; rotation maps camera axes to world"
        return d


def pinhole_intrinsics(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """3x3 intrinsics for square pixels and a vertical field of view (MuJoCo's `fovy`)."""
    f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def depth_to_camera_points(depth: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """(H, W) linear depth along the optical axis -> (H*W, 3) points in the camera frame.

    Row 0 is the top of the image. Pixel centres sit at +0.5.
    """
    h, w = depth.shape
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    u = np.arange(w, dtype=np.float64) + 0.5
    v = np.arange(h, dtype=np.float64) + 0.5
    uu, vv = np.meshgrid(u, v)
    d = depth.astype(np.float64)
    x = (uu - cx) / fx * d
    y = -(vv - cy) / fy * d  # image rows go down, camera +y goes up
    z = -d  # the camera looks along -z
    return np.stack([x, y, z], axis=-1).reshape(-1, 3)


def depth_to_world_points(depth: np.ndarray, camera: CameraPose) -> np.ndarray:
    """(H, W) linear depth -> (H*W, 3) world-frame points, float64."""
    pts_cam = depth_to_camera_points(depth, camera.intrinsics)
    rot = np.asarray(camera.rotation, dtype=np.float64)
    pos = np.asarray(camera.position, dtype=np.float64)
    return pts_cam @ rot.T + pos
