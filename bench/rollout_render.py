"""Rollout workers: render+encode frames/s per worker, and pool throughput with 1 and 2 workers.

    python bench/rollout_render.py [--env HalfCheetah --clips 16 --clip-length 50]

On one worker: frames/s of rendering alone and of render+encode (H.264 MP4) at 256x256 and
480x480 (OSMesa on a CPU, EGL on a GPU; chosen as `cbrlhf run` does). On the Ray pool: clips/s
rendered and env-steps/s rolled out with 1 and 2 workers, and the scaling from 1 to 2.
Writes bench/results/rollout_render.json and prints Markdown tables.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import machine  # bench/machine.py, beside this script

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cbrlhf.rollout.gl import configure_gl  # noqa: E402

BACKEND = configure_gl()


def per_worker(env: str, clip_length: int, clips: int, size: int) -> dict:
    from cbrlhf.rollout.render import ClipRenderer, RenderSettings
    from cbrlhf_core.config import preset
    from cbrlhf_core.rollout import LocalRollout

    cfg = preset("demo")
    cfg.env = env
    cfg.feedback.clip_length = clip_length
    local = LocalRollout(cfg)
    trajs = local(local.actor.state_dict(), 0, list(range(clips)))
    local.close()
    renderer = ClipRenderer(env, RenderSettings(width=size, height=size))
    frames = sum(len(t.qpos) for t in trajs)
    t = time.perf_counter()
    rendered = [renderer.frames(tr) for tr in trajs]
    render_s = time.perf_counter() - t
    t = time.perf_counter()
    sizes = [len(renderer.encode(f)) for f in rendered]
    encode_s = time.perf_counter() - t
    renderer.close()
    return {"size": size, "frames": frames, "render_fps": frames / render_s,
            "encode_fps": frames / encode_s, "render_encode_fps": frames / (render_s + encode_s),
            "mean_clip_kib": sum(sizes) / len(sizes) / 1024}


def pool(env: str, clip_length: int, clips: int, workers: int) -> dict:
    from cbrlhf.rollout.workers import RolloutPool
    from cbrlhf_core.config import preset
    from cbrlhf_core.rollout import LocalRollout

    cfg = preset("demo")
    cfg.env = env
    cfg.feedback.clip_length = clip_length
    weights = LocalRollout(cfg).actor.state_dict()
    p = RolloutPool(cfg, workers=workers, cpus_per_worker=1)
    try:
        p(weights, 0, list(range(workers)))  # warm up
        t = time.perf_counter()
        trajs = p(weights, 1, list(range(clips)))
        rollout_s = time.perf_counter() - t
        steps = sum(len(tr) + tr.start_step for tr in trajs)
        t = time.perf_counter()
        p.render_clips(trajs)
        render_s = time.perf_counter() - t
    finally:
        p.shutdown()
    return {"workers": workers, "clips": clips, "clips_per_s": clips / render_s,
            "env_steps_per_s": steps / rollout_s}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="HalfCheetah")
    ap.add_argument("--clips", type=int, default=16)
    ap.add_argument("--clip-length", type=int, default=50)
    args = ap.parse_args()
    if BACKEND is None:
        sys.exit("no off-screen OpenGL: apt install libosmesa6 (CPU) or libegl1 (GPU)")
    import ray

    single = [per_worker(args.env, args.clip_length, max(4, args.clips // 2), s) for s in (256, 480)]
    ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR", log_to_driver=False)
    try:
        pools = [pool(args.env, args.clip_length, args.clips, w) for w in (1, 2)]
    finally:
        ray.shutdown()
    out = {"machine": {**machine.describe(), "gl": BACKEND},
           "settings": vars(args), "per_worker": single, "pool": pools,
           "scaling_1_to_2": pools[1]["clips_per_s"] / pools[0]["clips_per_s"]}
    path = ROOT / "bench" / "results" / "rollout_render.json"
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"{args.env}, {args.clip_length}-step clips, MUJOCO_GL={BACKEND}\n")
    print("| size | render frames/s | encode frames/s | render+encode frames/s | clip KiB |")
    print("| --- | --- | --- | --- | --- |")
    for r in single:
        print(f"| {r['size']}x{r['size']} | {r['render_fps']:.0f} | {r['encode_fps']:.0f} | "
              f"{r['render_encode_fps']:.0f} | {r['mean_clip_kib']:.0f} |")
    print("\n| workers | clips/s (render+encode) | rollout env-steps/s |")
    print("| --- | --- | --- |")
    for r in pools:
        print(f"| {r['workers']} | {r['clips_per_s']:.2f} | {r['env_steps_per_s']:.0f} |")
    print(f"\nscaling 1 -> 2 workers: {out['scaling_1_to_2']:.2f}x")
    fps = next((r for r in single if r.get("size") == 256), single[0])
    print(f"render_encode_fps_256={fps['render_encode_fps']:.0f}")
    print(f"render_pool_scaling_1_to_2={out['scaling_1_to_2']:.2f}")


if __name__ == "__main__":
    main()
