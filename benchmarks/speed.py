"""Update-step speed of PQL's settings against torchrl's FQLLoss, side by side.

One full update = loss forward, backward, optimizer step and target update.
Contenders are timed in alternation (round-robin, a few steps each) so that
they share the machine's state; the figure quoted is the median over rounds.

    python benchmarks/speed.py                       # the default grid (about 4 min on 2 cores)
    python benchmarks/speed.py --profile quick       # cube-single shapes only
    python benchmarks/speed.py --compile             # also torch.compile'd losses
    python benchmarks/speed.py --device cuda         # on a GPU
    python benchmarks/speed.py --device cuda --compile --compile-mode reduce-overhead   # + CUDA graphs
    python benchmarks/speed.py --jax                 # also FQL in JAX (benchmarks/jax_fql.py)

Writes ``benchmarks/results/speed-<profile>.json`` and ``.md``.
"""
from __future__ import annotations

import argparse
import datetime
import json
import pathlib
import shlex
import statistics
import sys
import time

import tensordict
import torch
import torchrl
from tensordict import TensorDict
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry
from torchrl.objectives import FQLLoss, SoftUpdate

from torchrl_pql import BetaTimeSampler, JacobianRegularizer, PQLLoss, make_pql_networks
from torchrl_pql.config import COMPILE_MODES
from torchrl_pql.study import hardware
from torchrl_pql.trainer import flush_denormals

SHAPES = {"cube-single": (28, 5), "ant": (29, 8), "adroit": (46, 30), "humanoid": (69, 21)}
SIZES = {"paper": (512, 512, 512, 512), "cpu": (256, 256)}
SETTINGS = {
    "fql (torchrl FQLLoss)": None,
    "pql no regularizer": dict(jacobian_regularizer=None),
    "pql hutchinson 1 uniform (default)": dict(),
    "pql hutchinson 1 shared": dict(jacobian_regularizer=JacobianRegularizer(time="shared")),
    "pql hutchinson 1, 1/4 of the batch": dict(jacobian_regularizer=JacobianRegularizer(batch_fraction=0.25)),
    "pql hutchinson 2": dict(jacobian_regularizer=JacobianRegularizer(num_probes=2)),
    "pql hutchinson 4": dict(jacobian_regularizer=JacobianRegularizer(num_probes=4)),
    "pql exact": dict(jacobian_regularizer=JacobianRegularizer(estimator="exact")),
    "pql divergence (2 probes)": dict(jacobian_regularizer=JacobianRegularizer(penalty="divergence", num_probes=2)),
    # FQL's own activation (flax's tanh GELU) instead of the exact GELU our networks use.
    "fql (torchrl FQLLoss), tanh GELU": dict(loss="fql", activation="gelu_tanh"),
    "pql default, tanh GELU": dict(activation="gelu_tanh"),
}
COMPILE_SETTINGS = ["fql (torchrl FQLLoss)", "pql hutchinson 1 uniform (default)", "pql hutchinson 1 shared"]
QUICK_SETTINGS = [*COMPILE_SETTINGS, "pql hutchinson 1, 1/4 of the batch", "fql (torchrl FQLLoss), tanh GELU", "pql default, tanh GELU"]
PROFILES = {
    # (size, shape, batch, settings)
    "quick": [("cpu", "cube-single", 256, QUICK_SETTINGS), ("paper", "cube-single", 256, QUICK_SETTINGS)],
    "default": [
        ("paper", "cube-single", 256, None),
        ("cpu", "cube-single", 256, None),
        *[("paper", shape, 256, ["fql (torchrl FQLLoss)", "pql hutchinson 1 uniform (default)", "pql hutchinson 1 shared", "pql exact"]) for shape in ("ant", "adroit", "humanoid")],
        *[("paper", "cube-single", batch, ["fql (torchrl FQLLoss)", "pql hutchinson 1 uniform (default)", "pql hutchinson 1 shared"]) for batch in (64, 1024)],
    ],
}


def make_batch(batch, obs, act, device):
    return TensorDict(
        {
            "observation": torch.randn(batch, obs),
            "action": torch.rand(batch, act) * 2 - 1,
            "next": {
                "observation": torch.randn(batch, obs),
                "reward": torch.randn(batch, 1),
                "done": torch.zeros(batch, 1, dtype=torch.bool),
                "terminated": torch.zeros(batch, 1, dtype=torch.bool),
            },
        },
        [batch],
        device=device,
    )


