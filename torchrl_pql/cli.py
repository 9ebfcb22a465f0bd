"""``torchrl-pql``: train, evaluate and generate data from one command.

    torchrl-pql train                                   # the embedded default
    torchrl-pql train ogbench:cube-single-play-singletask-task2-v0 --variant pql
    torchrl-pql train DATASET loss.jacobian_regularizer.weight=0.01 trainer.steps=50000
    torchrl-pql train minari:D4RL/pen/human-v2 --steps 500000 --device cuda
    torchrl-pql eval RUN_DIR --episodes 50
    torchrl-pql generate cube-single --episodes 1000
    torchrl-pql info ogbench:cube-single-play-singletask-v0
    torchrl-pql diagnose RUN_DIR [RUN_DIR ...] --out flow
    torchrl-pql sweep DATASET --variants pql fql --seeds 0 1 2 trainer.steps=40000 --cluster slurm --partition gpu

The ``train`` flags are generated from ``torchrl_pql.config``: one ``--flag`` per field (its help and choices come
from the field), and any field by its dotted path as a Hydra-style ``key=value`` override."""
from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys

from torchrl_pql import __version__
from torchrl_pql.options import CLUSTERS, EVAL_EPISODES, EVAL_SEED, GENERATED_ENVS, GENERATED_EPISODES, SWEEP_VARIANTS, leaves
from torchrl_pql.presets import EMBEDDED_DEFAULT, EMBEDDED_ENV, EMBEDDED_EPISODES

# Only the standard library and torch-free modules above: --help is answered before torch is imported.


class CLIError(Exception):
    pass


