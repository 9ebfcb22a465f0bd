"""``torchrl-pql``: train, evaluate and generate data from one command.

    torchrl-pql train                                   # the embedded default
    torchrl-pql train ogbench:cube-single-play-singletask-task2-v0 --variant pql
    torchrl-pql train DATASET loss.jacobian_regularizer.weight=0.01 trainer.steps=50000
    torchrl-pql train minari:D4RL/pen/human-v2 --steps 500000 --device cuda
    torchrl-pql eval RUN_DIR --episodes 50
    torchrl-pql generate cube-single --episodes 1000
    torchrl-pql info ogbench:cube-single-play-singletask-v0

The ``train`` flags are generated from ``torchrl_pql.config``: one ``--flag`` per
field (its help and choices come from the field), and any field by its dotted
path as a Hydra-style ``key=value`` override.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import pathlib
import re
import sys

from torchrl_pql.config import PQLConfig, apply, from_dict, leaves
from torchrl_pql.data.datasets import DatasetError, default_data_dir, load_dataset
from torchrl_pql.data.generate import DEFAULT_EPISODES, ENVS, generate_dataset
from torchrl_pql.presets import EMBEDDED_DEFAULT, EMBEDDED_ENV, EMBEDDED_EPISODES, task_preset


class CLIError(Exception):
    pass


def _flag_type(f):
    kind = str(f.type)
    for name, cls in (("int", int), ("float", float), ("str", str)):
        if name in kind:
            return cls
    return type(f.default)


def _add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per config field; unset flags stay absent so presets can fill them."""
    seen = set()
    for path, f in leaves():
        if path == "data.dataset":
            continue  # the positional argument
        flags = ["--" + (f.metadata["flag"] or f.name.replace("_", "-"))]
        flags += ["--" + alias for alias in f.metadata["aliases"]]
        assert not seen & set(flags), f"duplicate flag for {path}: {flags}"
        seen.update(flags)
        kwargs = {"default": argparse.SUPPRESS, "dest": path, "help": f"{f.metadata['help']} [{path}]"}
        if isinstance(f.default, bool):
            parser.add_argument(*flags, action=argparse.BooleanOptionalAction, **kwargs)
        elif f.default_factory is not dataclasses.MISSING:  # a list: hidden_sizes
            parser.add_argument(*flags, type=int, nargs="+", **kwargs)
        else:
            parser.add_argument(*flags, type=_flag_type(f), choices=f.metadata["choices"], **kwargs)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="torchrl-pql", description="PQL for TorchRL: train, evaluate, generate data.")
    commands = parser.add_subparsers(dest="command", required=True)

    train = commands.add_parser("train", help="train a variant on an offline dataset")
    train.add_argument("dataset", nargs="?", help="ogbench:<name>, minari:<id> or an OGBench .npz path (default: the embedded default); "
                       "then any key=value overrides of the config")
    train.add_argument("--resume", action="store_true", help="continue the newest matching run (or --run-dir)")
    train.add_argument("--no-preset", action="store_true", help="ignore the per-task presets")
    _add_config_arguments(train)

    evaluate = commands.add_parser("eval", help="evaluate a run's newest (or best) checkpoint")
    evaluate.add_argument("run_dir")
    evaluate.add_argument("--episodes", type=int, default=50)
    evaluate.add_argument("--seed", type=int, default=12345)
    evaluate.add_argument("--best", action="store_true", help="the checkpoint with the best evaluation instead of the newest")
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


def _data_dir(value: str | None) -> pathlib.Path:
    path = pathlib.Path(value).expanduser() if value else default_data_dir()
    if path.exists() and not path.is_dir():
        raise CLIError(f"data directory {path} is not a directory")
    return path


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", name.split(":", 1)[-1]).strip("-")


def _resolve_run_dir(cfg: PQLConfig, dataset_name: str, data_dir: pathlib.Path, resume: bool) -> str:
    if cfg.trainer.run_dir:
        return cfg.trainer.run_dir
    prefix = f"{_slug(dataset_name)}-{cfg.loss.variant}-seed{cfg.trainer.seed}"
    runs = data_dir / "runs"
    if resume:
        previous = sorted(runs.glob(prefix + "-2*"))
        if previous:
            return str(previous[-1])
    return str(runs / f"{prefix}-{datetime.datetime.now():%Y%m%d-%H%M%S}")


