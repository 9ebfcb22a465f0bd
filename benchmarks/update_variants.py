"""Candidate ways to cut torch's per-op cost in the compiled update, each against ``make_update`` as it is.

Each variant runs in a process of its own (dynamo caches compiled code per code object, so two updates in one process
pay each other's guard checks), pinned to one core; the processes alternate, ``--repeats`` times, and each reports
the median of 7 rounds. PQL's default loss at obs/act 28/5 (cube-single):

- ``base``: ``make_update(loss, optim, target)``, compiled whole (8 dynamo frames per update);
- ``split``: the same steps in 3 frames: ``zero_grad`` and the fused Adam step eager, the loss to the finite checks
  compiled (dynamo splits it once, at the backward), the target update and the guard's record compiled;
- ``split-tensors``: ``split`` with the batch passed as its leaf tensors (guards on tensors, not on a TensorDict);
- ``cpp-wrapper``: inductor's C++ wrapper (``cpp_wrapper=True``) instead of its Python one;
- ``ln-fallback``: LayerNorm and its backward as aten's kernels instead of inductor's decomposition (fused into the
  neighbouring GELU and matmul-epilogue kernels).

    python benchmarks/update_variants.py --size 64 --variants base split split-tensors cpp-wrapper
    python benchmarks/update_variants.py --size 256 --variants base ln-fallback
    python benchmarks/update_variants.py --size 64 --variants base split --in-process

``--in-process`` builds the variants in one process instead (pinned to one core) and alternates their rounds there, so
the process-to-process spread drops out; only for variants whose compiled frames are different code objects (not both
splits, which share theirs, and not ``ln-fallback``, which changes inductor for every variant). ``cpp-wrapper`` compiles
its own copy of ``_update``'s code; the frames inside ``optimizer.step`` are shared code, so there the variant compiled
last is checked first.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import subprocess
import sys
import time

HERE = pathlib.Path(__file__).parent
VARIANTS = ("base", "split", "split-tensors", "cpp-wrapper", "ln-fallback")


def build(variant, size):
    import torch
    from speed import Contender, make_batch
    from tensordict import TensorDict

    from torchrl_pql.update import Update

    class Split(Update):
        """``make_update``'s steps in three frames; the same kernels, in the same order."""

        def __init__(self, loss, optimizer, target_updater, batch, tensors):
            super().__init__(loss, optimizer, target_updater, compile=False, mode="default", cudagraphs=False,
                             cudagraph_warmup=0, scope="update")
            self.tensors, self.in_keys, self.batch_size = tensors, list(batch.keys(True, True)), batch.batch_size
            self._before, self._after = torch.compile(self._before_step), torch.compile(self._after_step)

        def __call__(self, batch):
            self.optimizer.zero_grad(set_to_none=True)
            values, norm, finite, new_bad = self._before(*([batch.get(k) for k in self.in_keys] if self.tensors else [batch]))
            self.optimizer.step()  # found_inf set by _before
            self._after(values, norm, finite, new_bad)
            out = TensorDict(dict(zip(self.out_names, values)), [])
            out.set("grad_norm", norm)
            return out

        def _before_step(self, *args):
            batch = TensorDict(dict(zip(self.in_keys, args)), batch_size=self.batch_size) if self.tensors else args[0]
            losses = self._forward(batch)
            self.out_names = list(losses.keys())
            values = [losses.get(k).detach() for k in self.out_names]
            terms = [losses.get(key) for key in self.keys]
            sum(term.sum() for term in terms).backward()
            norm = torch.nn.utils.get_total_norm([p.grad for g in self.optimizer.param_groups for p in g["params"] if p.grad is not None])
            finite = torch.stack([*(torch.isfinite(term).all() for term in terms), torch.isfinite(norm)])
            new_bad = ~finite.all()
            self.optimizer.found_inf.copy_((new_bad | (self.first_bad_step != 0)).float())
            return values, norm.detach(), finite, new_bad

        def _after_step(self, values, norm, finite, new_bad):
            self.target_updater.step()
            self.step.add_(1)
            first = new_bad & (self.first_bad_step == 0)
            self.first_bad_step.copy_(torch.where(first, self.step, self.first_bad_step))
            self.first_bad_term.copy_(torch.where(first, torch.argmin(finite.int()), self.first_bad_term))
            record = torch.stack([*(values[self.out_names.index(k)].float().mean() for k in self.keys), norm.float()])
            self.first_bad_values.copy_(torch.where(first, record, self.first_bad_values))

    if variant == "ln-fallback":  # as inductor itself does for MTIA (torch/_inductor/lowering.py)
        from torch._inductor import decomposition, lowering

        for op in (torch.ops.aten.native_layer_norm, torch.ops.aten.native_layer_norm_backward):
            for overload in (op, op.default):
                decomposition.decompositions.pop(overload, None)
            lowering.make_fallback(op, warn=False)
    batch = make_batch(size, 28, 5, "cpu")
    # speed.py's PQL default (its loss, fused Adam, SoftUpdate), make_update compiled whole unless replaced below
    contender = Contender("pql", {}, (size, size), 28, 5, "cpu", variant in ("base", "ln-fallback"))
    if variant.startswith("split"):
        split = Split(contender.loss, contender.optim, contender.updater, batch, tensors=variant == "split-tensors")
        return split, batch
    update = contender.update
    if variant == "cpp-wrapper":  # its own copy of _update's code: dynamo keeps its compiled frames apart from base's
        import types

        code = Update._update.__code__.replace()
        function = types.MethodType(types.FunctionType(code, Update._update.__globals__, "_update_cpp_wrapper"), update)
        update._function = torch.compile(function, options={"cpp_wrapper": True})
    return update, batch


