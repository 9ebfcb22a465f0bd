"""How ``make_update(scope="graph")`` compiles its traced graph, side by side in one process.

The same traced graph (the loss, its ``torch.func`` gradient, the norm and the finite checks; ``make_fx``), compiled
each way by replacing ``_OneGraph._compile``:

- ``torch.compile``: dynamo re-traces the graph module, a frame and a guard set per call (the first release of the scope);
- ``inductor``: ``torch._inductor.compile`` on the traced graph, its Python wrapper (a reused ``erf`` stored once,
  as below);
- ``inductor-cpp``: the same with inductor's C++ wrapper, which calls the kernels and GEMMs from C++, and a reused
  ``erf`` stored once (``_compat.erf_realized_on_reuse``): what the scope does on a CPU;
- ``erf-recomputed``: ``inductor-cpp`` with inductor's own choice, the exact GELU's ``erf`` recomputed in each kernel
  that reads it;
- ``softupdate-step``: ``inductor-cpp`` with the target update as ``SoftUpdate.step`` itself, instead of the one foreach
  lerp it runs over lists made once (``_compat.soft_update``, what the scope does).

PQL's default loss at obs/act 28/5, fused Adam, ``SoftUpdate``; one thread, the variants' rounds alternating in one
process, medians of the per-round ratios to the first variant. Inductor's FX graph cache is off here, so that every
variant compiles cold.

    python benchmarks/graph_compile.py --size 64            # [64, 64], batch 64
    python benchmarks/graph_compile.py --size 64 --variants inductor-cpp softupdate-step
    python benchmarks/graph_compile.py --size 256 --variants inductor-cpp erf-recomputed --rounds 15
    python benchmarks/graph_compile.py --size 256 --rounds 9
"""
from __future__ import annotations

import argparse
import contextlib
import statistics
import time

import torch
import torch._inductor.config
from speed import Contender, make_batch

import torchrl_pql._compat as compat
from torchrl_pql.update import _OneGraph

VARIANTS = ("torch.compile", "inductor", "inductor-cpp", "erf-recomputed", "softupdate-step")


def compiler(variant: str):
    def compile_(self, traced, example):
        import torch._inductor

        if variant == "torch.compile":
            return torch.compile(traced, mode=self.mode)
        with contextlib.nullcontext() if variant == "erf-recomputed" else compat.erf_realized_on_reuse():
            return torch._inductor.compile(traced, example, options={"cpp_wrapper": variant != "inductor"})
    return compile_


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, choices=(64, 256), default=64, help="hidden width; the batch is the same")
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--steps", type=int, default=None, help="per round (default 20 at 64, 4 at 256)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch._inductor.config.fx_graph_cache = False
    steps = args.steps or (20 if args.size == 64 else 4)
    original, soft_update, contenders = _OneGraph._compile, compat.soft_update, {}
    try:
        for variant in args.variants:
            _OneGraph._compile = compiler(variant)
            compat.soft_update = (lambda updater: updater.step) if variant == "softupdate-step" else soft_update
            contender = Contender(variant, {"scope": "graph"}, (args.size, args.size), 28, 5, "cpu", True)
            batch = make_batch(args.size, 28, 5, "cpu")
            start = time.perf_counter()
            for _ in range(3):  # the compile, and the optimizer's state
                contender.step(batch)
            print(f"{variant}: compiled and warm in {time.perf_counter() - start:.1f} s", flush=True)
            contenders[variant] = (contender, batch)
    finally:
        _OneGraph._compile, compat.soft_update = original, soft_update
    speeds = {variant: [] for variant in contenders}
    for _ in range(args.rounds):
        for variant, (contender, batch) in contenders.items():
            start = time.perf_counter()
            for _ in range(steps):
                contender.step(batch)
            speeds[variant].append(steps / (time.perf_counter() - start))
    first = args.variants[0]
    for variant, rounds in speeds.items():
        ratio = statistics.median(a / b for a, b in zip(rounds, speeds[first]))
        print(f"[{args.size}, {args.size}] batch {args.size}, 1 thread, {variant}: {statistics.median(rounds):.1f} steps/s "
              f"(median of {args.rounds} rounds), {ratio:.2f}x {first} (median of the per-round ratios)")


if __name__ == "__main__":
    main()
