"""``torchrl-pql``: train, evaluate and generate data from one command.

    torchrl-pql train                                   # the embedded default (2 CPU cores: ~13 min; 7 cached)
    torchrl-pql train ogbench:cube-single-play-singletask-task2-v0 --variant pql
    torchrl-pql train minari:D4RL/pen/human-v2 --steps 500000 --device cuda
    torchrl-pql eval RUN_DIR --episodes 50
    torchrl-pql generate cube-single --episodes 1000
    torchrl-pql info ogbench:cube-single-play-singletask-v0
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import pathlib
import re
import sys

from torchrl_pql.data.datasets import DatasetError, default_data_dir, load_dataset
from torchrl_pql.data.generate import DEFAULT_EPISODES, ENVS, generate_dataset
from torchrl_pql.loss import VARIANTS
from torchrl_pql.train import COMPILE_MODES
from torchrl_pql.presets import task_preset

# The embedded default: a real experiment sized for 2 CPU cores, 13 min on a fresh machine
# (README, "What the first command does"). The first 300 episodes of the official cube-single
# play procedure (4 min 15 s to generate with validation; later runs reuse the file) and 30k
# compiled steps reach 28% success (0% at 20k, 8% at 25k); the official 1000 episodes take
# 14.5 min to generate, for 24% at 30k and 40k.
QUICKSTART_ENV = "cube-single"
QUICKSTART_EPISODES = 300
QUICKSTART = {
    "hidden_sizes": (256, 256),
    "steps": 30_000,
    "eval_interval": 10_000,
    "eval_episodes": 25,
    "checkpoint_interval": 10_000,
    "log_interval": 500,
    "compile": True,
}

_HELP = {
    "variant": f"one of {', '.join(VARIANTS)}",
    "steps": "gradient steps",
    "optimizer": "adamw (the paper) or adam (FQL)",
    "hidden_sizes": "MLP widths of every network",
    "activation": "gelu (exact, default) or gelu_tanh (FQL's; slower on CPU)",
    "alpha": "distillation weight (FQL's per-task value by preset)",
    "jacobian_weight": "lambda of the Jacobian penalty",
    "num_probes": "Hutchinson probes (default 1; 2 for divergence)",
    "regularizer_time": "uniform (section 4.2) or shared (Algorithm 1)",
    "jacobian_per_coordinate": "penalty averaged over action coordinates like the flow loss (default; --no-... for the full norm)",
    "jacobian_batch_fraction": "share of the batch the penalty is estimated on (1 = all; <1 is faster)",
    "beta_alpha": "Beta(a, a) time sampling parameter",
    "task": "OGBench evaluation task 1-5 (default: the dataset's)",
    "logger": "csv, wandb (offline without a network), tensorboard or none",
    "run_dir": "where logs, checkpoints, metrics and plots go",
    "threads": "torch CPU threads",
    "compile": "torch.compile the loss (1.5x the steps/s at [256, 256] on CPU, no gain at [512]*4; on in the embedded default)",
    "compile_mode": "torch.compile mode with --compile (reduce-overhead: CUDA graphs on a GPU; unmeasured here)",
    "flush_denormal": "flush denormal floats to zero for the process, as XLA does (default; they slow CPU kernels)",
}


class CLIError(Exception):
    pass


_CHOICES = {
    "variant": sorted(VARIANTS),
    "optimizer": ["adam", "adamw"],
    "q_aggregation": ["mean", "min"],
    "estimator": ["hutchinson", "exact"],
    "probe": ["gaussian", "rademacher"],
    "regularizer_time": ["uniform", "shared"],
    "weighting": ["paper", "importance", "none"],
    "logger": ["csv", "wandb", "tensorboard", "none"],
    "compile_mode": list(COMPILE_MODES),
}
_OPTIONAL_INTS = ("num_probes", "task", "threads")


def _add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per TrainConfig field; unset flags stay absent so presets can fill them."""
    from torchrl_pql.train import TrainConfig

    for field in dataclasses.fields(TrainConfig):
        if field.name == "dataset":
            continue
        flag = "--" + field.name.replace("_", "-")
        kwargs = {"default": argparse.SUPPRESS, "dest": field.name, "help": _HELP.get(field.name)}
        default = field.default
        if isinstance(default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, **kwargs)
        elif field.name == "hidden_sizes":
            parser.add_argument(flag, type=int, nargs="+", **kwargs)
        elif isinstance(default, (int, float)) or field.name in _OPTIONAL_INTS:
            parser.add_argument(flag, type=float if isinstance(default, float) else int, **kwargs)
        else:
            parser.add_argument(flag, choices=_CHOICES.get(field.name), **kwargs)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="torchrl-pql", description="PQL for TorchRL: train, evaluate, generate data.")
    commands = parser.add_subparsers(dest="command", required=True)

    train = commands.add_parser("train", help="train a variant on an offline dataset")
    train.add_argument("dataset", nargs="?", help="ogbench:<name>, minari:<id> or an OGBench .npz path (default: embedded quick start)")
    train.add_argument("--data-dir", help="dataset cache (default $TORCHRL_PQL_DATA or ~/.cache/torchrl_pql)")
    train.add_argument("--resume", action="store_true", help="continue the newest matching run (or --run-dir)")
    train.add_argument("--no-preset", action="store_true", help="ignore the per-task presets")
    _add_config_arguments(train)

    evaluate = commands.add_parser("eval", help="evaluate a run's newest checkpoint")
    evaluate.add_argument("run_dir")
    evaluate.add_argument("--episodes", type=int, default=50)
    evaluate.add_argument("--seed", type=int, default=12345)
    evaluate.add_argument("--data-dir")

    generate = commands.add_parser("generate", help="regenerate an OGBench manipulation play dataset")
    generate.add_argument("env", choices=ENVS)
    generate.add_argument("--episodes", type=int, default=DEFAULT_EPISODES, help="training episodes (plus 10%% validation)")
    generate.add_argument("--seed", type=int, default=0)
    generate.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    generate.add_argument("--data-dir")
    generate.add_argument("--overwrite", action="store_true")
    generate.add_argument("--no-progress", action="store_true")

    info = commands.add_parser("info", help="print a dataset's summary")
    info.add_argument("dataset")
    info.add_argument("--data-dir")
    info.add_argument("--task", type=int)
    return parser


