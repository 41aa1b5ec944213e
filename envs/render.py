"""Offscreen video of a toss: MuJoCo's renderer (EGL headless), the hand's path traced.

Frames are drawn at the control times of a simulated rollout (the trajectory itself, not a
re-simulation), from the ``side`` camera (sagittal view, anterior to the right); the path of the
hand point so far is drawn as a trail of small spheres. ``.gif`` is written with Pillow, ``.mp4``
with imageio's ffmpeg plugin.
"""
from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from envs.records import atomic_write
from envs.rollout import Rollouts
from envs.task import CompiledTask

TRAIL_RGBA = np.array([1.0, 0.45, 0.0, 0.9], dtype=np.float32)


def render_frames(task: CompiledTask, rollouts: Rollouts, i: int = 0, width: int = 480, height: int = 480,
                  every: int = 2, label: str | None = None) -> list[np.ndarray]:
    """RGB frames (height x width x 3, uint8) of rollout ``i``, one per ``every`` control steps."""
    model = task.model
    data = mujoco.MjData(model)
    frames = []
    with mujoco.Renderer(model, height, width) as renderer:
        for k in range(0, len(rollouts.times), every):
            data.qpos[:] = rollouts.q[i, k]
            data.qvel[:] = rollouts.qdot[i, k]
            data.act[task.activation_index] = rollouts.activation[i, k]
            if rollouts.fiber_length is not None:
                data.act[task.fiber_index] = rollouts.fiber_length[i, k]
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera="side")
            _add_trail(renderer.scene, rollouts.hand_pos[i, : k + 1 : every])
            frames.append(renderer.render().copy())
    if label:
        frames = [_stamp(f, label) for f in frames]
    return frames


def _add_trail(scene: mujoco.MjvScene, points: np.ndarray):
    for p in points:
        if scene.ngeom >= scene.maxgeom:
            return
        mujoco.mjv_initGeom(scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE, np.array([0.006, 0, 0]),
                            p.astype(float), np.eye(3).ravel(), TRAIL_RGBA)
        scene.ngeom += 1


def _stamp(frame: np.ndarray, text: str) -> np.ndarray:
    from PIL import Image, ImageDraw

    image = Image.fromarray(frame)
    ImageDraw.Draw(image).text((8, 8), text, fill=(20, 20, 20))
    return np.asarray(image)


def write_video(frames: list[np.ndarray], path, fps: float) -> Path:
    """Write frames as .gif or .mp4 (by the file's suffix), to a temporary file renamed over ``path``."""
    import imageio.v3 as iio

    path = Path(path)
    if path.suffix == ".gif":
        options = {"duration": 1000.0 / fps, "loop": 0}
    elif path.suffix == ".mp4":
        options = {"fps": fps}  # imageio-ffmpeg
    else:
        raise ValueError(f"video file must end in .gif or .mp4, got {path.name}")
    return atomic_write(path, lambda tmp: iio.imwrite(tmp, np.stack(frames), **options))

