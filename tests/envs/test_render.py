"""Offscreen rendering of a toss (EGL) with the hand's path traced."""
from pathlib import Path

import numpy as np
import pytest

from envs.render import render_frames, write_video


def test_frames_and_videos(tmp_path, arm28, engine28):
    exc = np.tile(arm28.initial_activation, (arm28.n_controls, 1))
    exc[:, arm28.muscles.index("DeltAnt")] = 0.3  # raise the arm: the trail must show it
    r = engine28.simulate(exc)
    frames = render_frames(arm28, r, width=96, height=80, every=50)
    assert len(frames) == 5 and frames[0].shape == (80, 96, 3) and frames[0].dtype == np.uint8
    assert np.abs(frames[-1].astype(int) - frames[0]).sum() > 0
    gif = write_video(frames, tmp_path / "toss.gif", fps=10)
    mp4 = write_video(frames, tmp_path / "toss.mp4", fps=10)
    assert gif.stat().st_size > 0 and mp4.stat().st_size > 0
    with pytest.raises(ValueError, match=".gif or .mp4"):
        write_video(frames, tmp_path / "toss.avi", fps=10)


def test_a_failed_video_write_leaves_the_old_video(tmp_path, arm28, engine28, monkeypatch):
    import imageio.v3 as iio

    r = engine28.simulate(np.tile(arm28.initial_activation, (arm28.n_controls, 1)))
    frames = render_frames(arm28, r, width=96, height=80, every=100)
    gif = write_video(frames, tmp_path / "toss.gif", fps=10)
    before = gif.read_bytes()

    def half_then_fail(path, image, **options):
        Path(path).write_bytes(b"GIF89a")
        raise OSError("disk full")

    monkeypatch.setattr(iio, "imwrite", half_then_fail)
    with pytest.raises(OSError, match="disk full"):
        write_video(frames, gif, fps=10)
    assert gif.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["toss.gif"]
