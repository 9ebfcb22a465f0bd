"""Offline-to-online curves: evaluation success over gradient steps of finished runs, offline then online.

    python benchmarks/online_curve.py RUN_DIR [RUN_DIR ...] --out benchmarks/results/online-cpu

Each RUN_DIR is a ``torchrl-pql train ... --online-steps N`` run (its ``metrics.json``).
Writes ``<out>.json`` (the evaluations per run), ``<out>.md`` (a table) and ``<out>.png``.
"""
from __future__ import annotations

import argparse
import json
import pathlib


def load(run_dir: pathlib.Path) -> dict:
    metrics = json.loads((run_dir / "metrics.json").read_text())
    cfg = metrics["config"]
    rows = sorted({r["step"]: r for r in metrics["eval"]}.values(), key=lambda r: r["step"])  # one per step
    return {
        "run": run_dir.name,
        "variant": cfg["loss"]["variant"],
        "seed": cfg["trainer"]["seed"],
        "offline_steps": cfg["trainer"]["steps"],
        "online_steps": cfg["trainer"]["online_steps"],
        "eval_episodes": cfg["eval"]["episodes"],
        "eval": [{"step": r["step"], "success": r.get("success"), "return": r["return"]} for r in rows],
        "online_steps_per_s": [r["steps_per_s"] for r in metrics["train"] if r.get("online_frames")],
    }


def table(runs: list[dict]) -> str:
    steps = sorted({r["step"] for run in runs for r in run["eval"]})
    lines = ["| run | " + " | ".join(f"{s:,}" for s in steps) + " |", "|---|" + "---:|" * len(steps)]
    for run in runs:
        by_step = {r["step"]: r["success"] for r in run["eval"]}
        cells = [f"{by_step[s]:.0f}" if by_step.get(s) is not None else "" for s in steps]
        lines.append(f"| {run['variant']} seed {run['seed']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(runs: list[dict], path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.2))
    for run in runs:
        style = "-" if run["variant"] == "pql" else "--"
        ax.plot([r["step"] for r in run["eval"]], [r["success"] for r in run["eval"]], style, marker="o", ms=3,
                label=f"{run['variant']} seed {run['seed']}")
    boundary = runs[0]["offline_steps"]
    ax.axvline(boundary, color="grey", lw=0.8)
    ax.text(boundary, ax.get_ylim()[1], " online", va="top", fontsize=8, color="grey")
    ax.set_xlabel("gradient step")
    ax.set_ylabel(f"success (%), {runs[0]['eval_episodes']} episodes")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=pathlib.Path)
    parser.add_argument("--out", type=pathlib.Path, required=True, help="path prefix of the .json, .md and .png")
    args = parser.parse_args()
    runs = [load(run) for run in args.runs]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(runs, indent=1))
    from machine import hardware

    args.out.with_suffix(".md").write_text(f"Hardware: {hardware()}.\n\n" + table(runs) + "\n")
    plot(runs, args.out.with_suffix(".png"))
    print(table(runs))


if __name__ == "__main__":
    main()
