"""What a finished run prints and draws: a summary table and its curves."""
from __future__ import annotations

import pathlib

import numpy as np

SCORES = ("success", "normalized_score")  # an evaluation's score: its success rate (%), else its D4RL-normalised return


def score_key(row: dict, fallback: str | None = None) -> str | None:
    """The key of ``row``'s score, the first of :data:`SCORES` with a value; else ``fallback`` (the plot and the best
    checkpoint take ``"return"``; the study, which compares tasks, takes none)."""
    return next((key for key in SCORES if row.get(key) is not None), fallback if row.get(fallback) is not None else None)


def summary_table(metrics: dict) -> str:
    """The final numbers as a small text table."""
    lines = [f"{'dataset':<24}{metrics['dataset']}", f"{'variant':<24}{metrics['config']['loss']['variant']}"]
    if metrics["train"]:
        last = metrics["train"][-1]
        lines.append(f"{'steps':<24}{last['step']:,}")
        speeds = [row["steps_per_s"] for row in metrics["train"]]
        lines.append(f"{'steps/s (median)':<24}{float(np.median(speeds)):.1f}")
        lines += [f"{key:<24}{last[key]:.4g}" for key in ("loss_flow", "loss_pde", "loss_actor", "loss_qvalue", "jacobian_norm_sq")
                  if key in last]
    lines += [f"{'eval ' + key:<24}{value:.4g}" for row in metrics["eval"][-1:] for key, value in row.items() if key != "step"]
    return "\n".join(lines)


def pyplot():
    """matplotlib's pyplot on the Agg backend (files, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path, dpi: int) -> pathlib.Path:
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)
    return pathlib.Path(path)


def plot_curves(metrics: dict, path: pathlib.Path) -> pathlib.Path:
    """PNG of the losses, the Jacobian-norm estimate and evaluation over steps."""
    plt = pyplot()

    train_rows, eval_rows = metrics["train"], metrics["eval"]
    panels = [k for k in ("loss_flow", "loss_pde", "loss_actor", "loss_qvalue", "jacobian_norm_sq") if train_rows and k in train_rows[0]]
    score = score_key(eval_rows[0], "return") if eval_rows else None
    count = len(panels) + (score is not None)
    fig, axes = plt.subplots(1, max(count, 1), figsize=(3.2 * max(count, 1), 2.8), squeeze=False)
    steps = [row["step"] for row in train_rows]
    for ax, key in zip(axes[0], panels):
        ax.plot(steps, [row[key] for row in train_rows])
        ax.set_title(key)
        ax.set_xlabel("step")
        if key in ("loss_pde", "jacobian_norm_sq") and all(row[key] > 0 for row in train_rows):
            ax.set_yscale("log")
    if score is not None:
        ax = axes[0][len(panels)]
        ax.plot([r["step"] for r in eval_rows], [r[score] for r in eval_rows], marker="o")
        ax.set_title(f"eval {score}" + (" (%)" if score == "success" else ""))
        ax.set_xlabel("step")
    fig.suptitle(f"{metrics['config']['loss']['variant']} on {metrics['dataset']}", fontsize=9)
    return save_figure(fig, path, 110)
