"""Aggregates a sweep's finished runs the way the field reports them.

Per task and variant: the mean and std over seeds and every seed's value (the paper's Tables 3 and 6). Across tasks, from
``rliable``: the interquartile mean (IQM) with stratified-bootstrap 95% confidence intervals, performance profiles and
IQM curves over training with their bands. Scores are success rates (or D4RL-normalised returns) in percent; rliable sees
them as fractions. Only the tables' shapes are ours: rliable neither reads result files nor lays out the paper's table;
nor does it pair two methods' seeds with their episodes' binomial error (:func:`paired`)."""
from __future__ import annotations

import contextlib
import json
import pathlib
import statistics

import numpy as np

from torchrl_pql.options import VARIANTS
from torchrl_pql.report import pyplot, save_figure, score_key
from torchrl_pql.sweep import Run, Sweep, parse_variant


def method_name(spec: str) -> str:
    variant, overrides = parse_variant(spec)
    return " ".join([VARIANTS[variant]["name"] if variant in VARIANTS else variant, *overrides])


def score(row: dict) -> float:
    """An evaluation's score: its success rate (%) where the task has one, else its D4RL-normalised return."""
    if (key := score_key(row)) is not None:
        return row[key]
    raise KeyError(f"evaluation at step {row.get('step')} has neither 'success' nor 'normalized_score'")


def final_score(result: dict) -> float:
    """The final evaluation's score (where there was no final one, the last training step's, as its curve point)."""
    return score(result["final"]) if result.get("final") else curve(result["eval"])[-1][1]


def curve(evaluations: list[dict]) -> list[list]:
    """``[[step, score], ...]``, one point per step. A step evaluated twice (a run resumed at its last step by an older
    ``StepEvaluatorHook``) gets its evaluations' mean: every one is used, and the curve has the same steps as others'."""
    by_step: dict = {}
    for row in evaluations:
        by_step.setdefault(row["step"], []).append(score(row))
    return [[step, statistics.mean(values)] for step, values in by_step.items()]


def collect(sweep: Sweep, runs: list[Run]) -> dict:
    """``{task: {spec: {"seeds", "final", "curves", "steps_per_s"}}}`` of the runs that have a result."""
    table: dict = {}
    for run in runs:
        result = sweep.result(run)
        if result is None:
            continue
        row = table.setdefault(run.group, {}).setdefault(run.spec, {"seeds": [], "final": [], "curves": [], "steps_per_s": []})
        row.setdefault("score", score_key(result["final"] or result["eval"][-1]))  # "success" or "normalized_score"
        row["seeds"].append(run.seed)
        row["final"].append(final_score(result))
        row["curves"].append(curve(result["eval"]))
        row["steps_per_s"].append(result["steps_per_s_median"])
    return table


def collect_dir(results_dir) -> dict:
    """:func:`collect` over every result file under ``results_dir/<dataset>/``, whatever sweep wrote it."""
    results_dir = pathlib.Path(results_dir)
    runs = []
    for path in sorted(results_dir.glob("*/*.json")):
        result = json.loads(path.read_text())
        spec = "+".join([result["variant"], *result.get("overrides", [])])
        run = Run(result["dataset"], spec, result["seed"])
        if run.group != path.parent.name or run.name != path.stem:
            raise ValueError(f"{path} holds the result of {run.group}/{run.name}")
        runs.append(run)
    order = {spec: i for i, spec in enumerate(VARIANTS)}  # PQL's variants first, in the paper's order
    runs.sort(key=lambda r: (order.get(parse_variant(r.spec)[0], len(order)), r.spec, r.seed))
    return collect(Sweep(results_dir.parent, results_dir, match_settings=False), runs)


def _matrix(table: dict, spec: str, tasks: list[str], key=lambda row, i: row["final"][i]):
    """(runs x tasks) for the seeds that every task has finished, as fractions; None if none."""
    rows = [table[t].get(spec) for t in tasks]
    if any(r is None for r in rows):
        return None, []
    seeds = sorted(set.intersection(*(set(r["seeds"]) for r in rows)))
    if not seeds:
        return None, []
    return np.array([[key(r, r["seeds"].index(s)) / 100.0 for r in rows] for s in seeds]), seeds


