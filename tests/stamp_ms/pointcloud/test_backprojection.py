import numpy as np

from stamp_ms.pointcloud import CameraPose, depth_to_world_points, pinhole_intrinsics


def test_intrinsics_from_fovy():
    k = pinhole_intrinsics(90.0, 100, 200)
    assert np.isclose(k[1, 1], 50.0)  # tan(45 deg) = 1: half the height
    assert np.allclose(k[:2, 2], [100.0, 50.0])


def test_plane_facing_camera_lands_at_its_depth():
    # Camera at (0, 0, 2) looking down (-z of the camera = -z of the world): identity rotation.
    cam = CameraPose("c", 32, 24, 60.0, (0.0, 0.0, 2.0), ((1, 0, 0), (0, 1, 0), (0, 0, 1)))
    pts = depth_to_world_points(np.full((24, 32), 1.5), cam)
    assert np.allclose(pts[:, 2], 0.5)
    # Image top row maps to +y, left column to -x.
    grid = pts.reshape(24, 32, 3)
    assert grid[0, 0, 1] > 0 > grid[-1, 0, 1]
    assert grid[0, 0, 0] < 0 < grid[0, -1, 0]
    # The field of view matches fovy: vertical extent at distance d is 2 d tan(fovy/2) (pixel centres).
    extent = grid[0, 0, 1] - grid[-1, 0, 1]
    assert np.isclose(extent, 2 * 1.5 * np.tan(np.deg2rad(30)) * (23 / 24), rtol=1e-6)


def test_rotated_camera_maps_optical_axis():
    # Camera looking along world +x: camera -z -> world +x, camera +y -> world +z.
    rot = np.array([[0, 0, -1], [-1, 0, 0], [0, 1, 0]], dtype=float)  # columns: cam x, y, z in world
    cam = CameraPose("c", 9, 9, 45.0, (1.0, 2.0, 3.0), tuple(map(tuple, rot)))
    pts = depth_to_world_points(np.full((9, 9), 4.0), cam).reshape(9, 9, 3)
    assert np.allclose(pts[4, 4], [5.0, 2.0, 3.0])