class Parser(argparse.ArgumentParser):
    """argparse without abbreviations (``--step`` is not ``--steps``), whose errors are two lines instead of the whole
    usage first: the error, with the closest option for an unknown one, and where the options are listed."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)
        kwargs.setdefault("formatter_class", argparse.ArgumentDefaultsHelpFormatter)
        super().__init__(*args, **kwargs)
        self.commands: dict[str, argparse.ArgumentParser] = {}  # name -> subcommand parser, for its errors

    def add_subparsers(self, **kwargs):
        action = super().add_subparsers(**kwargs)
        self.commands = action.choices
        return action

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}{self.suggestion(message)}\n{self.prog} --help lists the options\n")

    def suggestion(self, message: str) -> str:
        import difflib

        unknown = [t for t in message.split(": ", 1)[-1].split() if t.startswith("--")] if "unrecognized" in message else []
        options = [o for action in self._actions for o in action.option_strings]
        close = [m for token in unknown for m in difflib.get_close_matches(token.split("=")[0], options, n=1, cutoff=0.75)]
        return f" (did you mean {', '.join(close)}?)" if close else ""


def _add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per config field (argparse refuses a flag twice); unset flags stay absent so presets can fill them."""
    for path, f in leaves():
        if path == "data.dataset":
            continue  # the positional argument
        flags = ["--" + (f.metadata["flag"] or f.name.replace("_", "-")), *("--" + alias for alias in f.metadata["aliases"])]
        default = f.default if f.default_factory is dataclasses.MISSING else f.default_factory()
        shown = " ".join(map(str, default)) if isinstance(default, list) else default
        kwargs = {"default": argparse.SUPPRESS, "dest": path,
                  "help": f"{f.metadata['help']} [{path}; default {shown}]".replace("%", "%%")}
        if isinstance(f.default, bool):
            parser.add_argument(*flags, action=argparse.BooleanOptionalAction, **kwargs)
        elif f.default_factory is not dataclasses.MISSING:  # a list: hidden_sizes
            parser.add_argument(*flags, type=int, nargs="+", **kwargs)
        else:
            kind = next((t for t in (int, float, str) if t.__name__ in str(f.type)), type(f.default))  # Optional[int] too
            parser.add_argument(*flags, type=kind, choices=f.metadata["choices"], **kwargs)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="torchrl-pql", description="PQL for TorchRL: train, evaluate, generate data.")
    parser.add_argument("--version", action="version", version=f"torchrl-pql {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)

    train = commands.add_parser("train", help="train a variant on an offline dataset")
    train.add_argument("dataset", nargs="?", help="ogbench:<name>, minari:<id>, d4rl:<name> or an OGBench .npz path "
                       "(default: the embedded default); then any key=value overrides of the config")
    train.add_argument("--resume", action="store_true", help="continue the newest matching run (or --run-dir)")
    train.add_argument("--no-preset", action="store_true", help="ignore the per-task presets")
    _add_config_arguments(train)

    evaluate = commands.add_parser("eval", help="evaluate a run's newest (or best) checkpoint")
    evaluate.add_argument("run_dir")
    evaluate.add_argument("--episodes", type=int, default=EVAL_EPISODES, help="evaluation episodes (0: none, with --video)")
    evaluate.add_argument("--seed", type=int, default=EVAL_SEED, help="seed of the evaluation environment")
    evaluate.add_argument("--best", action="store_true", help="the checkpoint with the best evaluation instead of the newest")
    evaluate.add_argument("--data-dir", help="where the run's dataset is (default: the run's own)")
    evaluate.add_argument("--no-progress", action="store_true", help="no progress bar")
    evaluate.add_argument("--video", nargs="?", const="", metavar="DIR",
                          help="also render episodes into DIR (default: the run's videos/), one mp4 each (gif without "
                               "torchrl_pql[video]), named with its success and return")
    evaluate.add_argument("--video-episodes", type=int, default=4, help="episodes to render (with --video)")
    evaluate.add_argument("--video-size", type=int, default=160, help="frame width and height in pixels (with --video)")

    generate = commands.add_parser("generate", help="regenerate an OGBench manipulation play dataset")
    generate.add_argument("env", choices=GENERATED_ENVS)
    generate.add_argument("--episodes", type=int, default=GENERATED_EPISODES, help="training episodes (plus 10%% validation)")
    generate.add_argument("--seed", type=int, default=0, help="seed of the data-collecting noise")
    generate.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    generate.add_argument("--data-dir", help="dataset cache (default: $TORCHRL_PQL_DATA or ~/.cache/torchrl_pql)")
    generate.add_argument("--overwrite", action="store_true", help="regenerate a dataset that exists")
    generate.add_argument("--no-progress", action="store_true", help="no progress bar")

    sweep = commands.add_parser("sweep", help="datasets x variants x seeds x a grid, through submitit (SLURM or local)")
    sweep.add_argument("datasets", nargs="+", help="dataset names as for train; then any key=value overrides for every run")
    sweep.add_argument("--variants", nargs="+", default=list(SWEEP_VARIANTS),
                       help="variants, each optionally with overrides: pql+loss.jacobian_regularizer.weight=0.003")
    sweep.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="seeds of every variant")
    sweep.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2",
                       help="a hyperparameter axis, repeatable (every combination runs)")
    sweep.add_argument("--sweep-dir", help="runs, results and submitit logs (default: <data-dir>/sweeps/sweep)")
    sweep.add_argument("--results-dir", help="per-run result files (default: <sweep-dir>/results)")
    sweep.add_argument("--final-episodes", type=int, default=EVAL_EPISODES, help="episodes of each run's final evaluation (0: none)")
    sweep.add_argument("--cluster", choices=CLUSTERS, default="local", help="slurm: one array job per run; local: processes; debug: here")
    sweep.add_argument("--parallel", type=int, default=1, help="local: runs at once (threads split between them)")
    sweep.add_argument("--partition", help="slurm partition")
    sweep.add_argument("--gpus-per-job", type=int, default=0)
    sweep.add_argument("--cpus-per-job", type=int, default=None, help="slurm: CPUs per job (default 2)")
    sweep.add_argument("--time-limit", type=int, default=24 * 60, help="minutes per job (submitit requeues it at the limit)")
    sweep.add_argument("--array-parallelism", type=int, default=64, help="slurm: array jobs running at once")
    sweep.add_argument("--no-wait", action="store_true", help="submit and return (run the same command later to aggregate)")
    sweep.add_argument("--collect", action="store_true", help="only aggregate the finished runs")
    sweep.add_argument("--against", metavar="SPEC", help="also tabulate each variant's final success less this one's "
                       "(one of --variants), paired by seed, with the final episodes' binomial error and the seed spread")
    sweep.add_argument("--data-dir", help="dataset cache (default: $TORCHRL_PQL_DATA or ~/.cache/torchrl_pql)")

    diagnose = commands.add_parser("diagnose", help="the flow's Jacobian norm over t, path straightness, noise sensitivity")
    diagnose.add_argument("run_dirs", nargs="+", help="run directories, compared side by side")
    diagnose.add_argument("--out", help="writes <out>.json, .md and .png (default: print only)")
    diagnose.add_argument("--batch", type=int, default=1024, help="dataset transitions measured")
    diagnose.add_argument("--best", action="store_true", help="the best-evaluated checkpoint instead of the newest")
    diagnose.add_argument("--data-dir", help="where the runs' datasets are (default: each run's own)")

    info = commands.add_parser("info", help="print a dataset's summary")
    info.add_argument("dataset", help="ogbench:<name>, minari:<id>, d4rl:<name> or an OGBench .npz path")
    info.add_argument("--data-dir", help="dataset cache (default: $TORCHRL_PQL_DATA or ~/.cache/torchrl_pql)")
    info.add_argument("--task", type=int, help="OGBench evaluation task 1-5 (default: the dataset's)")
    return parser


