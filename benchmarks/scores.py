"""Learning quality: variants x seeds at a fixed budget, in the form of the paper's Tables 3-6.

Each run is a ``torchrl-pql train`` process (several in parallel, threads split
between them), started with ``--resume`` so an interrupted benchmark continues
where it stopped. The table gives the final evaluation success (mean +- std over
seeds, and each seed's value); the plot shows every variant's evaluation curve.

    torchrl-pql generate cube-single                  # the official-size dataset, once
    python benchmarks/scores.py --profile cpu         # PQL, PQL-PDE, PQL-Beta, FQL x 3 seeds
    python benchmarks/scores.py --profile paper --device cuda

Writes ``benchmarks/results/scores-<profile>.{json,md,png}``; runs live in the
data directory (``<data-dir>/runs/scores-<profile>/``).
"""
from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import pathlib
import re
import statistics
import subprocess
import sys
import time

from torchrl_pql.data.datasets import default_data_dir

PROFILES = {
    # the paper's networks and steps (Table 7), for a GPU
    "paper": {"hidden_sizes": [512, 512, 512, 512], "steps": 1_000_000, "eval_interval": 100_000, "eval_episodes": 50,
              "activation": "gelu"},
    # CPU: 12 runs finish in about two hours on 2 cores. FQL's tanh GELU, with which the
    # FQL and PQL-PDE runs were made (before the exact GELU became the default; the two differ
    # by at most 4.7e-4), so that all runs of the table share it.
    "cpu": {"hidden_sizes": [256, 256], "steps": 20_000, "eval_interval": 5_000, "eval_episodes": 25,
            "activation": "gelu_tanh"},
    # CPU, the embedded default's settings (its 150 generated episodes, [128, 128], 30k compiled
    # steps): about 5 min a run on 2 cores, one run at a time.
    "embedded": {"hidden_sizes": [128, 128], "steps": 30_000, "eval_interval": 5_000, "eval_episodes": 25,
                 "activation": "gelu", "compile": True},
    # The CPU study where FQL learns: official-size data, [256, 256], 40k compiled steps, 25 episodes
    # at intermediate evaluations and 50 at the end (`torchrl-pql eval`); about 11 min a run on 2 cores.
    "study": {"hidden_sizes": [256, 256], "steps": 40_000, "eval_interval": 10_000, "eval_episodes": 25,
              "final_episodes": 50, "activation": "gelu", "compile": True},
    # seconds: checks the pipeline end to end
    "smoke": {"hidden_sizes": [16], "steps": 20, "eval_interval": 10, "eval_episodes": 1, "final_episodes": 1,
              "activation": "gelu"},
}
NAMES = {"pql": "PQL", "no_pde": "PQL-PDE", "uniform_time": "PQL-Beta", "divergence": "PQL (Div)", "fql": "FQL"}


def parse_variant(spec: str) -> tuple[str, list[str]]:
    """``"pql"`` or ``"pql+loss.jacobian_regularizer.weight=0.003"``: a variant and config overrides."""
    variant, *overrides = spec.split("+")
    return variant, overrides


def run_name(spec: str, seed: int) -> str:
    return re.sub(r"[^A-Za-z0-9.=_-]+", "_", spec).replace("+", "_") + f"-seed{seed}"


def run_one(spec, seed, args, profile, threads, runs_dir, results_dir):
    """Trains one run (resuming it if it was interrupted), evaluates it once more with
    ``final_episodes``, and writes its compact result to ``results_dir`` (committed, so a
    finished run is read, not rerun, by any later invocation)."""
    name = run_name(spec, seed)
    result_file = results_dir / f"{name}.json"
    if result_file.exists():
        return result_file
    run_dir = runs_dir / name
    variant, overrides = parse_variant(spec)
    cmd = [
        sys.executable, "-m", "torchrl_pql.cli", "train", args.dataset, "--variant", variant, "--seed", str(seed),
        "--steps", str(profile["steps"]), "--eval-interval", str(profile["eval_interval"]),
        "--eval-episodes", str(profile["eval_episodes"]), "--hidden-sizes", *map(str, profile["hidden_sizes"]),
        "--activation", profile["activation"], *(["--compile"] if profile.get("compile") else []),
        "--checkpoint-interval", str(profile["eval_interval"]), "--log-interval", "500",
        "--run-dir", str(run_dir), "--threads", str(threads), "--device", args.device, "--no-progress", "--resume",
        *(["--data-dir", args.data_dir] if args.data_dir else []), *overrides,
    ]
    run_dir.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    start = time.time()
    if not (run_dir / "metrics.json").exists():
        with open(run_dir / "stdout.log", "a") as log:
            code = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        if code != 0:
            raise RuntimeError(f"{spec} seed {seed} failed with exit {code}; see {run_dir / 'stdout.log'}")
    metrics = json.loads((run_dir / "metrics.json").read_text())
    final = None
    if profile.get("final_episodes"):
        out = subprocess.run(
            [sys.executable, "-m", "torchrl_pql.cli", "eval", str(run_dir), "--episodes", str(profile["final_episodes"]),
             *(["--data-dir", args.data_dir] if args.data_dir else [])],
            capture_output=True, text=True, env=env, check=True,
        ).stdout
        final = json.loads(out[out.index("{"):])
        final.pop("run", None)
    summary = {
        "variant": variant, "overrides": overrides, "seed": seed, "profile": profile,
        "dataset": dataset_label(args.dataset), "eval": metrics["eval"], "final": final,
        "steps_per_s_median": statistics.median(r["steps_per_s"] for r in metrics["train"]),
        "wall_s_this_invocation": round(time.time() - start),
    }
    results_dir.mkdir(parents=True, exist_ok=True)
    result_file.write_text(json.dumps(summary, indent=2))
    print(f"{spec} seed {seed}: done after {time.time() - start:.0f} s ({result_file.name})", flush=True)
    return result_file


