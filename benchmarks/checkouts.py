"""The embedded default through the trainer, two or more checkouts of this repository side by side, alternating,
each run a fresh process with an empty inductor cache, so its wall time counts the compile.

    git worktree add ../before <commit>
    python benchmarks/checkouts.py ../before [../other ...] . --data-dir DIR [--steps 3000] [--rounds 2]

DIR holds `torchrl-pql generate cube-single --episodes 150 --data-dir DIR` (the embedded default's data; generated
once, outside the timing). Each run is `python -m torchrl_pql train --data-dir DIR --steps N --eval-episodes 0` with
the checkout first on PYTHONPATH; its steps/s are the trainer's log rows (the first row holds the compile). Prints a
line per run and the medians per checkout.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time


def run(checkout: pathlib.Path, data_dir: str, steps: int, folder: pathlib.Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(checkout), "TORCHINDUCTOR_CACHE_DIR": tempfile.mkdtemp(dir=folder)}
    run_dir = pathlib.Path(tempfile.mkdtemp(dir=folder)) / "run"
    code = f"import torchrl_pql, sys; assert torchrl_pql.__file__.startswith({str(checkout)!r}), torchrl_pql.__file__"
    subprocess.run([sys.executable, "-c", code], env=env, check=True, cwd=folder)  # not the caller's folder: it would come first
    argv = [sys.executable, "-m", "torchrl_pql", "train", "--data-dir", data_dir, "--run-dir", str(run_dir), "--steps", str(steps),
            "--eval-episodes", "0", "--no-progress", "--log-interval", str(max(steps // 6, 1))]
    start = time.perf_counter()
    subprocess.run(argv, env=env, check=True, cwd=folder, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    speeds = [row["steps_per_s"] for row in json.loads((run_dir / "metrics.json").read_text())["train"]]
    return {"wall_s": wall, "steps_per_s": statistics.median(speeds[1:] or speeds), "first_row": speeds[0]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkouts", nargs="+", type=pathlib.Path, help="two or more checkouts (their repository roots), oldest first")
    parser.add_argument("--data-dir", required=True)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    if len(args.checkouts) < 2:
        parser.error("checkouts: give two or more, to compare")
    checkouts = [path.resolve() for path in args.checkouts]
    results = {path: [] for path in checkouts}
    with tempfile.TemporaryDirectory() as folder:
        for round_ in range(args.rounds):
            for path in checkouts:
                result = run(path, str(pathlib.Path(args.data_dir).resolve()), args.steps, pathlib.Path(folder))
                results[path].append(result)
                print(f"round {round_ + 1} {path.name}: wall {result['wall_s']:.1f} s, {result['steps_per_s']:.1f} steps/s "
                      f"after the first row ({result['first_row']:.1f} in it)", flush=True)
    for path, rows in results.items():
        print(f"{path.name}: median wall {statistics.median(r['wall_s'] for r in rows):.1f} s, "
              f"median {statistics.median(r['steps_per_s'] for r in rows):.1f} steps/s")


if __name__ == "__main__":
    main()
