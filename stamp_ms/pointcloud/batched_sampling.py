"""Crop and farthest-point sampling of many clouds at once, in torch, on the simulator's device.

ManiSkill's GPU simulation renders hundreds of clouds per step; Open3D, one cloud at a time on
the CPU, would be the bottleneck. This is the same algorithm as `sampling.make_cloud` (greedy
FPS from the first kept point, ties to the lowest index, the samples returned in input order as
Open3D returns them; fewer kept points than N are repeated in order and counted in `num_padded`),
in float32 over a batch: every kept point of a row is a candidate, dropped points (invalid pixels,
background, outside the crop) never are.
"""

from __future__ import annotations

import torch

from stamp_ms.errors import EmptyCloudError
from stamp_ms.pointcloud.crop_box import CropBox


def crop_mask(points: torch.Tensor, box: CropBox) -> torch.Tensor:
    """(B, P, 3) -> (B, P) bool: inside the box (bounds included, as `CropBox.contains`)."""
    lo = torch.as_tensor(box.low, dtype=points.dtype, device=points.device)
    hi = torch.as_tensor(box.high, dtype=points.dtype, device=points.device)
    return ((points >= lo) & (points <= hi)).all(dim=-1)


def batched_farthest_point_sample(points: torch.Tensor, keep: torch.Tensor, num_points: int,
                                  dtype: torch.dtype = torch.float32, allow_empty: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """FPS of the kept points of every row to exactly `num_points`.

    points (B, P, 3), keep (B, P) bool -> indices (B, N) into P, num_padded (B,); gather with
    `points.gather(1, indices[..., None].expand(-1, -1, 3))`.
    A row with no kept point is an error (its crop is empty), as in `make_cloud`; with `allow_empty` it gets index 0
    repeated and num_padded == num_points, the one value a row with any kept point never has. Distances are in `dtype`: float32
    on the GPU path (a near-tie may break otherwise than Open3D's float64), float64 where it stands in for Open3D.
    """
    if points.ndim != 3 or keep.shape != points.shape[:2]:
        raise ValueError(f"points must be (B, P, 3) and keep (B, P); got {tuple(points.shape)} and {tuple(keep.shape)}")
    count = keep.sum(dim=1)  # (B,)
    if not allow_empty and bool((count == 0).any()):
        rows = torch.nonzero(count == 0).flatten().tolist()
        raise EmptyCloudError(f"the point cloud of env(s) {rows} is empty after cropping: the crop box holds no points. "
                              "Check the camera and widen the crop box (--crop-low/--crop-high).")
    B = points.shape[0]
    device = points.device
    rows = torch.arange(B, device=device)
    # kept points in their input order: order[b, k] is the k-th kept point of row b (stable sort keeps the order)
    order = torch.sort((~keep).to(torch.int8), dim=1, stable=True).indices
    # rows that hold at most N points keep all of them, repeated in order (Open3D path: no sampling)
    cyclic = torch.arange(num_points, device=device)[None] % count.clamp(min=1)[:, None]
    repeated = order.gather(1, cyclic)
    if bool((count <= num_points).all()):
        return repeated, (num_points - count).clamp(min=0)
    # greedy FPS over the kept points only, gathered in input order (K = the most any row keeps): padding rows get
    # distance -1, which the non-negative distances never lower, so argmax never picks them; ties go to the lowest
    # index (argmax's first maximum), which in input order is Open3D's rule
    K = int(count.max())
    order = order[:, :K]
    pts = points.gather(1, order[..., None].expand(-1, -1, 3)).to(dtype)
    valid = torch.arange(K, device=device)[None] < count[:, None]
    dist = torch.where(valid, torch.full((B, K), float("inf"), dtype=dtype, device=device), torch.full((B, K), -1.0, dtype=dtype, device=device))
    chosen = torch.zeros(B, num_points, dtype=torch.long, device=device)
    for k in range(1, num_points):
        last = pts[rows, chosen[:, k - 1]]  # (B, 3)
        dist = torch.minimum(dist, ((pts - last[:, None]) ** 2).sum(dim=-1))
        chosen[:, k] = dist.argmax(dim=1)
    chosen = order.gather(1, chosen).sort(dim=1).values  # Open3D's order: selected points in input order
    sampled = torch.where((count <= num_points)[:, None], repeated, chosen)
    return sampled, (num_points - count).clamp(min=0)


def coverage(points: torch.Tensor, sample: torch.Tensor) -> float:
    """Mean distance from each point of a cloud (P, 3) to its nearest sample (N, 3): lower covers better."""
    return float(torch.cdist(points.float()[None], sample.float()[None])[0].min(dim=1).values.mean())
