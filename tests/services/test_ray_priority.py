"""The local Ray that `cbrlhf run` starts runs its workers, the trainer actor among them, at
the driver's priority; only the clip workers take a lower one."""

from __future__ import annotations

import os

import pytest

from cbrlhf.rollout.gl import choose_backend
from cbrlhf_core.config import preset

pytestmark = [pytest.mark.ray, pytest.mark.render, pytest.mark.skipif(
    choose_backend() is None, reason="no off-screen OpenGL (apt install libosmesa6)")]
ray = pytest.importorskip("ray")


def test_workers_run_at_the_drivers_priority_and_clips_below_it():
    from cbrlhf.pipeline import start_ray
    from cbrlhf.rollout.workers import CLIP_NICENESS, RolloutPool

    ray.shutdown()  # a cluster of an earlier module's: this test starts its own
    assert start_ray(None) is True
    try:
        pool = RolloutPool(preset("test"), workers=1, cpus_per_worker=0.5)
        try:
            driver = os.nice(0)
            # Ray's own default would be 15 for every worker
            assert ray.get(pool.workers[0].info.remote())["niceness"] == driver
            assert pool.clip_info[0]["niceness"] == min(driver + CLIP_NICENESS, 19)
        finally:
            pool.shutdown()
    finally:
        ray.shutdown()