@contextlib.contextmanager
def _numpy_seeded(seed: int):
    """numpy's global generator seeded, and put back after; yields a ``RandomState`` of the same seed for rliable's
    ``random_state``. rliable 1.2's StratifiedBootstrap draws its resamples with ``np.random.choice``
    (``update_indices``), not from the ``random_state`` it is handed, so without this the intervals change per call."""
    import warnings

    state = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():  # rliable 1.2 hands arch a RandomState, which arch 7 deprecates; same draws
            warnings.filterwarnings("ignore", "random_state is deprecated", FutureWarning)
            yield np.random.RandomState(seed)
    finally:
        np.random.set_state(state)


def aggregate(table: dict, *, reps: int = 2000, seed: int = 0) -> dict:
    """The per-task table plus rliable's across-task IQM, mean, performance profile and IQM curves."""
    from rliable import library as rly
    from rliable import metrics

    tasks = sorted(table)
    specs = list(dict.fromkeys(spec for t in tasks for spec in table[t]))
    per_task = {
        task: {
            spec: {"mean": statistics.mean(row["final"]), "std": statistics.stdev(row["final"]) if len(row["final"]) > 1 else 0.0,
                   "seeds": row["seeds"], "values": row["final"], "steps_per_s_median": statistics.median(row["steps_per_s"])}
            for spec, row in table[task].items()
        }
        for task in tasks
    }
    finals = {spec: found for spec in specs if (found := _matrix(table, spec, tasks))[0] is not None}  # spec -> (matrix, seeds)
    iqm = lambda x: np.array([metrics.aggregate_iqm(x)])  # noqa: E731
    iqm_mean = lambda x: np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])  # noqa: E731
    taus = np.linspace(0.0, 1.0, 21)
    across: dict = {}
    for spec, (matrix, seeds) in finals.items():
        # each method's own seeded draws (see _numpy_seeded): adding a method leaves the others' intervals as they were
        with _numpy_seeded(seed) as rng:
            points, intervals = rly.get_interval_estimates({spec: matrix}, iqm_mean, reps=reps, random_state=rng)
            profiles, profile_cis = rly.create_performance_profile({spec: matrix}, taus, reps=reps)
            across[spec] = {
                "seeds": seeds, "iqm": 100 * points[spec][0], "iqm_ci": (100 * intervals[spec][:, 0]).tolist(),
                "mean": 100 * points[spec][1], "mean_ci": (100 * intervals[spec][:, 1]).tolist(),
                "profile": {"tau": (100 * taus).tolist(), "fraction": profiles[spec].tolist(), "ci": profile_cis[spec].tolist()},
            }
            curves = [table[t][spec]["curves"] for t in tasks]
            steps = [s for s, _ in curves[0][0]]
            if any([s for s, _ in c] != steps for task_curves in curves for c in task_curves):
                continue  # runs evaluated at different steps: no common curve
            per_step = {f"{i}": _matrix(table, spec, tasks, key=lambda row, j, i=i: row["curves"][j][i][1])[0] for i in range(len(steps))}
            p, ci = rly.get_interval_estimates(per_step, iqm, reps=reps, random_state=rng)
            across[spec]["curve"] = {"step": steps, "iqm": [100 * p[f"{i}"][0] for i in range(len(steps))],
                                     "ci": [(100 * ci[f"{i}"][:, 0]).tolist() for i in range(len(steps))]}
    # each task's IQM over every seed it has (not only those every task has), seeded apart from the across-task draws
    for task in tasks:
        for spec, row in table[task].items():
            if len(row["final"]) > 1:
                matrix = {spec: np.array(row["final"])[:, None] / 100.0}
                with _numpy_seeded(seed) as rng:
                    p, ci = rly.get_interval_estimates(matrix, iqm, reps=reps, random_state=rng)
                per_task[task][spec].update(iqm=100 * p[spec][0], iqm_ci=(100 * ci[spec][:, 0]).tolist())
    return {"tasks": tasks, "methods": specs, "per_task": per_task, "across_tasks": across,
            "note": "IQM and mean across tasks over the seeds every task finished; 95% stratified-bootstrap CIs (rliable)"}