def _data_dir(args) -> pathlib.Path:
    path = pathlib.Path(args.data_dir).expanduser() if getattr(args, "data_dir", None) else default_data_dir()
    if path.exists() and not path.is_dir():
        raise CLIError(f"data directory {path} is not a directory")
    return path


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", name.split(":", 1)[-1]).strip("-")


def _resolve_run_dir(cfg, dataset_name: str, data_dir: pathlib.Path, resume: bool) -> str:
    if cfg.run_dir:
        return cfg.run_dir
    prefix = f"{_slug(dataset_name)}-{cfg.variant}-seed{cfg.seed}"
    runs = data_dir / "runs"
    if resume:
        previous = sorted(runs.glob(prefix + "-2*"))
        if previous:
            return str(previous[-1])
    return str(runs / f"{prefix}-{datetime.datetime.now():%Y%m%d-%H%M%S}")


def cmd_train(args) -> int:
    from torchrl_pql.train import TrainConfig, plot_curves, summary_table, train

    data_dir = _data_dir(args)
    explicit = {
        f.name: getattr(args, f.name)
        for f in dataclasses.fields(TrainConfig)
        if f.name != "dataset" and hasattr(args, f.name)
    }
    if "hidden_sizes" in explicit:
        explicit["hidden_sizes"] = tuple(explicit["hidden_sizes"])
    quickstart = args.dataset is None
    if quickstart:
        path = generate_dataset(QUICKSTART_ENV, data_dir / "ogbench", episodes=QUICKSTART_EPISODES, seed=0)
        dataset_spec = str(path)
    else:
        dataset_spec = args.dataset
    dataset = load_dataset(dataset_spec, data_dir=data_dir, task=explicit.get("task"))
    print(dataset.summary(), flush=True)
    values: dict = {}
    if not args.no_preset:
        values.update(task_preset(dataset.name))
    if quickstart:
        values.update(QUICKSTART)
    values.update(explicit)
    cfg = TrainConfig(dataset=dataset_spec, **values)
    cfg.run_dir = _resolve_run_dir(cfg, dataset.name, data_dir, args.resume)
    cfg.validate()
    print(f"run directory {cfg.run_dir}", flush=True)
    metrics = train(cfg, dataset, resume=args.resume)
    plot = plot_curves(metrics, pathlib.Path(cfg.run_dir) / "curves.png")
    print(summary_table(metrics))
    print(f"metrics  {pathlib.Path(cfg.run_dir) / 'metrics.json'}\nplot     {plot}")
    return 0


def cmd_eval(args) -> int:
    from torchrl_pql.evaluate import evaluate
    from torchrl_pql.train import TrainConfig, build_loss, load_latest_checkpoint

    run_dir = pathlib.Path(args.run_dir)
    if not (run_dir / "config.json").is_file():
        raise CLIError(f"{run_dir} is not a run directory (no config.json)")
    cfg = TrainConfig(**json.loads((run_dir / "config.json").read_text()))
    cfg.hidden_sizes = tuple(cfg.hidden_sizes)
    payload = load_latest_checkpoint(run_dir)
    if payload is None:
        raise CLIError(f"{run_dir} has no readable checkpoint")
    data_dir = _data_dir(args)
    dataset = load_dataset(cfg.dataset, data_dir=data_dir, task=cfg.task)
    loss = build_loss(cfg, dataset)
    loss.load_state_dict(payload["loss"])
    result = evaluate(loss.actor_network, dataset, episodes=args.episodes, seed=args.seed)
    print(json.dumps({"run": str(run_dir), "step": payload["step"], **result}, indent=2))
    return 0


def cmd_generate(args) -> int:
    path = generate_dataset(
        args.env,
        _data_dir(args) / "ogbench",
        episodes=args.episodes,
        seed=args.seed,
        workers=args.workers,
        progress=not args.no_progress,
        overwrite=args.overwrite,
    )
    print(f"train {path}\nval   {path.with_name(path.name.replace('.npz', '-val.npz'))}")
    return 0


def cmd_info(args) -> int:
    print(load_dataset(args.dataset, data_dir=_data_dir(args), task=args.task).summary())
    return 0


def main(argv: list[str] | None = None) -> int:
    from torchrl_pql.train import Interrupted, NonFiniteError

    args = build_parser().parse_args(argv)
    if args.command == "train" and getattr(args, "flush_denormal", True):
        from torchrl_pql.train import flush_denormals

        flush_denormals()  # before any parallel torch work, so every torch thread inherits it
    command = {"train": cmd_train, "eval": cmd_eval, "generate": cmd_generate, "info": cmd_info}[args.command]
    try:
        return command(args)
    except Interrupted as err:
        print(f"torchrl-pql: interrupted: {err}", file=sys.stderr)
        return 130
    except (CLIError, DatasetError, NonFiniteError, ValueError, OSError) as err:
        print(f"torchrl-pql: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
