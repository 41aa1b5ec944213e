"""Offscreen rendering of a toss (EGL) with the hand's path traced."""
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