def paired(table: dict, against: str, episodes: int) -> dict:
    """Each method's final score less ``against``'s, per task, over the seeds both finished (paired by seed).

    ``{"against", "episodes", "tasks": {task: {spec: {"seeds", "differences", "mean", "binomial_se", "seed_std"}}},
    "unpaired": {task: {spec: [seeds]}}}``, in points. ``binomial_se`` is the standard error of the mean difference
    from the final evaluation's ``episodes`` alone, the two evaluations taken as independent: each success rate's
    variance is ``p (1 - p) / (n + 4)`` at the Agresti-Coull rate ``p = (successes + 2) / (n + 4)``, so that 0 or 100%
    is not read as certain. It says how well the episodes measured the trained policies, not how much a method
    varies from seed to seed: that is ``seed_std``, the differences' spread (None with one seed). None where the
    score is a normalised return, not a rate. ``unpaired``: the seeds of a method, or of ``against``, that the other
    has not finished in that task (left out of the mean). Written here: rliable bootstraps one method's scores, not
    a paired difference with its episodes' error."""
    if not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"paired: episodes={episodes!r}: the final evaluation's episodes, an int >= 1")
    if not any(against in rows for rows in table.values()):
        raise ValueError(f"paired: against={against!r} has no finished run (methods: "
                         f"{', '.join(dict.fromkeys(s for rows in table.values() for s in rows))})")

    def variance(score: float) -> float:
        rate = (score / 100 * episodes + 2) / (episodes + 4)
        return rate * (1 - rate) / (episodes + 4)

    out: dict = {}
    unpaired: dict = {}
    for task in sorted(table):
        ref = table[task].get(against)
        for spec, row in table[task].items():
            if spec == against:
                continue
            theirs = set(ref["seeds"]) if ref is not None else set()
            if lonely := sorted(set(row["seeds"]) ^ theirs):
                unpaired.setdefault(task, {})[spec] = lonely
            seeds = sorted(set(row["seeds"]) & theirs)
            if not seeds:
                continue
            pairs = [(row["final"][row["seeds"].index(s)], ref["final"][ref["seeds"].index(s)]) for s in seeds]
            rates = row.get("score", "success") == ref.get("score", "success") == "success"
            differences = [a - b for a, b in pairs]
            out.setdefault(task, {})[spec] = {
                "seeds": seeds, "differences": differences, "mean": statistics.mean(differences),
                "binomial_se": 100 * sum(variance(a) + variance(b) for a, b in pairs) ** 0.5 / len(seeds) if rates else None,
                "seed_std": statistics.stdev(differences) if len(seeds) > 1 else None}
    return {"against": against, "episodes": episodes, "tasks": out, "unpaired": unpaired}


def _signed(value: float, digits: int) -> str:
    """``+1.0``, ``-2.0``; float noise around zero prints as ``+0``, not ``-0``."""
    return f"{round(value, digits) or 0.0:+.{digits}f}"


