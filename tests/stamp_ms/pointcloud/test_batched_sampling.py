"""Torch batched crop + FPS (for GPU simulation) against the Open3D path that made the training data."""

import numpy as np
import pytest
import torch

from stamp_ms.errors import PointCloudError
from stamp_ms.pointcloud import CropBox, make_cloud
from stamp_ms.pointcloud.batched_sampling import batched_farthest_point_sample, coverage, crop_mask

BOX = CropBox((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))


def clouds(batch, points, seed=0):
    return np.random.default_rng(seed).normal(scale=0.8, size=(batch, points, 3)).astype(np.float32)


def test_batched_fps_picks_the_points_open3d_picks_in_the_same_order():
    pts = clouds(3, 3000)
    t = torch.as_tensor(pts)
    idx, padded = batched_farthest_point_sample(t, crop_mask(t, BOX), 256)
    assert idx.shape == (3, 256) and padded.tolist() == [0, 0, 0]
    for b in range(3):
        ref = make_cloud(pts[b], BOX, 256)
        np.testing.assert_array_equal(idx[b].numpy(), ref.indices)  # same samples, Open3D's (input) order
        np.testing.assert_array_equal(pts[b][idx[b].numpy()], ref.points)


@pytest.mark.gpu
def test_batched_fps_on_cuda_equals_open3d():
    pts = clouds(4, 3000, seed=5)
    t = torch.as_tensor(pts, device="cuda")
    idx, padded = batched_farthest_point_sample(t, crop_mask(t, BOX), 512)
    assert idx.device.type == "cuda" and padded.tolist() == [0, 0, 0, 0]
    for b in range(4):
        np.testing.assert_array_equal(idx[b].cpu().numpy(), make_cloud(pts[b], BOX, 512).indices)


def test_rows_with_few_points_repeat_them_in_order_and_count_the_padding():
    pts = clouds(2, 400, seed=1)
    t = torch.as_tensor(pts)
    keep = crop_mask(t, BOX)
    keep[1, 30:] = False  # row 1: only what survives among the first 30 points
    idx, padded = batched_farthest_point_sample(t, keep, 128)
    for b in range(2):
        kept = np.flatnonzero(keep[b].numpy())
        ref = make_cloud(pts[b][kept], CropBox((-9, -9, -9), (9, 9, 9)), 128)
        np.testing.assert_array_equal(idx[b].numpy(), kept[ref.indices])
        assert padded[b] == ref.num_padded
    assert padded[1] > 0 and padded[0] == 0


def test_coverage_matches_open3d_and_dropped_points_are_never_sampled():
    pts = clouds(1, 5000, seed=2)
    pts[0, :2000] += 5.0  # outside the box
    t = torch.as_tensor(pts)
    keep = crop_mask(t, BOX)
    idx, _ = batched_farthest_point_sample(t, keep, 512)
    assert keep[0, idx[0]].all()
    ref = make_cloud(pts[0], BOX, 512)
    inside = t[0][keep[0]]
    ours, theirs = coverage(inside, t[0, idx[0]]), coverage(inside, torch.as_tensor(ref.points))
    assert abs(ours - theirs) <= 0.02 * theirs, (ours, theirs)


def test_an_empty_crop_names_the_env_and_what_to_do():
    t = torch.as_tensor(clouds(2, 100))
    keep = torch.ones(2, 100, dtype=torch.bool)
    keep[1] = False
    with pytest.raises(PointCloudError, match=r"env\(s\) \[1\].*widen the crop box"):
        batched_farthest_point_sample(t, keep, 16)


def test_rows_with_many_few_and_no_points_together_each_get_their_own_sample():
    """The GPU path's mix: one row with more kept points than N (sampled over its kept points only), one with fewer
    (repeated), one with none (allowed: num_padded == N flags it), in one call."""
    pts = clouds(3, 2000, seed=4)
    t = torch.as_tensor(pts)
    keep = crop_mask(t, BOX)
    keep[1, 40:] = False
    keep[2] = False
    idx, padded = batched_farthest_point_sample(t, keep, 128, allow_empty=True)
    for b in (0, 1):
        kept = np.flatnonzero(keep[b].numpy())
        ref = make_cloud(pts[b][kept], CropBox((-9, -9, -9), (9, 9, 9)), 128)
        np.testing.assert_array_equal(idx[b].numpy(), kept[ref.indices])
        assert padded[b] == ref.num_padded
    assert padded.tolist()[0] == 0 and 0 < padded.tolist()[1] < 128 and padded.tolist()[2] == 128
