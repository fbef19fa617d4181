"""Rollout video frames and MP4 files."""

import imageio.v2 as imageio
import numpy as np

from stamp_ms.rollout.video import SUCCESS_BAR, cloud_image, compose_frame, write_video

LOW, HIGH = (-0.5, 0.0, 0.0), (0.5, 1.0, 0.6)


def test_box_centre_lands_in_the_image_centre_and_empty_space_stays_background():
    img = cloud_image(np.array([[0.0, 0.5, 0.3]]), LOW, HIGH, size=65, radius_px=0)
    painted = np.argwhere((img != img[0, 0]).any(-1))
    assert painted.tolist() == [[32, 32]]


def test_frames_and_mp4_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (128, 128, 3), dtype=np.uint8)
    pts = rng.uniform(LOW, HIGH, (256, 3))
    frames = [compose_frame(rgb, pts, LOW, HIGH, success=k >= 3) for k in range(5)]
    assert frames[0].shape == (256, 512, 3) and frames[0].dtype == np.uint8
    assert (frames[0][0, 0] == SUCCESS_BAR[0]).all() and (frames[4][0, 0] == SUCCESS_BAR[1]).all()
    path = write_video(tmp_path / "v" / "ep.mp4", frames, fps=10)
    back = [f for f in imageio.get_reader(str(path))]  # list() trips over nframes = inf
    assert len(back) == 5 and back[0].shape == (256, 512, 3)
    assert np.abs(back[0][20:, 256:].astype(int) - frames[0][20:, 256:]).mean() < 12  # lossy, but the same picture
    assert not list(path.parent.glob(".*tmp*"))