def to_markdown(result: dict, title: str = "Learning quality") -> str:
    """The paper's Table 3/6 form: tasks x methods, mean ± std over seeds, each seed's value, then the aggregates."""
    methods = result["methods"]
    lines = [f"# {title}", ""]
    for key in ("budget", "machine", "command"):
        if key in result:
            value = result[key]
            lines.append(f"- {key}: " + (", ".join(f"{k} {v}" for k, v in value.items()) if isinstance(value, dict) else f"`{value}`"))
    lines += ["", "| task | " + " | ".join(method_name(m) for m in methods) + " |", "|---|" + "---:|" * len(methods)]
    for task in result["tasks"]:
        cells = []
        for m in methods:
            row = result["per_task"][task].get(m)
            if row is None:
                cells.append("–")
            elif len(row["values"]) == 1:  # one seed has no spread: no "± 0.0"
                cells.append(f"{row['mean']:.1f} (1 seed)")
            else:
                cells.append(f"{row['mean']:.1f} ± {row['std']:.1f} ({', '.join(f'{v:.0f}' for v in row['values'])})")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    across = result["across_tasks"]

    def interval(a: dict, key: str) -> str:  # one seed per task: the bootstrap has nothing to resample
        lo, hi = a[f"{key}_ci"]
        return f"{a[key]:.1f} [{lo:.1f}, {hi:.1f}]" if len(a.get("seeds", [])) != 1 else f"{a[key]:.1f} (1 seed, no interval)"

    if across:
        lines.append("| **IQM [95% CI]** | " + " | ".join(interval(across[m], "iqm") if m in across else "–" for m in methods) + " |")
        lines.append("| mean [95% CI] | " + " | ".join(interval(across[m], "mean") if m in across else "–" for m in methods) + " |")
        lines.append("| seeds | " + " | ".join(str(len(across[m]["seeds"])) if m in across else "–" for m in methods) + " |")
    lines += ["", f"Cells: final success (%), mean ± std over seeds (each seed's value; one seed: its value). {result['note']}."]
    if len(result["tasks"]) > 1 and any("iqm" in row for rows in result["per_task"].values() for row in rows.values()):
        lines += ["", "IQM per task over its own seeds [95% CI]:", "",
                  "| task | " + " | ".join(method_name(m) for m in methods) + " |", "|---|" + "---:|" * len(methods)]
        for task in result["tasks"]:
            cells = [result["per_task"][task].get(m, {}) for m in methods]
            lines.append(f"| {task} | " + " | ".join(interval(c, "iqm") if "iqm" in c else "–" for c in cells) + " |")
    curves = {m: a["curve"] for m, a in across.items() if "curve" in a}
    if curves:
        steps = next(iter(curves.values()))["step"]
        lines += ["", "IQM success (%) across tasks at each evaluation [95% CI]:", "",
                  "| method | " + " | ".join(f"{s:,}" for s in steps) + " |", "|---|" + "---:|" * len(steps)]
        for m, c in curves.items():
            one = len(across[m]["seeds"]) == 1
            lines.append(f"| {method_name(m)}{' (1 seed)' if one else ''} | " + " | ".join(
                f"{v:.0f}" if one else f"{v:.0f} [{lo:.0f}, {hi:.0f}]" for v, (lo, hi) in zip(c["iqm"], c["ci"])) + " |")
    if result.get("paired"):
        pair = result["paired"]
        lines += ["", f"Paired by seed, each method less {method_name(pair['against'])}, final success (points): the mean "
                  f"difference ± its standard error from the {pair['episodes']} episodes alone (binomial, Agresti-Coull; "
                  "not the seed-to-seed variance), then the differences' spread over seeds and each seed's difference:", "",
                  "| task | method | seeds | mean ± episodes' SE | seed std | each seed |", "|---|---|---:|---:|---:|---|"]
        for task, rows in pair["tasks"].items():
            for spec, d in rows.items():
                spread = "–" if d["seed_std"] is None else f"{d['seed_std']:.1f}"
                error = "(a return: no binomial SE)" if d["binomial_se"] is None else f"± {d['binomial_se']:.1f}"
                lines.append(f"| {task} | {method_name(spec)} | {len(d['seeds'])} | {_signed(d['mean'], 1)} {error} | "
                             f"{spread} | {', '.join(_signed(v, 0) for v in d['differences'])} |")
        lonely = [f"{task} {method_name(spec)} seed {', '.join(map(str, seeds))}"
                  for task, rows in pair.get("unpaired", {}).items() for spec, seeds in rows.items()]
        if lonely:
            lines += ["", f"Not paired (one side has not finished): {'; '.join(lonely)}."]
    return "\n".join(lines) + "\n"


