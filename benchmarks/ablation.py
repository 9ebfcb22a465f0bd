"""Why the Jacobian penalty slows learning at a CPU budget: the ablation of the CPU study.

Each row changes one setting of PQL (the paper's defaults: lambda 0.015 read per action
coordinate, Beta(3, 1) flow time, the penalty at its own uniform t, 1 Gaussian probe), with the
same budget as the study (``scores.py --profile study``), so rows compare with its PQL, PQL-PDE,
PQL-Beta and FQL runs. Every option is a named config key; none changes a default.

    R=pql+loss.jacobian_regularizer
    python benchmarks/scores.py --profile study --seeds 0 1 --variants $R.weight=0.001 $R.weight=0.003 \\
        $R.weight=0.075 $R.warmup_steps=20000 $R.time=shared $R.num_probes=4 $R.probe=rademacher
    python benchmarks/scores.py --profile study --seeds 0 --variants $R.weight=0 uniform_time+loss.jacobian_regularizer.weight=0
    python benchmarks/scores.py --profile study --seeds 0 1 --variants $R.target=endpoint+$R.weight=0.1 \
        $R.target=endpoint+$R.weight=1 $R.target=endpoint+$R.weight=10 $R.time_power=2 $R.time_power=2+$R.weight=0.1
    python benchmarks/ablation.py          # the table and plot from the finished runs

Besides the final success (the study's per-run results), each run's mechanism is read from its
run directory once and committed beside the results (``per-run/study-mechanism/<dataset>/``):
its logged ``jacobian_norm_sq`` (the penalty's Hutchinson estimate of ``E||du/da_t||_F^2`` at the
penalty's t) and ``distillation_loss`` over training, and ``torchrl-pql diagnose`` of its final
checkpoint (``||du/da_t||_F^2`` against t, path straightness, noise sensitivity). Variants without
the penalty log no ``jacobian_norm_sq``; the two ``weight=0`` rows are PQL-PDE and FQL's losses
(uniform time, lambda 0) with the penalty computed but weighted 0, so that its size is logged.

Writes ``benchmarks/results/ablation-study.{json,md,png}``.
"""
from __future__ import annotations

import argparse
import csv
import json
import pathlib
import statistics
import sys

from torchrl_pql.data import default_data_dir
from torchrl_pql.study import collect_dir
from torchrl_pql.sweep import Run

J = "loss.jacobian_regularizer"
R = f"pql+{J}"
# (variant spec, what it changes); the study's four methods frame the options
OPTIONS = [
    ("pql", "PQL: the paper's defaults (λ 0.015 per coordinate)"),
    (f"{R}.weight=0.001", "λ 0.001"),
    (f"{R}.weight=0.003", "λ 0.003"),
    (f"{R}.weight=0.075", "λ 0.075 = λ 0.015 read as the full norm (d = 5)"),
    ("no_pde", "λ 0 (PQL-PDE)"),
    (f"{R}.weight=0", "λ 0, penalty logged (PQL-PDE)"),
    (f"{R}.warmup_steps=20000", "λ ramped from 0 over the first 20k steps"),
    (f"{R}.time=shared", "penalty at the flow term's Beta t (shared)"),
    (f"{R}.num_probes=4", "4 Hutchinson probes"),
    (f"{R}.probe=rademacher", "Rademacher probes"),
    (f"{R}.target=endpoint+{J}.weight=0.1", "endpoint penalty ||I + (1 - t) J||², λ 0.1"),
    (f"{R}.target=endpoint+{J}.weight=1", "endpoint penalty, λ 1"),
    (f"{R}.target=endpoint+{J}.weight=10", "endpoint penalty, λ 10"),
    (f"{R}.time_power=2", "velocity penalty weighted by (1 - t)², λ 0.015"),
    (f"{R}.time_power=2+{J}.weight=0.1", "velocity penalty weighted by (1 - t)², λ 0.1"),
    ("uniform_time", "uniform flow time (PQL-Beta)"),
    ("fql", "FQL"),
    ("uniform_time+loss.jacobian_regularizer.weight=0", "uniform time, λ 0, penalty logged (FQL's losses)"),
]
LOGGED = ("jacobian_norm_sq", "distillation_loss", "loss_flow")
RESULTS = pathlib.Path(__file__).parent / "results"
TIMES_SHOWN = (0.5, 0.8, 0.95)


def read_scalars(path: pathlib.Path) -> list[list[float]]:
    """A torchrl CSVLogger scalar file: ``step,value`` rows."""
    with open(path) as f:
        return [[int(float(step)), float(value)] for step, value in csv.reader(f)]


def mechanism(run_dir: pathlib.Path, data_dir) -> dict:
    """The run's logged scalars of :data:`LOGGED` and the diagnostics of its final checkpoint."""
    from torchrl_pql.diagnostics import diagnose_run

    logs = run_dir / "logs" / "scalars" / "train"
    logged = {key: read_scalars(logs / f"{key}.csv") for key in LOGGED if (logs / f"{key}.csv").exists()}
    diagnostics = diagnose_run(run_dir, data_dir=data_dir)
    return {"logged": logged, "diagnostics": {k: diagnostics[k] for k in (
        "step", "t", "ideal", "jacobian_norm_sq", "flow_loss", "straightness", "straightness_relative",
        "flow_noise_sensitivity", "one_step_noise_sensitivity", "action_mse")}}


