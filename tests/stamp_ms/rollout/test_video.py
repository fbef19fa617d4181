"""Rollout video frames and MP4 files."""

import imageio.v2 as imageio
import numpy as np

from stamp_ms.rollout.video import SUCCESS_BAR, cloud_bounds, cloud_image, compose_frame, write_video

LOW, HIGH = (-0.5, 0.0, 0.0), (0.5, 1.0, 0.6)


def test_box_centre_lands_in_the_image_centre_and_empty_space_stays_background():
    img = cloud_image(np.array([[0.0, 0.5, 0.3]]), LOW, HIGH, size=65, radius_px=0)
    painted = np.argwhere((img != img[0, 0]).any(-1))
    assert painted.tolist() == [[32, 32]]


def test_frames_and_mp4_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (128, 128, 3), dtype=np.uint8)
    pts = rng.uniform(LOW, HIGH, (256, 3))
    frames = [compose_frame(rgb, pts, LOW, HIGH, success=k >= 3, step=k, steps=5) for k in range(5)]
    assert frames[0].shape == (256, 512, 3) and frames[0].dtype == np.uint8
    assert (frames[0][0, 0] == SUCCESS_BAR[0]).all() and (frames[4][0, 0] == SUCCESS_BAR[1]).all()
    path = write_video(tmp_path / "v" / "ep.mp4", frames, fps=10)
    back = [f for f in imageio.get_reader(str(path))]  # list() trips over nframes = inf
    assert len(back) == 5 and back[0].shape == (256, 512, 3)
    assert np.abs(back[0][20:, 256:].astype(int) - frames[0][20:, 256:]).mean() < 12  # lossy, but the same picture
    assert not list(path.parent.glob(".*tmp*"))


def test_the_panel_is_fitted_to_the_points_and_frames_say_their_step_and_success():
    rng = np.random.default_rng(1)
    clouds = [rng.uniform((0.0, 0.0, 0.0), (0.1, 0.1, 0.05), (128, 3)) + (0.02 * t, 0.0, 0.0) for t in range(3)]
    low, high = cloud_bounds(clouds)
    every = np.concatenate(clouds)
    assert (low < every.min(0)).all() and (high > every.max(0)).all() and (high - low).max() < 0.2
    fitted, boxed = cloud_image(clouds[0], low, high), cloud_image(clouds[0], LOW, HIGH)  # LOW..HIGH: a 1 m box
    extent = lambda img: np.ptp(np.argwhere((img != img[0, 0]).any(-1)), axis=0).max()  # of the painted pixels
    assert extent(fitted) > 0.5 * 256 and extent(fitted) > 4 * extent(boxed)  # the objects fill the panel, not a dot in a box
    rgb = np.zeros((128, 128, 3), np.uint8)
    plain = compose_frame(rgb, clouds[0], low, high, success=False)
    counted = compose_frame(rgb, clouds[0], low, high, success=False, step=7, steps=110)
    won = compose_frame(rgb, clouds[0], low, high, success=True, step=7, steps=110)
    assert (counted[8:30, :120] != plain[8:30, :120]).any()  # the step counter, top left
    assert (won[8:30, 256:330] != counted[8:30, 256:330]).any()  # "success" over the cloud panel
    assert (won[0, 0] == SUCCESS_BAR[1]).all() and (counted[0, 0] == SUCCESS_BAR[0]).all()
