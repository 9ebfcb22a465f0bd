"""Seconds per offscreen frame of an OGBench cube-single scene at OGBench's own render quality
(4096-pixel shadow map, 4 samples) and at ``torchrl_pql.video.QuickShadows``' (1024, none),
side by side in one process, medians of ``--repeats`` rounds of ``--frames`` frames each.

    python benchmarks/render.py [--size 160] [--frames 10] [--repeats 3]

Needs a headless OpenGL backend (``torchrl_pql._compat.headless_mujoco_gl``: EGL or OSMesa).
"""
from __future__ import annotations

import argparse
import statistics
import time

from torchrl_pql._compat import headless_mujoco_gl

QUALITIES = {"OGBench's (shadow 4096, 4 samples)": (4096, 4), "QuickShadows (shadow 1024, no samples)": (1024, 0)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=160)
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    import ogbench

    print(f"MUJOCO_GL backend: {headless_mujoco_gl()}")
    envs = {}
    for name, (shadow, samples) in QUALITIES.items():
        env = ogbench.make_env_and_datasets("cube-single-play-singletask-task2-v0", env_only=True, render_mode="rgb_array",
                                            width=args.size, height=args.size)
        env.reset(seed=0)
        env.unwrapped.model.vis.quality.shadowsize, env.unwrapped.model.vis.quality.offsamples = shadow, samples
        env.render()  # the context is made at the first frame
        envs[name] = env
    times = {name: [] for name in envs}
    for _ in range(args.repeats):  # interleaved, so a busy moment of the machine hits both
        for name, env in envs.items():
            start = time.perf_counter()
            for _ in range(args.frames):
                env.render()
            times[name].append((time.perf_counter() - start) / args.frames)
    base = statistics.median(times[next(iter(times))])
    for name, values in times.items():
        median = statistics.median(values)
        print(f"{name}: {1000 * median:.0f} ms a {args.size}x{args.size} frame ({base / median:.2f}x)")


if __name__ == "__main__":
    main()
