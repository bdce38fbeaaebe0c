"""Clips from stored MuJoCo states: off-screen frames, H.264 MP4 that browsers play.

Rendering replays qpos/qvel (no re-simulation), so a clip is a pure function of the
trajectory and the render settings; the encoder runs single-threaded with bit-exact flags so
the same trajectory always gives the same bytes."""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cbrlhf.rollout.gl import PACKAGES
from cbrlhf_core.data.trajectory import Trajectory


class RenderError(RuntimeError):
    """Off-screen rendering is not available; the message names what to install."""


@dataclass(frozen=True)
class RenderSettings:
    width: int = 256
    height: int = 256
    shadow_size: int = 1024
    """MuJoCo's default 4096 makes a software rasteriser ~5x slower."""
    multisamples: int = 0
    shadows: bool = False
    reflections: bool = False
    """Shadows and floor reflections cost a software rasteriser 2-2.5x the frame time
    (HalfCheetah 256x256 on one core: 112 -> 258 frames/s without them)."""
    fps: int | None = None
    """None: the task's real-time rate (its render_fps)."""
    crf: int = 23

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if not 16 <= v <= 2048 or v % 16:
                raise ValueError(f"clip {name} must be a multiple of 16 between 16 and 2048 "
                                 f"(H.264 macroblocks), got {v}")


# A camera that follows the torso from the side (Swimmer: from above, it swims in the plane).
CAMERAS = {
    "HalfCheetah": {"distance": 4.5, "elevation": -15.0, "azimuth": 90.0, "lookat_z": 0.3},
    "Walker2d": {"distance": 4.5, "elevation": -15.0, "azimuth": 90.0, "lookat_z": 1.0},
    "Hopper": {"distance": 4.0, "elevation": -15.0, "azimuth": 90.0, "lookat_z": 1.0},
    "Swimmer": {"distance": 5.0, "elevation": -60.0, "azimuth": 90.0, "lookat_z": 0.0},
}
MAX_FPS = 30
"""Clips play at the task's real-time rate, slowed to at most 30 frames/s (Walker2d and Hopper
step at 125/s: a 50-step clip would be gone in 0.4 s)."""


class ClipRenderer:
    """Renders clips of one task. Create it in the process that renders (a rollout worker)."""

    def __init__(self, env_name: str, settings: RenderSettings = RenderSettings()):
        self.settings = settings
        backend = os.environ.get("MUJOCO_GL", "")
        try:
            import mujoco

            from cbrlhf_core.envs import get_task, make_env

            self.env = make_env(env_name)
            base = self.env.unwrapped
            model = base.model
            model.vis.quality.shadowsize = settings.shadow_size
            model.vis.quality.offsamples = settings.multisamples
            model.vis.global_.offwidth = max(model.vis.global_.offwidth, settings.width)
            model.vis.global_.offheight = max(model.vis.global_.offheight, settings.height)
            self.renderer = mujoco.Renderer(model, settings.height, settings.width)
            self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(settings.shadows)
            self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(settings.reflections)
            view = CAMERAS[get_task(env_name).name]
            self.camera = mujoco.MjvCamera()
            self.camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
            self.camera.trackbodyid = 1  # the torso in all four models
            self.camera.distance = view["distance"]
            self.camera.elevation = view["elevation"]
            self.camera.azimuth = view["azimuth"]
            self._lookat_z = view["lookat_z"]
            self.env.reset(seed=0)
            frame = self._render()
        except Exception as exc:  # noqa: BLE001 - every failure here means "cannot render"
            hint = (f"install {PACKAGES[backend]}" if backend in PACKAGES else
                    "set MUJOCO_GL=osmesa (apt install libosmesa6) or egl")
            raise RenderError(f"off-screen rendering with MUJOCO_GL={backend or '<unset>'} "
                              f"failed ({type(exc).__name__}: {exc}); {hint}") from None
        if frame.shape != (settings.height, settings.width, 3) or not frame.any():
            raise RenderError(f"the renderer returned a blank or {frame.shape} frame instead of "
                              f"a {settings.height}x{settings.width} RGB image")
        real_time = int(round(self.env.metadata.get("render_fps", MAX_FPS)))
        self.fps = settings.fps or min(real_time, MAX_FPS)

    def _render(self) -> np.ndarray:
        self.renderer.update_scene(self.env.unwrapped.data, camera=self.camera)
        self.camera.lookat[2] = self._lookat_z
        self.renderer.update_scene(self.env.unwrapped.data, camera=self.camera)
        return self.renderer.render()

    def frames(self, traj: Trajectory) -> np.ndarray:
        """One frame per stored state: len(traj) + 1 frames."""
        base = self.env.unwrapped
        out = np.empty((len(traj.qpos), self.settings.height, self.settings.width, 3), np.uint8)
        for i, (q, v) in enumerate(zip(traj.qpos, traj.qvel)):
            base.set_state(q, v)
            out[i] = self._render()
        return out

    def encode(self, frames: np.ndarray) -> bytes:
        import imageio_ffmpeg

        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "clip.mp4"
            writer = imageio_ffmpeg.write_frames(
                str(path), (self.settings.width, self.settings.height), fps=self.fps,
                codec="libx264", pix_fmt_out="yuv420p", macro_block_size=16, quality=None,
                output_params=["-crf", str(self.settings.crf), "-preset", "veryfast",
                               "-threads", "1", "-movflags", "+faststart", "-map_metadata", "-1",
                               "-fflags", "+bitexact", "-flags:v", "+bitexact"],
                ffmpeg_log_level="error")
            writer.send(None)
            for frame in frames:
                writer.send(np.ascontiguousarray(frame))
            writer.close()
            return path.read_bytes()

    def clip(self, traj: Trajectory) -> bytes:
        return self.encode(self.frames(traj))

    def close(self) -> None:
        self.renderer.close()  # with OSMesa, an unclosed context prints a traceback at exit
        self.env.close()


def count_frames(mp4: bytes) -> int:
    """Frames in an MP4, by decoding it (for tests and checks)."""
    import imageio_ffmpeg

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "clip.mp4"
        path.write_bytes(mp4)
        reader = imageio_ffmpeg.read_frames(str(path))
        next(reader)  # metadata
        return sum(1 for _ in reader)
