"""What torchrl's trainer (PQLTrainer, with PQL's hooks) costs over a bare update loop.

The bare loop samples the trainer's replay buffer and calls the same ``make_update``
(loss, backward, fused Adam(W), Polyak update, the device-side finite check) that the
trainer's ``UpdateStepper`` calls. Both run in alternating rounds in one process; the
table gives median steps/s and the ratio.

    python benchmarks/trainer_overhead.py                        # embedded default's networks, compiled
    python benchmarks/trainer_overhead.py --hidden-sizes 512 512 512 512 --no-compile --steps 100
"""
from __future__ import annotations

import argparse
import pathlib
import statistics
import sys
import tempfile
import time

import torch
from torchrl.objectives import SoftUpdate

sys.path.insert(0, str(pathlib.Path(__file__).parent.parent / "tests"))
from helpers import synthetic_dataset  # noqa: E402

from torchrl_pql.config import PQLConfig, apply  # noqa: E402
from torchrl_pql.online import make_replay_buffer  # noqa: E402
from torchrl_pql.process import flush_denormals  # noqa: E402
from torchrl_pql.trainer import build_loss, build_optimizer, make_trainer  # noqa: E402
from torchrl_pql.update import make_update  # noqa: E402


def bare_loop(cfg, data, steps):
    loss = build_loss(cfg, data)
    optimizer = build_optimizer(cfg, loss)
    update = make_update(loss, optimizer, SoftUpdate(loss, tau=cfg.trainer.tau), compile=cfg.trainer.compile)
    buffer = make_replay_buffer(data, online_capacity=0, balanced=False)
    start = None
    for step in range(steps + 5):
        if step == 5:  # after compilation and warm-up
            start = time.perf_counter()
        update(buffer.sample(cfg.data.batch_size))
    update.check()
    return steps / (time.perf_counter() - start)


def trainer_path(cfg, data, steps):
    with tempfile.TemporaryDirectory() as run_dir:
        cfg = apply(cfg, {"trainer.run_dir": run_dir, "trainer.steps": steps + 5})
        trainer = make_trainer(cfg, data, log=lambda m: None)
        times = {}
        trainer.register_op("post_optim", lambda: times.setdefault(trainer.completed_steps, time.perf_counter()))
        trainer.train()
    return steps / (times[steps + 5] - times[5])


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--hidden-sizes", type=int, nargs="+", default=[256, 256])
    parser.add_argument("--compile", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--obs", type=int, default=28)
    parser.add_argument("--act", type=int, default=5)
    args = parser.parse_args()
    flush_denormals()
    torch.manual_seed(0)
    data = synthetic_dataset(n=10_000, obs=args.obs, act=args.act)
    cfg = apply(PQLConfig(), {
        "networks.hidden_sizes": args.hidden_sizes, "trainer.compile": args.compile, "eval.episodes": 0,
        "logger.backend": "none", "logger.progress": False, "logger.interval": 10**9,
        "trainer.checkpoint_interval": 10**9,
    })
    results = {"bare loop (sample + make_update)": [], "PQLTrainer + hooks": []}
    for _ in range(args.rounds):
        results["bare loop (sample + make_update)"].append(bare_loop(cfg, data, args.steps))
        results["PQLTrainer + hooks"].append(trainer_path(cfg, data, args.steps))
    bare, ours = (statistics.median(v) for v in results.values())
    print(f"networks {args.hidden_sizes}, compile {args.compile}, batch 256, obs {args.obs}, action {args.act}, "
          f"{args.steps} steps x {args.rounds} alternating rounds, {torch.get_num_threads()} threads")
    print("| path | steps/s per round | median |\n|---|---|---:|")
    for name, values in results.items():
        print(f"| {name} | {', '.join(f'{v:.1f}' for v in values)} | {statistics.median(values):.1f} |")
    print(f"\nratio (trainer / bare): {ours / bare:.3f}")


if __name__ == "__main__":
    main()
