"""Throughput of a sweep on one machine: one run with all the cores' threads, or several runs at once.

``scores.py --parallel N`` (and ``torchrl-pql sweep --parallel N``) runs N local jobs at once and
splits the threads between them. Which N finishes a study soonest depends on how well one update
uses the threads, so this measures it: the study profile's training (``[256, 256]``, compiled,
cube-single's official-size data) for ``--steps`` steps, first as one run with every thread, then
as N runs at once with ``threads / N`` each, alternating for ``--rounds`` rounds. The figure is the
summed median steps/s of the runs that train at the same time (the logged rows after the first
1,000 steps, so compiling is left out; each process also gets
OMP_NUM_THREADS set to its threads), and the ratio against the single run of the same round.

    torchrl-pql generate cube-single          # the official-size dataset, once
    python benchmarks/parallel.py             # about 9 min on 2 cores

Writes ``benchmarks/results/parallel-study.{json,md}``.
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

from machine import hardware

DATASET = "ogbench:cube-single-play-singletask-task2-v0"


def launch(run_dir: pathlib.Path, threads: int, steps: int, seed: int) -> subprocess.Popen:
    """One training, its stderr in ``<run_dir>.log``; OMP_NUM_THREADS is set to its threads as well."""
    cmd = [sys.executable, "-m", "torchrl_pql.cli", "train", DATASET, "--hidden-sizes", "256", "256",
           "--steps", str(steps), "--eval-interval", str(steps), "--eval-episodes", "1", "--compile",
           "--threads", str(threads), "--log-interval", "500", "--logger", "none", "--no-progress",
           "--seed", str(seed), "--run-dir", str(run_dir)]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    with open(run_dir.with_suffix(".log"), "w") as log:
        return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=log, env=env)


def median_speed(run_dir: pathlib.Path) -> float:
    rows = json.loads((run_dir / "metrics.json").read_text())["train"]
    return statistics.median(r["steps_per_s"] for r in rows if r["step"] > 1000)


def phase(root: pathlib.Path, tag: str, runs: int, threads: int, steps: int) -> list[float]:
    """``runs`` trainings at once; each one's median steps/s."""
    dirs = [root / f"{tag}-{i}" for i in range(runs)]
    procs = [launch(d, threads, steps, seed=i) for i, d in enumerate(dirs)]
    for d, p in zip(dirs, procs):
        if p.wait():
            for other in procs:
                other.kill()
            tail = "\n".join(d.with_suffix(".log").read_text().splitlines()[-15:])  # the folder goes with the error
            raise RuntimeError(f"a training of the benchmark exited {p.returncode}; the end of its stderr:\n{tail}")
    return [median_speed(d) for d in dirs]


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--parallel", type=int, default=2, help="runs at once in the second setting")
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="threads in all")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results"))
    args = parser.parse_args()
    for name, value, least, why in (("--parallel", args.parallel, 1, ""), ("--threads", args.threads, args.parallel, " (one per run)"),
                                     ("--steps", args.steps, 1500, " (speeds are read after step 1,000, every 500 steps)"),
                                     ("--rounds", args.rounds, 1, "")):
        if value < least:
            parser.error(f"{name} {value} must be at least {least}{why}")
    if args.threads % args.parallel:
        parser.error(f"--threads {args.threads} does not split evenly into --parallel {args.parallel} runs")
    rounds = []
    with tempfile.TemporaryDirectory() as tmp:
        root = pathlib.Path(tmp)
        for r in range(args.rounds):
            one = phase(root, f"one{r}", 1, args.threads, args.steps)
            many = phase(root, f"many{r}", args.parallel, args.threads // args.parallel, args.steps)
            rounds.append({"one": one[0], "many": many, "many_total": sum(many), "ratio": sum(many) / one[0]})
            print(f"round {r}: 1 x {args.threads} threads {one[0]:.1f} steps/s; {args.parallel} x "
                  f"{args.threads // args.parallel} threads {' + '.join(f'{v:.1f}' for v in many)} = {sum(many):.1f} "
                  f"({sum(many) / one[0]:.2f}x)", flush=True)
    result = {"command": "python benchmarks/parallel.py " + " ".join(sys.argv[1:]), "machine": hardware("cpu"),
              "dataset": DATASET, "steps": args.steps, "threads": args.threads, "parallel": args.parallel,
              "rounds": rounds, "ratio_median": statistics.median(r["ratio"] for r in rounds)}
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "parallel-study.json").write_text(json.dumps(result, indent=2))
    lines = ["# Sweep throughput: one run with every thread, or several at once", "",
             f"- machine: {result['machine']}", f"- command: `{result['command'].strip()}`",
             f"- study training ([256, 256], compiled, {DATASET}), {args.steps} steps a run, median steps/s after step 1,000",
             "", f"| round | 1 run x {args.threads} threads (steps/s) | {args.parallel} runs x {args.threads // args.parallel} "
             "threads, summed (steps/s) | ratio |", "|---|---:|---:|---:|"]
    lines += [f"| {i} | {r['one']:.1f} | {r['many_total']:.1f} ({', '.join(f'{v:.1f}' for v in r['many'])}) | {r['ratio']:.2f} |"
              for i, r in enumerate(rounds)]
    lines += ["", f"Median ratio: **{result['ratio_median']:.2f}x** the single run's throughput."]
    (out / "parallel-study.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