def _trained_on(run_dir: pathlib.Path) -> str | None:
    """The task folder of the dataset a run directory trained on (None if its config is unreadable)."""
    try:
        dataset = json.loads((run_dir / "config.json").read_text())["data"]["dataset"]
    except (OSError, ValueError, KeyError):
        return None
    return Run(dataset, "pql", 0).group


def extract(table: dict, runs_dir: pathlib.Path, out_dir: pathlib.Path, data_dir) -> None:
    """Writes the mechanism file of every finished run that has none yet and whose run directory is here."""
    for task, rows in table.items():
        for spec, row in rows.items():
            for seed in row["seeds"]:
                name = Run(task, spec, seed).name
                path = out_dir / task / f"{name}.json"
                # where torchrl_pql.sweep keeps the runs, and where the study's first runner kept them (one
                # folder per dataset, cube-single's at the top); a run directory counts only if it trained this task
                if path.exists():
                    continue
                candidates = (runs_dir / "runs" / task / name, runs_dir / task.removeprefix("ogbench-") / name, runs_dir / task / name, runs_dir / name)
                run_dir = next((d for d in candidates if (d / "checkpoints").is_dir() and _trained_on(d) == task), None)
                if run_dir is None:
                    continue
                print(f"extracting {task}/{name}", flush=True)
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(json.dumps(mechanism(run_dir, data_dir)))


def _mean(values):
    return statistics.mean(values) if values else None


def summarize(table: dict, out_dir: pathlib.Path) -> dict:
    """Per task, one row per option that has finished runs: success and mechanism over its seeds."""
    result = {}
    for task, rows in table.items():
        baseline = dict(zip(rows["pql"]["seeds"], rows["pql"]["final"])) if "pql" in rows else {}
        out = []
        for spec, label in OPTIONS:
            row = rows.get(spec)
            if row is None:
                continue
            mech = [json.loads(p.read_text()) for s in row["seeds"]
                    if (p := out_dir / task / f"{Run(task, spec, s).name}.json").exists()]
            paired = [v - baseline[s] for s, v in zip(row["seeds"], row["final"]) if s in baseline]
            logged_j = [statistics.mean(v for step, v in m["logged"]["jacobian_norm_sq"] if step > 30_000)
                        for m in mech if "jacobian_norm_sq" in m["logged"]]
            diag = [m["diagnostics"] for m in mech]
            out.append({
                "spec": spec, "option": label, "seeds": row["seeds"], "final": row["final"],
                "mean": statistics.mean(row["final"]),
                "vs_pql": _mean(paired) if spec != "pql" else None, "paired_seeds": len(paired),
                "curves": row["curves"],
                "logged_jacobian_norm_sq_last10k": _mean(logged_j),
                "distillation_loss_last10k": _mean([statistics.mean(v for step, v in m["logged"]["distillation_loss"] if step > 30_000)
                                                    for m in mech if "distillation_loss" in m["logged"]]),
                "diagnosed_seeds": len(diag),
                "jacobian_norm_sq_at": {str(t): _mean([d["jacobian_norm_sq"][d["t"].index(t)] for d in diag]) for t in TIMES_SHOWN},
                "straightness_relative": _mean([d["straightness_relative"] for d in diag]),
                "flow_noise_sensitivity": _mean([d["flow_noise_sensitivity"] for d in diag]),
                "action_mse": _mean([d["action_mse"] for d in diag]),
                "flow_loss_at": {str(t): _mean([d["flow_loss"][d["t"].index(t)] for d in diag]) for t in TIMES_SHOWN},
                "logged_curves": [m["logged"].get("jacobian_norm_sq") for m in mech if "jacobian_norm_sq" in m["logged"]],
                "diagnostics_curves": [d["jacobian_norm_sq"] for d in diag],
                "t": diag[0]["t"] if diag else None, "ideal": diag[0]["ideal"] if diag else None,
            })
        result[task] = out
    return result


def _fmt(value, spec="{:.1f}"):
    return "–" if value is None else spec.format(value)


def _paired(row: dict) -> str:
    return "–" if row["vs_pql"] is None else f"{row['vs_pql']:+.1f} ({row['paired_seeds']})"