def _data_dir(value: str | None) -> pathlib.Path:
    from torchrl_pql.data import default_data_dir

    path = pathlib.Path(value).expanduser() if value else default_data_dir()
    if path.exists() and not path.is_dir():
        raise CLIError(f"data directory {path} is not a directory")
    return path


def cmd_train(args, overrides: list[str]) -> int:
    from omegaconf import OmegaConf

    from torchrl_pql.data.generate import dataset_filename, generate_dataset
    from torchrl_pql.report import plot_curves, summary_table
    from torchrl_pql.rundir import run_dir_for
    from torchrl_pql.runs import configure, load_data
    from torchrl_pql.trainer import train

    values = {path: getattr(args, path) for path, _ in leaves() if hasattr(args, path)}
    named = [o for o in overrides if o.partition("=")[0] == "data.dataset"]  # the dataset as an override, parsed
    spec = args.dataset or (OmegaConf.from_dotlist(named[-1:]).data.dataset if named else None)
    if not spec:  # the embedded default: its settings under the user's, then its data
        values = {**EMBEDDED_DEFAULT, **values}
    cfg = configure(spec or dataset_filename(EMBEDDED_ENV, EMBEDDED_EPISODES), overrides, values, preset=not args.no_preset)
    data_dir = _data_dir(cfg.data.data_dir)
    if not spec:  # absolute, as configure keeps a file's path: config.json reads from anywhere
        made = generate_dataset(EMBEDDED_ENV, data_dir / "ogbench", episodes=EMBEDDED_EPISODES, seed=0)
        cfg.data.dataset = str(made.expanduser().resolve())
    dataset = load_data(cfg, data_dir)
    print(dataset.summary(), flush=True)
    cfg.trainer.run_dir = run_dir_for(cfg, dataset.name, data_dir, resume=args.resume)
    print(f"run directory {cfg.trainer.run_dir}", flush=True)
    metrics = train(cfg, dataset, resume=args.resume)
    plot = plot_curves(metrics, pathlib.Path(cfg.trainer.run_dir) / "curves.png")
    print(summary_table(metrics))
    print(f"metrics  {pathlib.Path(cfg.trainer.run_dir) / 'metrics.json'}\nplot     {plot}")
    return 0


def cmd_eval(args) -> int:
    from torchrl_pql.runs import evaluate_run

    run_dir = pathlib.Path(args.run_dir)
    data_dir = _data_dir(args.data_dir) if args.data_dir else None
    if args.episodes < 0 or (args.episodes == 0 and args.video is None):
        raise ValueError(f"eval: --episodes must be >= 1 (or 0 with --video), got {args.episodes}")
    video_dir = None if args.video is None else pathlib.Path(args.video or run_dir / "videos")
    result = evaluate_run(run_dir, episodes=args.episodes, seed=args.seed, best=args.best, data_dir=data_dir,
                          progress=not args.no_progress, video_dir=video_dir, video_episodes=args.video_episodes,
                          video_size=args.video_size)
    print(json.dumps({"run": str(run_dir), **result}, indent=2))
    return 0