def cmd_train(args, overrides: list[str]) -> int:
    from torchrl_pql.report import plot_curves, summary_table
    from torchrl_pql.trainer import train

    explicit = {path: getattr(args, path) for path, _ in leaves() if hasattr(args, path)}
    requested = apply(apply(PQLConfig(), explicit), overrides)  # what the user asked for, before presets
    data_dir = _data_dir(requested.data.data_dir)
    spec = args.dataset or requested.data.dataset
    embedded = spec is None
    if embedded:
        spec = str(generate_dataset(EMBEDDED_ENV, data_dir / "ogbench", episodes=EMBEDDED_EPISODES, seed=0))
    dataset = load_dataset(spec, data_dir=data_dir, task=requested.data.task)
    print(dataset.summary(), flush=True)
    values: dict = {} if args.no_preset else dict(task_preset(dataset.name))
    if embedded:
        values.update(EMBEDDED_DEFAULT)
    values.update(explicit)
    values["data.dataset"] = spec
    cfg = apply(apply(PQLConfig(), values), overrides)
    cfg.trainer.run_dir = _resolve_run_dir(cfg, dataset.name, data_dir, args.resume)
    print(f"run directory {cfg.trainer.run_dir}", flush=True)
    metrics = train(cfg, dataset, resume=args.resume)
    plot = plot_curves(metrics, pathlib.Path(cfg.trainer.run_dir) / "curves.png")
    print(summary_table(metrics))
    print(f"metrics  {pathlib.Path(cfg.trainer.run_dir) / 'metrics.json'}\nplot     {plot}")
    return 0


def cmd_eval(args) -> int:
    from torchrl.checkpoint import Checkpoint

    from torchrl_pql.evaluate import evaluate
    from torchrl_pql.trainer import BestCheckpointRotation, CHECKPOINTS, build_loss, restore_latest

    run_dir = pathlib.Path(args.run_dir)
    if not (run_dir / "config.json").is_file():
        raise CLIError(f"{run_dir} is not a run directory (no config.json)")
    cfg = from_dict(json.loads((run_dir / "config.json").read_text()))
    dataset = load_dataset(cfg.data.dataset, data_dir=_data_dir(args.data_dir or cfg.data.data_dir), task=cfg.data.task)
    loss = build_loss(cfg, dataset)
    rotation = BestCheckpointRotation(run_dir / CHECKPOINTS, keep_last=cfg.trainer.keep_last, keep_best=("eval_score", "max"))
    checkpoint = Checkpoint(loss_module=loss)
    if args.best:
        path = rotation.best()
        if path is None:
            raise CLIError(f"{run_dir} has no evaluated checkpoint (--best needs one)")
        checkpoint.load(path, components=["loss_module"])
    else:
        path = restore_latest(checkpoint, rotation, log=lambda m: print(m, file=sys.stderr))
    if path is None:
        raise CLIError(f"{run_dir} has no readable checkpoint")
    result = evaluate(loss.actor_network, dataset, episodes=args.episodes, seed=args.seed)
    step = Checkpoint.manifest(path)["metadata"]["step"]
    print(json.dumps({"run": str(run_dir), "checkpoint": path.name, "step": step, **result}, indent=2))
    return 0


def cmd_generate(args) -> int:
    path = generate_dataset(
        args.env,
        _data_dir(args.data_dir) / "ogbench",
        episodes=args.episodes,
        seed=args.seed,
        workers=args.workers,
        progress=not args.no_progress,
        overwrite=args.overwrite,
    )
    print(f"train {path}\nval   {path.with_name(path.name.replace('.npz', '-val.npz'))}")
    return 0


def cmd_info(args) -> int:
    print(load_dataset(args.dataset, data_dir=_data_dir(args.data_dir), task=args.task).summary())
    return 0


def _split_overrides(parser, args, extra: list[str]) -> list[str]:
    """``key=value`` tokens are config overrides; anything else left over is an error."""
    tokens = ([args.dataset] if getattr(args, "dataset", None) and args.command == "train" else []) + extra
    overrides = [t for t in tokens if "=" in t and not t.startswith("-")]
    rest = [t for t in tokens if t not in overrides]
    if args.command == "train":
        positional = [t for t in rest if not t.startswith("-")]
        args.dataset = positional[0] if positional else None
        rest = [t for t in rest if t not in positional[:1]]
    if rest or (overrides and args.command != "train"):
        parser.error(f"unrecognized arguments: {' '.join(rest or overrides)}")
    return overrides


def main(argv: list[str] | None = None) -> int:
    from torchrl_pql.trainer import Interrupted, NonFiniteError

    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    overrides = _split_overrides(parser, args, extra)
    if args.command == "train" and getattr(args, "trainer.flush_denormal", True):
        from torchrl_pql.trainer import flush_denormals

        flush_denormals()  # before any parallel torch work, so every torch thread inherits it
    try:
        if args.command == "train":
            return cmd_train(args, overrides)
        return {"eval": cmd_eval, "generate": cmd_generate, "info": cmd_info}[args.command](args)
    except Interrupted as err:
        print(f"torchrl-pql: interrupted: {err}", file=sys.stderr)
        return 130
    except (CLIError, DatasetError, NonFiniteError, ValueError, OSError) as err:
        print(f"torchrl-pql: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