def plot(result: dict, path: pathlib.Path, title: str = "") -> pathlib.Path:
    """Three panels: IQM and mean with CIs, performance profiles, IQM curves with bands."""
    plt = pyplot()

    across = result["across_tasks"]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    labels = {m: method_name(m) + (" (1 seed)" if len(across[m]["seeds"]) == 1 else "") for m in across}
    for k, m in enumerate(across):
        a, color = across[m], f"C{k}"
        bands = len(a["seeds"]) > 1  # one seed per task: the bootstrap has nothing to resample, no band to draw
        for j, key in enumerate(("iqm", "mean")):
            lo, hi = a[f"{key}_ci"]
            axes[0].errorbar(a[key], k + 0.2 * j, xerr=[[a[key] - lo], [hi - a[key]]] if bands else None,
                             fmt="o" if j == 0 else "s", color=color, capsize=3, label=None)
        prof = a["profile"]
        axes[1].plot(prof["tau"], prof["fraction"], color=color, label=labels[m])
        if bands:
            axes[1].fill_between(prof["tau"], prof["ci"][0], prof["ci"][1], color=color, alpha=0.15)
        if "curve" in a:
            c = a["curve"]
            axes[2].plot(c["step"], c["iqm"], marker="o", color=color, label=labels[m])
            if bands:
                axes[2].fill_between(c["step"], [lo for lo, _ in c["ci"]], [hi for _, hi in c["ci"]], color=color, alpha=0.15)
    axes[0].set_yticks(range(len(across)), [labels[m] for m in across], fontsize=8)
    axes[0].set_xlabel("success (%): IQM (o) and mean (s), 95% CI")
    axes[1].set_xlabel("success threshold τ (%)")
    axes[1].set_ylabel("fraction of runs > τ")
    axes[1].legend(fontsize=7)
    axes[2].set_xlabel("gradient steps")
    axes[2].xaxis.set_major_formatter(lambda x, _: f"{x / 1e6:g}M" if x >= 1e6 else f"{x / 1000:g}k")  # 25k ... 200k
    axes[2].set_ylabel("IQM success (%)")
    fig.suptitle(title or ", ".join(result["tasks"]), fontsize=9)
    return save_figure(fig, path, 120)


def plot_table(result: dict, path: pathlib.Path) -> pathlib.Path:
    """The Markdown table as an image (for slides and issues)."""
    plt = pyplot()

    lines = to_markdown(result).splitlines()
    first = next(i for i, line in enumerate(lines) if line.startswith("| "))
    end = next((i for i in range(first, len(lines)) if not lines[i].startswith("|")), len(lines))
    rows = [line.strip("|").split("|") for line in lines[first:end] if line.startswith("| ")]  # the first table
    n_methods = len(result["methods"])
    rows = [[c.strip().replace("**", "") for c in r] for r in rows if len(r) == n_methods + 1]
    header, body = rows[0], rows[1:]
    fig, ax = plt.subplots(figsize=(2.2 + 2.6 * n_methods, 0.45 * (len(body) + 2)))
    ax.axis("off")
    table = ax.table(cellText=body, colLabels=header, loc="center", cellLoc="center")
    table.auto_set_font_size(False)
    table.set_fontsize(7)
    return save_figure(fig, path, 150)


def write(result: dict, prefix: pathlib.Path, title: str = "Learning quality") -> list[pathlib.Path]:
    """``<prefix>.json``, ``.md``, ``.png`` (aggregates) and ``-table.png``."""
    prefix = pathlib.Path(prefix)
    prefix.parent.mkdir(parents=True, exist_ok=True)
    paths = [prefix.with_suffix(".json"), prefix.with_suffix(".md")]
    paths[0].write_text(json.dumps(result, indent=2))
    paths[1].write_text(to_markdown(result, title))
    if result["across_tasks"]:
        paths.append(plot(result, prefix.with_suffix(".png"), title))
        paths.append(plot_table(result, prefix.with_name(prefix.name + "-table.png")))
    return paths

