"""Which OpenGL backend MuJoCo renders with, chosen before mujoco is imported.

EGL where an NVIDIA GPU is present (hardware rendering), OSMesa on a CPU (Mesa's software
rasteriser); MUJOCO_GL, when set, wins; `--gl` overrides both. Nothing here imports mujoco:
MuJoCo reads MUJOCO_GL once, when it is first imported."""

from __future__ import annotations

import ctypes.util
import os
import shutil
from pathlib import Path

BACKENDS = ("egl", "osmesa")
PACKAGES = {"osmesa": "libosmesa6", "egl": "libegl1 libegl-mesa0 libgl1-mesa-dri (or the NVIDIA driver)"}
LIBRARIES = {"osmesa": "OSMesa", "egl": "EGL"}


def has_nvidia_gpu() -> bool:
    return Path("/dev/nvidia0").exists() or shutil.which("nvidia-smi") is not None


def choose_backend(requested: str = "auto") -> str | None:
    """The backend to use: `requested` if it is one, else MUJOCO_GL, else by the hardware and
    the libraries present; None when no off-screen backend is installed."""
    if requested != "auto":
        if requested not in BACKENDS:
            raise ValueError(f"unknown GL backend {requested!r}; choose auto, egl or osmesa")
        return requested
    if os.environ.get("MUJOCO_GL") in BACKENDS:
        return os.environ["MUJOCO_GL"]
    available = [b for b in BACKENDS if ctypes.util.find_library(LIBRARIES[b])]
    if has_nvidia_gpu() and "egl" in available:
        return "egl"
    if "osmesa" in available:
        return "osmesa"
    return available[0] if available else None


def gl_environment(requested: str = "auto", cpus: float | None = None) -> dict[str, str]:
    """Environment variables that select the backend (for this process or a Ray worker).

    With `cpus` (a Ray worker's share), OSMesa's rasteriser gets that many threads: llvmpipe
    otherwise starts one per core of the machine, and workers side by side fight over them
    (pool throughput from 1 to 2 workers: 1.58x with the default, see docs/benchmarks.md).
    LP_NUM_THREADS, when set, wins."""
    backend = choose_backend(requested)
    if backend is None:
        return {}
    env = {"MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
    if backend == "osmesa" and cpus is not None:
        env["LP_NUM_THREADS"] = os.environ.get("LP_NUM_THREADS", str(max(1, round(cpus))))
    return env


def configure_gl(requested: str = "auto") -> str | None:
    """Set MUJOCO_GL for this process (call before anything imports mujoco)."""
    env = gl_environment(requested)
    os.environ.update(env)
    return env.get("MUJOCO_GL")
