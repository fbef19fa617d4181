"""Point-cloud operations: depth back-projection, workspace crop, farthest-point sampling."""

from stamp_ms.pointcloud.backprojection import CameraPose, depth_to_camera_points, depth_to_world_points, pinhole_intrinsics
from stamp_ms.pointcloud.crop_box import CropBox
from stamp_ms.pointcloud.sampling import SampledCloud, crop, farthest_point_sample, make_cloud, remove_outliers

__all__ = [
    "CameraPose",
    "CropBox",
    "SampledCloud",
    "crop",
    "depth_to_camera_points",
    "depth_to_world_points",
    "farthest_point_sample",
    "make_cloud",
    "pinhole_intrinsics",
    "remove_outliers",
]