def dataset_label(dataset: str) -> str:
    """A dataset file is named relative to the data directory: no machine's path goes into results."""
    return dataset if ":" in dataset else f"$TORCHRL_PQL_DATA/ogbench/{pathlib.Path(dataset).name}"


def collect(specs, seeds, results_dir):
    """Finished runs only (their committed results); a seed without one is left out."""
    table = {}
    for spec in specs:
        files = [(s, results_dir / f"{run_name(spec, s)}.json") for s in seeds]
        runs = [(s, json.loads(f.read_text())) for s, f in files if f.exists()]
        if not runs:
            continue
        curves = [[(row["step"], row["success"]) for row in run["eval"]] for _, run in runs]
        final = [run["final"]["success"] if run.get("final") else run["eval"][-1]["success"] for _, run in runs]
        table[spec] = {"seeds": [s for s, _ in runs], "curves": curves, "final": final,
                       "steps_per_s": [run["steps_per_s_median"] for _, run in runs]}
    return table


def to_markdown(result):
    lines = [
        f"# Learning quality ({result['profile']})",
        "",
        f"- dataset: `{result['dataset']}`; budget: {result['config']}",
        f"- machine: {result['machine']}; wall time of this invocation {result['wall_minutes']:.0f} min "
        "(runs finished earlier are read, not rerun)",
        f"- command: `{result['command']}`",
        "",
        "| variant | final success (%) | per seed | median steps/s per run |",
        "|---|---:|---|---:|",
    ]
    for variant, row in result["table"].items():
        final = row["final"]
        std = statistics.stdev(final) if len(final) > 1 else 0.0
        lines.append(
            f"| {NAMES.get(variant, variant)} | {statistics.mean(final):.1f} ± {std:.1f} | "
            f"{', '.join(f'seed {s}: {v:.0f}' for s, v in zip(row['seeds'], final))} | {statistics.median(row['steps_per_s']):.1f} |"
        )
    steps = [s for s, _ in next(iter(result["table"].values()))["curves"][0]]
    lines += ["", "Mean success (%) at each evaluation:", "", "| variant | " + " | ".join(f"{s:,}" for s in steps) + " |",
              "|---|" + "---:|" * len(steps)]
    for variant, row in result["table"].items():
        means = [statistics.mean(c[i][1] for c in row["curves"]) for i in range(len(steps))]
        lines.append(f"| {NAMES.get(variant, variant)} | " + " | ".join(f"{m:.1f}" for m in means) + " |")
    return "\n".join(lines) + "\n"


def plot(result, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(5, 3.4))
    for variant, row in result["table"].items():
        steps = np.array([s for s, _ in row["curves"][0]])
        values = np.array([[v for _, v in c] for c in row["curves"]])
        mean, std = values.mean(0), values.std(0)
        ax.plot(steps, mean, marker="o", label=NAMES.get(variant, variant))
        ax.fill_between(steps, mean - std, mean + std, alpha=0.15)
    ax.set_xlabel("gradient steps")
    ax.set_ylabel("success (%)")
    ax.set_title(result["dataset"].split(":")[-1], fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--profile", choices=sorted(PROFILES), default="cpu")
    parser.add_argument("--dataset", default="ogbench:cube-single-play-singletask-task2-v0")
    parser.add_argument("--variants", nargs="+", default=["pql", "no_pde", "uniform_time", "fql"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--workers", type=int, default=2, help="runs in parallel")
    parser.add_argument("--threads", type=int, default=None, help="threads per run (default: cores / workers)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--data-dir", default=None)
    parser.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results"))
    parser.add_argument("--collect", action="store_true", help="only tabulate the runs that have finished")
    args = parser.parse_args()
    profile = PROFILES[args.profile]
    data_dir = pathlib.Path(args.data_dir) if args.data_dir else default_data_dir()
    runs_dir = data_dir / "runs" / f"scores-{args.profile}"
    results_dir = pathlib.Path(args.out) / "runs" / f"{args.profile}-{re.sub(r'[^A-Za-z0-9.-]+', '-', pathlib.Path(dataset_label(args.dataset)).name)}"
    threads = args.threads or (max(1, (os.cpu_count() or 1) // args.workers) if args.device == "cpu" else 1)
    start = time.time()
    jobs = [(v, s) for s in args.seeds for v in args.variants]
    if not args.collect:
        with concurrent.futures.ThreadPoolExecutor(args.workers) as pool:
            for future in [pool.submit(run_one, v, s, args, profile, threads, runs_dir, results_dir) for v, s in jobs]:
                future.result()
    import platform

    label = dataset_label(args.dataset)
    argv = [label if a == args.dataset else a for a in sys.argv[1:]]
    result = {
        "profile": args.profile,
        "dataset": label,
        "config": {**profile, "seeds": args.seeds, "workers": args.workers, "threads_per_run": threads},
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, device {args.device}",
        "command": "python benchmarks/scores.py " + " ".join(argv),
        "wall_minutes": (time.time() - start) / 60,
        "table": collect(args.variants, args.seeds, results_dir),
    }
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"scores-{args.profile}.json").write_text(json.dumps(result, indent=2))
    (out / f"scores-{args.profile}.md").write_text(to_markdown(result))
    plot(result, out / f"scores-{args.profile}.png")
    print(to_markdown(result))


if __name__ == "__main__":
    main()