def cmd_generate(args) -> int:
    from torchrl_pql.data.generate import generate_dataset
    from torchrl_pql.data.ogbench import validation_path

    path = generate_dataset(args.env, _data_dir(args.data_dir) / "ogbench", episodes=args.episodes, seed=args.seed,
                            workers=args.workers, progress=not args.no_progress, overwrite=args.overwrite)
    print(f"train {path}\nval   {validation_path(path)}")
    return 0


def cmd_sweep(args, overrides: list[str]) -> int:
    from torchrl_pql import study
    from torchrl_pql.sweep import Sweep, make_runs, parse_grid, submit, threads_per_job, wait

    if args.against is not None and args.against not in args.variants:
        raise CLIError(f"--against {args.against}: not one of --variants ({' '.join(args.variants)})")
    if args.against is not None and not args.final_episodes:
        raise CLIError("--against pairs the final evaluations' success rates: it needs --final-episodes > 0")
    data_dir = _data_dir(args.data_dir)
    base = list(overrides)
    if not any(o.startswith("trainer.threads=") for o in base) and args.cluster != "debug":
        base.append(f"trainer.threads={threads_per_job(args.parallel) if args.cluster == 'local' else args.cpus_per_job or 2}")
    if args.data_dir:
        base.append(f"data.data_dir={data_dir}")
    sweep_dir = pathlib.Path(args.sweep_dir) if args.sweep_dir else data_dir / "sweeps" / "sweep"
    sweep = Sweep(sweep_dir, args.results_dir, base=tuple(base), final_episodes=args.final_episodes,
                  data_dir=str(data_dir) if args.data_dir else None)
    runs = make_runs(args.datasets, args.variants, args.seeds, parse_grid(args.grid))
    if not args.collect:
        jobs = submit(runs, sweep, cluster=args.cluster, parallel=args.parallel, partition=args.partition,
                      gpus_per_job=args.gpus_per_job, cpus_per_job=args.cpus_per_job, time_limit_min=args.time_limit,
                      array_parallelism=args.array_parallelism)
        finished = sum(1 for r in runs if sweep.result(r) is not None)
        stale = sum(1 for r in runs if sweep.stale(r))
        print(f"{len(runs)} runs: {finished} finished, {len(runs) - finished} submitted as {len(jobs)} {args.cluster} job(s)"
              + (f" ({stale} of them had a result of other settings, which they will replace)" if stale else "")
              + f" (logs in {sweep_dir / 'submitit'})", flush=True)
        if args.no_wait:
            return 0
        wait(jobs)  # raises with the job's traceback if a run failed; a signal stops the local runs, each with a checkpoint
    table = study.collect(sweep, runs)
    result = study.aggregate(table)
    if args.against is not None:
        result["paired"] = study.paired(table, args.against, args.final_episodes)
    paths = study.write(result, sweep_dir / "summary")
    print(study.to_markdown(result))
    print("\n".join(str(p) for p in paths))
    return 0


def cmd_diagnose(args) -> int:
    from torchrl_pql import diagnostics

    data_dir = _data_dir(args.data_dir) if args.data_dir else None
    results = [diagnostics.diagnose_run(run, batch=args.batch, best=args.best, data_dir=data_dir) for run in args.run_dirs]
    print(diagnostics.to_markdown(results) + diagnostics.LEGEND)
    if args.out:
        out = pathlib.Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".json").write_text(json.dumps(results, indent=2))
        out.with_suffix(".md").write_text(diagnostics.to_markdown(results) + diagnostics.LEGEND)
        print(diagnostics.plot(results, out.with_suffix(".png")))
    return 0


def cmd_info(args) -> int:
    from torchrl_pql.data import load_dataset

    print(load_dataset(args.dataset, data_dir=_data_dir(args.data_dir), task=args.task).summary())
    return 0