def to_markdown(result: dict, command: str) -> str:
    lines = ["# Why the penalty slows learning at a CPU budget: the ablation", "", f"- command: `{command}`",
             "- budget: the study profile (`scores.py --profile study`): [256, 256], 40k compiled steps, 50 final episodes", ""]
    for task, rows in result.items():
        ideal = dict(zip(rows[0]["t"], rows[0]["ideal"])) if rows and rows[0]["t"] else {}
        lines += [f"## {task}", "",
                  "| option | final success (%): mean (seeds) | vs PQL, same seeds | logged E‖J‖², last 10k | "
                  f"‖J‖² at t = {' / '.join(map(str, TIMES_SHOWN))} (ideal {' / '.join(f'{ideal.get(t, 0):.0f}' for t in TIMES_SHOWN)}) "
                  f"| flow loss at t = {' / '.join(map(str, TIMES_SHOWN))} | relative straightness | flow noise sensitivity "
                  "| flow action MSE | distillation loss, last 10k |",
                  "|---|---|---:|---:|---|---|---:|---:|---:|---:|"]
        for r in rows:
            j, fit = r["jacobian_norm_sq_at"], r["flow_loss_at"]
            lines.append(
                f"| {r['option']} | {r['mean']:.1f} ({', '.join(f'{v:.0f}' for v in r['final'])}) | "
                f"{_paired(r)} | "
                f"{_fmt(r['logged_jacobian_norm_sq_last10k'])} | "
                f"{' / '.join(_fmt(j[str(t)]) for t in TIMES_SHOWN)} | {' / '.join(_fmt(fit[str(t)], '{:.3f}') for t in TIMES_SHOWN)} | "
                f"{_fmt(r['straightness_relative'], '{:.3f}')} | {_fmt(r['flow_noise_sensitivity'], '{:.3f}')} | "
                f"{_fmt(r['action_mse'], '{:.4f}')} | {_fmt(r['distillation_loss_last10k'], '{:.4f}')} |")
        lines += ["", "Success is the final 50-episode evaluation; \"vs PQL\" is the mean paired difference over the seeds "
                  "both have (their count in brackets). The mechanism columns are means over the runs with a mechanism file: "
                  "the logged penalty estimate at the penalty's own t, and `torchrl-pql diagnose` of the final checkpoint "
                  "(exact ‖du/da_t‖²_F at the interpolant, the per-coordinate flow-matching loss there, and the 10-step "
                  "flow's action against the dataset's, on 1024 dataset transitions).", ""]
    return "\n".join(lines)


def plot(result: dict, path: pathlib.Path) -> pathlib.Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(result)
    fig, axes = plt.subplots(len(tasks), 3, figsize=(15, 4.2 * len(tasks)), squeeze=False)
    for ax_row, task in zip(axes, tasks):
        rows = result[task]
        y = range(len(rows))
        ax_row[0].barh(list(y), [r["mean"] for r in rows], color="lightgray")
        for k, r in enumerate(rows):
            ax_row[0].plot(r["final"], [k] * len(r["final"]), "ko", ms=3)
        ax_row[0].set_yticks(list(y), [r["option"] for r in rows], fontsize=7)
        ax_row[0].invert_yaxis()
        ax_row[0].set_xlabel("final success (%): mean (bar), seeds (dots)")
        ax_row[0].set_title(task, fontsize=9)
        for k, r in enumerate(rows):
            for i, curve in enumerate(r["logged_curves"]):
                ax_row[1].plot([s for s, _ in curve], [v for _, v in curve], color=f"C{k % 10}", lw=0.8,
                               label=r["option"] if i == 0 else None)
            for i, curve in enumerate(r["diagnostics_curves"]):
                ax_row[2].semilogy(r["t"], curve, color=f"C{k % 10}", lw=0.8, marker="o", ms=2,
                                   label=r["option"] if i == 0 else None)
        ax_row[1].set_xlabel("gradient steps")
        ax_row[1].set_ylabel("logged E ||du/da_t||_F² (penalty's t)")
        ax_row[1].legend(fontsize=6)
        if rows and rows[0]["t"]:
            ax_row[2].semilogy(rows[0]["t"], rows[0]["ideal"], "k--", label="ideal d / (1 - t)²")
        ax_row[2].set_xlabel("t")
        ax_row[2].set_ylabel("E ||du/da_t||_F², final checkpoint")
        ax_row[2].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data-dir", default=None, help="where the study's run directories are (default: the data directory)")
    parser.add_argument("--out", default=str(RESULTS))
    args = parser.parse_args()
    out = pathlib.Path(args.out)
    data_dir = pathlib.Path(args.data_dir) if args.data_dir else default_data_dir()
    specs = {spec for spec, _ in OPTIONS}
    table = {task: {spec: row for spec, row in rows.items() if spec in specs}
             for task, rows in collect_dir(out / "per-run" / "study").items()}
    mechanism_dir = out / "per-run" / "study-mechanism"
    extract(table, data_dir / "runs" / "scores-study", mechanism_dir, args.data_dir)
    result = summarize(table, mechanism_dir)
    command = "python benchmarks/ablation.py " + " ".join(sys.argv[1:])
    prefix = out / "ablation-study"
    prefix.with_suffix(".json").write_text(json.dumps({"command": command.strip(), "tasks": result}, indent=2))
    prefix.with_suffix(".md").write_text(to_markdown(result, command.strip()))
    plot(result, prefix.with_suffix(".png"))
    print(prefix.with_suffix(".md").read_text())


if __name__ == "__main__":
    main()
