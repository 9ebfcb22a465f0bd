"""Learning quality: variants x seeds (x datasets, x a grid) at a fixed budget, in the form of the paper's Tables 3 and 6.

A profile is a budget (networks, steps, evaluations); the runs go through
``torchrl_pql.sweep`` (submitit: local processes here, a SLURM array on a cluster)
and the table through ``torchrl_pql.study`` (rliable: IQM, bootstrap CIs,
performance profiles). Each finished run's compact result is written under
``benchmarks/results/per-run/<profile>/<dataset>/`` and committed, so a later
invocation reads it instead of rerunning it; an interrupted run resumes from its
checkpoint.

    torchrl-pql generate cube-single                  # the official-size dataset, once
    python benchmarks/scores.py --profile study --variants pql fql no_pde uniform_time --seeds 0 1 2 3
    python benchmarks/scores.py --profile paper --cluster slurm --partition gpu --gpus-per-job 1 --device cuda
    python benchmarks/scores.py --profile study --collect   # only tabulate what has finished (of --variants, of --datasets if given)
    python benchmarks/scores.py --profile long --collect --against fql   # and each method less FQL, paired by seed

Writes ``benchmarks/results/scores-<profile>.{json,md,png}`` and ``-table.png``; runs live in
the data directory (``<data-dir>/runs/scores-<profile>/``).
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

from machine import hardware

from torchrl_pql import study
from torchrl_pql.data import default_data_dir
from torchrl_pql.options import SWEEP_VARIANTS
from torchrl_pql.signals import Interrupted
from torchrl_pql.sweep import CLUSTERS, Run, Sweep, dataset_label, make_runs, parse_grid, submit, threads_per_job, wait

DEFAULT_DATASET = "ogbench:cube-single-play-singletask-task2-v0"
PROFILES = {
    # the paper's networks and steps (Table 7), for a GPU
    "paper": {"networks.hidden_sizes": [512, 512, 512, 512], "trainer.steps": 1_000_000, "eval.interval": 100_000,
              "eval.episodes": 50},
    # the CPU study of the README: official-size data, [256, 256], 40k compiled steps, 25 episodes at
    # intermediate evaluations and 50 at the end
    "study": {"networks.hidden_sizes": [256, 256], "trainer.steps": 40_000, "eval.interval": 10_000, "eval.episodes": 25,
              "trainer.compile": True},
    # the study's longer budget (issue "A PQL that beats FQL", part 2): 5x the steps, evaluations every 20k
    "long": {"networks.hidden_sizes": [256, 256], "trainer.steps": 200_000, "eval.interval": 20_000, "eval.episodes": 25,
             "trainer.compile": True},
    # the first CPU table (before the study): 20k steps, FQL's tanh GELU
    "cpu": {"networks.hidden_sizes": [256, 256], "trainer.steps": 20_000, "eval.interval": 5_000, "eval.episodes": 25,
            "networks.activation": "gelu_tanh"},
    # the embedded default's settings (its 150 generated episodes, [128, 128], 30k compiled steps)
    "embedded": {"networks.hidden_sizes": [128, 128], "trainer.steps": 30_000, "eval.interval": 5_000, "eval.episodes": 25,
                 "trainer.compile": True},
    # seconds: checks the pipeline end to end
    "smoke": {"networks.hidden_sizes": [16], "trainer.steps": 20, "eval.interval": 10, "eval.episodes": 1},
}
FINAL_EPISODES = {"paper": 0, "study": 50, "long": 50, "cpu": 0, "embedded": 0, "smoke": 1}  # 0: the last training evaluation is final


def profile_overrides(profile: dict) -> list[str]:
    """A profile as config overrides; checkpoints at every evaluation, logs every 500 steps."""
    values = {**profile, "trainer.checkpoint_interval": profile["eval.interval"], "logger.interval": min(500, profile["trainer.steps"])}
    return [f"{k}={json.dumps(v).replace(' ', '')}" for k, v in values.items()]


def diagnose_finished(sweep: Sweep, runs: list, folder: pathlib.Path, table: pathlib.Path, data_dir=None) -> None:
    """``torchrl-pql diagnose`` of each finished run whose checkpoints are on this machine, once, into
    ``folder/<task>/<run>.json``, then every stored diagnosis of ``runs`` into ``table``. Checkpoints are never
    committed and a fresh machine has none, so a run's flow is measured on the machine that trained it, when it
    finishes."""
    from torchrl_pql import diagnostics

    stored = []
    for run in runs:
        target = folder / sweep.result_file(run).relative_to(sweep.results_dir)
        here = any((sweep.run_dir(run) / "checkpoints").glob("checkpoint-*"))
        if not target.exists() and here and sweep.result(run) is not None:
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(json.dumps(diagnostics.diagnose_run(sweep.run_dir(run), data_dir=data_dir), indent=2))
            print(f"diagnosed {run.group}/{run.name}: {target}", flush=True)
        if target.exists():
            stored.append({**json.loads(target.read_text()), "run": f"{run.group.removeprefix('ogbench-')}/{run.name}"})
    if stored:
        table.write_text(diagnostics.to_markdown(stored) + diagnostics.LEGEND)
        print(f"{table} ({len(stored)} runs)")


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--profile", choices=sorted(PROFILES), default="study")
    parser.add_argument("--datasets", nargs="+",
                        help=f"default: {DEFAULT_DATASET}; with --collect, default: every dataset that has finished runs")
    parser.add_argument("--variants", nargs="+", default=list(SWEEP_VARIANTS),
                        help="each optionally with overrides: pql+loss.jacobian_regularizer.weight=0.003")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3])
    parser.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2")
    parser.add_argument("--cluster", choices=CLUSTERS, default="local")
    parser.add_argument("--parallel", type=int, default=1, help="local: runs at once (threads split between them)")
    parser.add_argument("--partition")
    parser.add_argument("--gpus-per-job", type=int, default=0)
    parser.add_argument("--cpus-per-job", type=int)
    parser.add_argument("--time-limit", type=int, default=24 * 60, help="minutes per job")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--data-dir", default=None)
    parser.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results"))
    parser.add_argument("--diagnose", action="store_true",
                        help="also diagnose each finished run whose checkpoints are here (per-run/<profile>-diagnostics/) "
                             "and write diagnostics-<profile>.md over every stored one")
    parser.add_argument("--against", metavar="SPEC",
                        help="also tabulate each method's final success less this one's, paired by seed, with the final "
                             "episodes' binomial error and the seed spread (one of --variants)")
    parser.add_argument("--collect", action="store_true",
                        help="only tabulate: every finished run of the profile and the --variants (the ablation: ablation.py)")
    args = parser.parse_args()
    if args.against is not None and args.against not in args.variants:
        raise SystemExit(f"scores.py: --against {args.against} is not one of --variants ({' '.join(args.variants)})")

    data_dir = pathlib.Path(args.data_dir) if args.data_dir else default_data_dir()
    threads = threads_per_job(args.parallel) if args.cluster == "local" else args.cpus_per_job or 2
    base = [*profile_overrides(PROFILES[args.profile]), f"trainer.device={args.device}", f"trainer.threads={threads}"]
    if args.data_dir:
        base.append(f"data.data_dir={data_dir}")
    out = pathlib.Path(args.out)
    sweep = Sweep(data_dir / "runs" / f"scores-{args.profile}", out / "per-run" / args.profile, base=tuple(base),
                  final_episodes=FINAL_EPISODES[args.profile], data_dir=args.data_dir)
    datasets = args.datasets or [DEFAULT_DATASET]
    runs = make_runs(datasets, args.variants, args.seeds, parse_grid(args.grid))
    if not args.collect:
        jobs = submit(runs, sweep, cluster=args.cluster, parallel=args.parallel, partition=args.partition,
                      gpus_per_job=args.gpus_per_job, cpus_per_job=args.cpus_per_job, time_limit_min=args.time_limit)
        print(f"{len(runs)} runs, {len(jobs)} {args.cluster} job(s); logs in {sweep.sweep_dir / 'submitit'}", flush=True)
        try:
            wait(jobs)
        except Interrupted as err:  # the local runs have stopped, each with a checkpoint
            print(f"scores.py: interrupted: {err}", file=sys.stderr)
            sys.exit(130)
    if args.collect:  # every finished run of the profile (of the --datasets, if given) of the --variants given
        groups = None if args.datasets is None else {Run(d, "", 0).group for d in args.datasets}
        table = {task: {spec: row for spec, row in rows.items() if spec in args.variants}
                 for task, rows in study.collect_dir(sweep.results_dir).items() if groups is None or task in groups}
        table = {task: rows for task, rows in table.items() if rows}
        missing = set() if groups is None else groups - table.keys()
        if missing:  # a mistyped name must not rewrite the table without it
            raise SystemExit(f"scores.py: no finished runs of {' '.join(args.variants)} for {', '.join(sorted(missing))} "
                             f"under {sweep.results_dir} (it has: {', '.join(p.name for p in sorted(sweep.results_dir.glob('*/'))) or 'nothing'})")
        if not table:
            raise SystemExit(f"scores.py: no finished runs of {' '.join(args.variants)} under {sweep.results_dir}")
    else:
        table = study.collect(sweep, runs)
    if args.diagnose:
        diagnose_finished(sweep, runs, out / "per-run" / f"{args.profile}-diagnostics", out / f"diagnostics-{args.profile}.md",
                          data_dir=args.data_dir)
    result = study.aggregate(table)
    if args.against is not None:
        profile = PROFILES[args.profile]
        try:
            result["paired"] = study.paired(table, args.against, FINAL_EPISODES[args.profile] or profile["eval.episodes"])
        except ValueError as err:  # --against has no finished run: named, and no table is rewritten without it
            raise SystemExit(f"scores.py: {err}") from None
    labels = {dataset_label(d): d for d in datasets}
    argv = [a if a not in labels.values() else dataset_label(a) for a in sys.argv[1:]]
    result["budget"] = {"profile": args.profile, **PROFILES[args.profile], "final_episodes": FINAL_EPISODES[args.profile]}
    result["machine"] = hardware(args.device)
    result["command"] = "python benchmarks/scores.py " + " ".join(argv)
    paths = study.write(result, out / f"scores-{args.profile}", title=f"Learning quality ({args.profile} profile)")
    print(paths[1].read_text())
    print("\n".join(map(str, paths)))


if __name__ == "__main__":
    main()