def prepare():
    """This process as the timings need it: one torch thread, denormals flushed, speed.py importable."""
    import torch

    torch.set_num_threads(1)
    sys.path.insert(0, str(HERE))
    from torchrl_pql.process import flush_denormals

    flush_denormals()


def round_ms(update, batch, steps):
    """ms a step over ``steps`` calls."""
    start = time.perf_counter()
    for _ in range(steps):
        update(batch)
    return (time.perf_counter() - start) / steps * 1000


def child(variant, size, steps):
    prepare()
    update, batch = build(variant, size)
    for _ in range(3):
        update(batch)
    return statistics.median(round_ms(update, batch, steps) for _ in range(7))


def in_process(variants, size, steps, rounds=15):
    """{variant: [ms a step per round]}, the variants' rounds alternating in this process."""
    prepare()
    built = {variant: build(variant, size) for variant in variants}
    for update, batch in built.values():
        for _ in range(3):
            update(batch)
    times = {variant: [] for variant in variants}
    for _ in range(rounds):
        for variant, (update, batch) in built.items():
            times[variant].append(round_ms(update, batch, steps))
    return times


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=64, help="hidden width and batch")
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=["base", "split", "cpp-wrapper"])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--in-process", action="store_true", help="the variants in one process, rounds alternating")
    parser.add_argument("--pinned", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    steps = 40 if args.size <= 64 else 6
    if args.in_process:
        if len({"split", "split-tensors"} & set(args.variants)) > 1 or "ln-fallback" in args.variants:
            parser.error("--in-process takes one of split/split-tensors and not ln-fallback (see the docstring)")
        if not args.pinned:
            sys.exit(subprocess.run(["taskset", "-c", "0", sys.executable, *sys.argv, "--pinned"]).returncode)
        times = in_process(args.variants, args.size, steps)
        base = statistics.median(times["base"]) if "base" in times else None
        for variant, values in times.items():
            print(f"{variant:<14} [{args.size}, {args.size}] batch {args.size}, one process: median {statistics.median(values):.2f} ms "
                  f"(rounds {min(values):.2f}-{max(values):.2f})" + (f", {base / statistics.median(values):.2f}x base" if base else ""))
        return
    if args.child:
        print("MS", child(args.child, args.size, steps))
        return
    results = {v: [] for v in args.variants}
    for _ in range(args.repeats):
        for variant in args.variants:
            out = subprocess.run(["taskset", "-c", "0", sys.executable, __file__, "--child", variant, "--size", str(args.size)],
                                 stdout=subprocess.PIPE, text=True, check=True).stdout
            results[variant].append(float(out.split("MS")[-1]))
            print(f"{variant:<14} [{args.size}, {args.size}] batch {args.size}: {results[variant][-1]:.2f} ms", flush=True)
    base = statistics.median(results["base"]) if "base" in results else None
    print(json.dumps({v: {"ms": statistics.median(t), "runs_ms": t, **({"x_base": base / statistics.median(t)} if base else {})}
                      for v, t in results.items()}, indent=1))


if __name__ == "__main__":
    main()