def _split_overrides(parser, args, extra: list[str]) -> list[str]:
    """``key=value`` tokens are config overrides; anything else left over is an error."""
    tokens = ([args.dataset] if getattr(args, "dataset", None) and args.command == "train" else []) + extra
    if args.command == "sweep":  # argparse reads key=value tokens after the datasets as datasets
        tokens += [t for t in args.datasets if "=" in t]
        args.datasets = [t for t in args.datasets if "=" not in t]
    overrides = [t for t in tokens if "=" in t and not t.startswith("-")]
    rest = [t for t in tokens if t not in overrides]
    if args.command == "train":
        positional = [t for t in rest if not t.startswith("-")]
        args.dataset = positional[0] if positional else None
        rest = [t for t in rest if t not in positional[:1]]
    if rest or (overrides and args.command not in ("train", "sweep")):
        parser.commands[args.command].error(f"unrecognized arguments: {' '.join(rest or overrides)}")
    return overrides


def _no_c_shim_notice(record) -> bool:
    return "missing a c-shim implementation" not in record.getMessage()


def quiet_third_party() -> None:
    """The command's output is its own: no third-party notice a user cannot act on (GLFW's missing DISPLAY, nothing
    here draws to a window; gymnasium's float64-bounds casts of OGBench's spaces; torchrl's nested TransformedEnv
    unwrapping by its collector, its SACTrainer "experimental" notice for the pinned 0.15 API, and its INFO lines;
    tensordict's note that ``lock_()`` in a compiled graph skips a check, at each compiled update's first call;
    inductor's note, as the graph scope compiles, that its C++ wrapper calls ``_sample_dirichlet`` (the Beta time
    sampler's draw) through its proxy executor, there being no C shim for it)."""
    import logging
    import warnings

    inductor_ir = logging.getLogger("torch._inductor.ir")
    if _no_c_shim_notice not in inductor_ir.filters:
        inductor_ir.addFilter(_no_c_shim_notice)

    warnings.filterwarnings("ignore", message=".*DISPLAY environment variable is missing")
    warnings.filterwarnings("ignore", message=".*Box (low|high)'s precision lowered by casting to float32")
    warnings.filterwarnings("ignore", message="Nested TransformedEnvs are automatically unwrapped")
    warnings.filterwarnings("ignore", message="SACTrainer is an experimental", category=UserWarning)
    warnings.filterwarnings("ignore", message=r"Using lock_\(\) inside a compiled graph", category=UserWarning)
    logging.getLogger("torchrl").setLevel(logging.WARNING)


def main(argv: list[str] | None = None) -> int:
    from torchrl_pql.extras import MissingExtra, extra_of, require

    parser = build_parser()
    args, extra = parser.parse_known_args(argv)  # --help and usage errors end here, before torch is imported
    try:
        require("train", f"torchrl-pql {args.command}")
        require("sweep" if args.command == "sweep" else "ogbench", f"torchrl-pql {args.command}")
        return _run(parser, args, extra)
    except MissingExtra as err:
        print(f"torchrl-pql: error: {err}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as err:  # a package that a dataset or option needs
        if err.name is None or (name := extra_of(err.name)) is None:
            raise
        print(f"torchrl-pql: error: {err.name} is not installed: pip install 'torchrl_pql[{name}]'", file=sys.stderr)
        return 2


def _run(parser, args, extra: list[str]) -> int:
    from torchrl_pql._compat import RenderError
    from torchrl_pql.checkpoints import CheckpointDamaged
    from torchrl_pql.data import DatasetError
    from torchrl_pql.process import flushed_denormals
    from torchrl_pql.rundir import RunDirBusy
    from torchrl_pql.signals import Interrupted
    from torchrl_pql.update import NonFiniteError

    quiet_third_party()
    overrides = _split_overrides(parser, args, extra)
    # before any parallel torch work, so every torch thread inherits it; main() from Python restores the caller's
    with flushed_denormals(args.command == "train" and getattr(args, "trainer.flush_denormal", True)):
        try:
            if args.command in ("train", "sweep"):
                return {"train": cmd_train, "sweep": cmd_sweep}[args.command](args, overrides)
            return {"eval": cmd_eval, "generate": cmd_generate, "info": cmd_info, "diagnose": cmd_diagnose}[args.command](args)
        except Interrupted as err:
            print(f"torchrl-pql: interrupted: {err}", file=sys.stderr)
            return 130
        except (CLIError, DatasetError, NonFiniteError, RunDirBusy, CheckpointDamaged, RenderError, ValueError, OSError) as err:
            print(f"torchrl-pql: error: {err}", file=sys.stderr)
            return 2


if __name__ == "__main__":
    sys.exit(main())
