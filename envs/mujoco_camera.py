"""Depth (and colour) from a named MuJoCo camera, turned into a workspace point cloud.

Each environment owns its own `mujoco.Renderer`: gymnasium's shared renderer
corrupts frames when several environments live in one process (MetaWorld
#448). `mujoco.Renderer` already returns linear depth in metres along the
optical axis, so no z-buffer conversion is needed here.
"""

from __future__ import annotations

import os

import mujoco
import numpy as np

from envs.base import ObsConfig
from stamp_ms.errors import StampError
from stamp_ms.pointcloud import CameraPose, CropBox, SampledCloud, depth_to_world_points, make_cloud


def _camera_id(model: mujoco.MjModel, name: str) -> int:
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if cam < 0:
        names = [model.camera(i).name for i in range(model.ncam)]
        raise StampError(f"camera {name!r} is not in this model; cameras: {', '.join(names)}")
    return cam


class MujocoDepthCamera:
    def __init__(self, model: mujoco.MjModel, config: ObsConfig) -> None:
        self.config = config
        self.cam_id = _camera_id(model, config.camera)
        self.image_cams = {name: _camera_id(model, name) for name in config.images}  # obs/images/<name>
        self.model = model
        self.fovy = float(model.cam_fovy[self.cam_id])
        self.box = CropBox(config.crop_low, config.crop_high)
        try:
            self._renderer = mujoco.Renderer(model, config.height, config.width)
        except mujoco.FatalError as e:
            raise StampError(
                f"MuJoCo could not open an offscreen renderer ({e}) with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}. "
                "Set MUJOCO_GL=egl before mujoco is first imported, and install Mesa's EGL "
                "(`bash scripts/setup_system.sh`)."
            ) from e

    def pose(self, data: mujoco.MjData) -> CameraPose:
        return CameraPose(
            name=self.config.camera,
            width=self.config.width,
            height=self.config.height,
            fovy_deg=self.fovy,
            position=tuple(float(v) for v in data.cam_xpos[self.cam_id]),
            rotation=tuple(tuple(float(v) for v in row) for row in data.cam_xmat[self.cam_id].reshape(3, 3)),
        )

    def render_depth(self, data: mujoco.MjData) -> np.ndarray:
        r = self._renderer
        r.enable_depth_rendering()
        r.update_scene(data, camera=self.cam_id)
        depth = r.render().copy()
        r.disable_depth_rendering()
        return depth

    def render_rgb(self, data: mujoco.MjData, upright: bool = False, shadows: bool = True, camera: int | None = None) -> np.ndarray:
        """The colour image of the cloud's camera (or of camera id `camera`), pixel-aligned with `render_depth`;
        `upright` turns it 180 degrees when the camera's image-up axis points below the horizon (MetaWorld's corner
        cameras), for people to look at. `shadows=False` renders ~3x faster on Mesa's software rasteriser
        (80 -> 25 ms at 128x128)."""
        cam = self.cam_id if camera is None else camera
        r = self._renderer
        r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = shadows
        r.update_scene(data, camera=cam)
        img = r.render().copy()
        if upright and data.cam_xmat[cam].reshape(3, 3)[2, 1] < 0:  # column 1 = the camera's up axis in world
            img = img[::-1, ::-1].copy()
        return img

    def render_geom_ids(self, data: mujoco.MjData) -> np.ndarray:
        """(H*W,) id of the geom each pixel sees (-1: background or a visible site, e.g. a goal marker),
        aligned with `world_points`."""
        r = self._renderer
        r.enable_segmentation_rendering()
        r.update_scene(data, camera=self.cam_id)
        seg = r.render()
        r.disable_segmentation_rendering()
        return np.where(seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM, seg[..., 0], -1).reshape(-1)

    def world_points(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray | None]:
        """All pixels as world points (uncropped), with colours when the config asks for them."""
        pts = depth_to_world_points(self.render_depth(data), self.pose(data))
        rgb = self.render_rgb(data).reshape(-1, 3) if self.config.rgb else None
        return pts, rgb

    def labelled_points(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """The uncropped back-projected cloud and each point's geom id (-1: none), to check what the camera sees."""
        return self.world_points(data)[0], self.render_geom_ids(data)

    def cloud(self, data: mujoco.MjData) -> SampledCloud:
        pts, rgb = self.world_points(data)
        return make_cloud(pts, self.box, self.config.num_points, rgb, outliers=self.config.remove_outliers)

    def observation(self, data: mujoco.MjData, agent_pos: np.ndarray, full_state: np.ndarray) -> dict[str, np.ndarray]:
        """The observation dict of `envs.base` for the current state, with the adapter's own state vectors."""
        cloud = self.cloud(data)
        obs = {
            "point_cloud": cloud.points,
            "agent_pos": np.asarray(agent_pos, dtype=np.float32),
            "full_state": np.asarray(full_state, dtype=np.float32),
            "num_padded": np.int32(cloud.num_padded),
        }
        if cloud.rgb is not None:
            obs["point_rgb"] = cloud.rgb
        for name, cam in self.image_cams.items():  # upright and with shadows: as a person, or an image encoder, sees it
            obs[f"images/{name}"] = self.render_rgb(data, upright=True, camera=cam)
        return obs

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