class Contender:
    def __init__(self, name, setting, hidden, obs, act, device, compile_loss, compile_mode="default"):
        torch.manual_seed(0)
        setting = {"loss": "fql"} if setting is None else dict(setting)
        fql = setting.pop("loss", None) == "fql"
        nets = make_pql_networks(obs, act, hidden_sizes=hidden, activation=setting.pop("activation", "gelu"), device=device)
        if fql:
            self.loss = FQLLoss(*nets, alpha=300.0)
        else:
            self.loss = PQLLoss(*nets, alpha=300.0, time_sampler=BetaTimeSampler(3.0), **setting)
        self.loss.make_value_estimator(gamma=0.99)
        self.name = name
        # The fused kernel, as the training loop uses (torchrl_pql.trainer.build_optimizer).
        self.optim = torch.optim.Adam(self.loss.parameters(), 3e-4, fused=True)
        self.updater = SoftUpdate(self.loss, tau=0.005)
        self.forward = torch.compile(self.loss, mode=compile_mode) if compile_loss else self.loss

    def step(self, batch):
        out = self.forward(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        self.optim.zero_grad(set_to_none=True)
        total.backward()
        self.optim.step()
        self.updater.step()

    def flops(self, batch):
        with FlopCount() as counter:
            self.step(batch)
        return counter.total


JAX_FQL = "jax fql (jax_fql.py, XLA jit)"


class JaxContender:
    """FQL's update in JAX (benchmarks/jax_fql.py), the stand-in for the reference JAX FQL.

    Its FLOP figure is XLA's own count (all ops), not the matmul count used for the others.
    """

    def __init__(self, hidden, obs, act, batch_size):
        import jax

        from jax_fql import compile_fql

        self.name, self._jax = JAX_FQL, jax
        self.update, self.state, self.batch, self.gflop, _ = compile_fql(hidden, obs, act, batch_size)

    def step(self, batch):
        self.state, info = self.update(self.state, self.batch)
        self._jax.block_until_ready(self.state)

    def flops(self, batch):
        return self.gflop


class FlopCount(TorchDispatchMode):
    """Counts matmul/conv FLOPs with torch's own formulas (``torch.utils.flop_counter``).

    FlopCounterMode itself cannot be used: its module tracker tests TensorDictParams
    for truth, which tensordict forbids.
    """

    total = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        formula = flop_registry.get(func._overloadpacket)
        if formula is not None:
            self.total += formula(*args, **kwargs, out_val=out)
        return out


def matmul_gflops(device, n=2048, reps=10):
    a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)
    for _ in range(2):
        a @ b
    sync(device)
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        a @ b
        sync(device)
        times.append(time.perf_counter() - start)
    return 2 * n**3 / statistics.median(times) / 1e9


def sync(device):
    if str(device).startswith("cuda"):
        torch.cuda.synchronize()


def run_case(size, shape, batch_size, names, args):
    obs, act = SHAPES[shape]
    names = names or (COMPILE_SETTINGS if args.compile else list(SETTINGS))
    contenders = [Contender(n, SETTINGS[n], SIZES[size], obs, act, args.device, args.compile, args.compile_mode) for n in names]
    if args.jax:
        contenders.append(JaxContender(SIZES[size], obs, act, batch_size))
        names = [*names, JAX_FQL]
    batch = make_batch(batch_size, obs, act, args.device)
    for c in contenders:  # warm-up (and compilation)
        for _ in range(args.warmup):
            c.step(batch)
    sync(args.device)
    per_round = {c.name: [] for c in contenders}
    for _ in range(args.rounds):
        for c in contenders:
            start = time.perf_counter()
            for _ in range(args.steps):
                c.step(batch)
            sync(args.device)
            per_round[c.name].append((time.perf_counter() - start) / args.steps)
    flops = {c.name: c.flops(batch) for c in contenders if args.device == "cpu" and (not args.compile or c.name == JAX_FQL)}
    base = statistics.median(per_round[names[0]])
    rows = []
    for name in names:
        ms = statistics.median(per_round[name])
        rows.append(
            {
                "size": size, "shape": shape, "obs": obs, "act": act, "batch": batch_size, "setting": name,
                "ms_per_step": 1000 * ms, "steps_per_s": 1 / ms, "ratio_to_fql": ms / base,
                "gflop_per_step": flops.get(name, float("nan")) / 1e9,
                "rounds_ms": [1000 * t for t in per_round[name]],
            }
        )
    return rows


def to_markdown(result):
    lines = [
        f"# Update-step speed ({result['profile']})",
        "",
        f"- machine: {result['machine']}",
        f"- versions: torch {result['torch']}, torchrl {result['torchrl']}, tensordict {result['tensordict']}",
        f"- command: `{result['command']}`",
        f"- {result['rounds']} alternating rounds of {result['steps']} steps; medians; "
        f"compile {'on' if result['compile'] else 'off'}; device {result['device']}; threads {result['threads']}; "
        f"denormals flushed on {result.get('flush_denormal', 0):.0%} of the threads' work",
        f"- large float32 matmul: {result['matmul_gflops']:.0f} GFLOP/s",
        "- every torch contender: Adam (fused kernel), SoftUpdate(tau=0.005), batch from memory",
        "",
        "| size | obs/act | batch | setting | ms/step | steps/s | x FQLLoss | GFLOP/step | % of matmul peak |",
        "|---|---|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        frac = r["gflop_per_step"] * r["steps_per_s"] / result["matmul_gflops"] * 100
        lines.append(
            f"| {r['size']} | {r['obs']}/{r['act']} | {r['batch']} | {r['setting']} | {r['ms_per_step']:.1f} | "
            f"{r['steps_per_s']:.1f} | {r['ratio_to_fql']:.2f} | {r['gflop_per_step']:.2f} | {frac:.0f} |"
        )
    return "\n".join(lines) + "\n"


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--profile", choices=sorted(PROFILES), default="default")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--compile", action="store_true")
    parser.add_argument(
        "--compile-mode", default="default", choices=COMPILE_MODES,
        help="torch.compile mode (reduce-overhead: CUDA graphs on a GPU)",
    )
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--jax", action="store_true", help="also time FQL in JAX (needs jax; CPU only)")
    parser.add_argument(
        "--flush-denormal", action=argparse.BooleanOptionalAction, default=True,
        help="flush denormal floats to zero, as training does (trainer.flush_denormal) and XLA does",
    )
    parser.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results"))
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    flushed = flush_denormals() if args.flush_denormal else 0.0  # before any parallel work
    if args.jax:
        if args.device != "cpu":
            parser.error("--jax times JAX on the CPU only; drop --device or --jax")
        sys.path.insert(0, str(pathlib.Path(__file__).parent))
    rows = []
    for size, shape, batch, names in PROFILES[args.profile]:
        case = run_case(size, shape, batch, names, args)
        rows += case
        for r in case:
            print(f"{size:>5} {shape:>11} b{batch:<5} {r['setting']:<36} {r['ms_per_step']:8.1f} ms  {r['steps_per_s']:6.1f}/s  x{r['ratio_to_fql']:.2f}", flush=True)
    result = {
        "profile": args.profile + ("-compile" if args.compile else "") + ("-jax" if args.jax else "") + ("" if args.device == "cpu" else f"-{args.device}"),
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "machine": f"{hardware(args.device)}, {torch.get_num_threads()} threads",  # by its properties, never its name
        "torch": torch.__version__, "torchrl": torchrl.__version__, "tensordict": tensordict.__version__,
        "command": shlex.join(["python", "benchmarks/speed.py", *sys.argv[1:]]),
        "rounds": args.rounds, "steps": args.steps, "compile": args.compile, "device": args.device,
        "threads": torch.get_num_threads(), "flush_denormal": flushed, "matmul_gflops": matmul_gflops(args.device), "rows": rows,
    }
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"speed-{result['profile']}"
    (out / f"{stem}.json").write_text(json.dumps(result, indent=2))
    (out / f"{stem}.md").write_text(to_markdown(result))
    print(f"wrote {out / stem}.json and .md")


if __name__ == "__main__":
    main()
