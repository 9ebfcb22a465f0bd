"""The smallest reproduction of inductor recomputing a reused ``erf`` on a CPU (for upstream).

FQL's critic block, ``LayerNorm(GELU(h))`` with the exact GELU, on ``(2, 256, 256)`` (the critic ensemble, batch 256,
width 256): its forward, and its forward with the backward of all three inputs (``torch.func.vjp``). Timed eagerly,
compiled by inductor as it is (the GELU's output, read by the LayerNorm's mean, variance and normalization, is
recomputed in each kernel, ``erf`` and all), compiled with ``torchrl_pql._compat.erf_realized_on_reuse`` open (stored
once), and in JAX (jit; flax's LayerNorm, exact and tanh GELU). Also counts the ``erf`` calls in inductor's code,
and times the GELU alone, exact and tanh, compiled and in JAX.
One thread, pinned to one core, XLA single-threaded, 7 rounds, medians:

    XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" taskset -c 0 python benchmarks/erf_reuse.py
"""
from __future__ import annotations

import contextlib
import statistics
import time

import torch
import torch._inductor.config
from torch._inductor.utils import run_and_get_code

from torchrl_pql._compat import erf_realized_on_reuse

E, B, H = 2, 256, 256


def block(h, w, b):
    return torch.nn.functional.layer_norm(torch.nn.functional.gelu(h), (H,), eps=1e-6) * w + b


def forward_backward(h, w, b, g):
    return torch.func.vjp(block, h, w, b)[1](g)


def timed(fn, *args, calls=100) -> float:
    """Median microseconds per call over 7 rounds."""
    for _ in range(5):
        out = fn(*args)
    rounds = []
    for _ in range(7):
        start = time.perf_counter()
        for _ in range(calls):
            out = fn(*args)
        if hasattr(out, "block_until_ready"):
            out.block_until_ready()
        rounds.append((time.perf_counter() - start) / calls * 1e6)
    return statistics.median(rounds)


def main() -> None:
    torch.set_num_threads(1)
    torch._inductor.config.fx_graph_cache = False  # each compile cold
    torch.manual_seed(0)
    h, g = torch.randn(E, B, H), torch.randn(E, B, H)
    w, b = torch.ones(E, 1, H), torch.zeros(E, 1, H)
    rows = {"eager": (timed(block, h, w, b), timed(forward_backward, h, w, b, g), "-")}
    gelus = {}  # the activation alone, compiled: exact and tanh
    for approximate in ("none", "tanh"):
        torch._dynamo.reset()
        gelus[approximate] = timed(torch.compile(lambda x, a=approximate: torch.nn.functional.gelu(x, approximate=a)), h)
    for name, context in (("inductor", contextlib.nullcontext), ("inductor, erf stored (the patch)", erf_realized_on_reuse)):
        times, erfs = [], []
        for fn, args in ((block, (h, w, b)), (forward_backward, (h, w, b, g))):
            torch._dynamo.reset()
            compiled = torch.compile(fn)
            with context():
                _, code = run_and_get_code(compiled, *args)
            erfs.append(str("".join(code).count("erf(")))
            times.append(timed(compiled, *args))
        rows[name] = (*times, " / ".join(erfs))
    try:
        import jax
        import jax.numpy as jnp
    except ImportError:
        jax = None
    if jax is not None:
        def jax_block(h, w, b, approximate):  # flax.linen.LayerNorm: the fast variance, eps 1e-6
            x = jax.nn.gelu(h, approximate=approximate)
            mean = x.mean(-1, keepdims=True)
            var = jnp.maximum((x * x).mean(-1, keepdims=True) - mean * mean, 0.0)
            return (x - mean) * jax.lax.rsqrt(var + 1e-6) * w + b

        arrays = [jnp.asarray(t.numpy()) for t in (h, w, b, g)]
        for approximate in (False, True):
            gelus[f"jax {approximate}"] = timed(jax.jit(lambda x, a=approximate: jax.nn.gelu(x, approximate=a)), arrays[0])
            forward = jax.jit(lambda h, w, b, a=approximate: jax_block(h, w, b, a))
            both = jax.jit(lambda h, w, b, g, a=approximate: jax.vjp(lambda *x: jax_block(*x, a), h, w, b)[1](g))
            rows[f"JAX jit, {'tanh' if approximate else 'exact'} GELU"] = (timed(forward, *arrays[:3]),
                                                                           timed(both, *arrays), "-")
    print(f"LayerNorm(GELU(h)) on {(E, B, H)}, one thread, us per call (median of 7 rounds)\n")
    print("| | forward | forward + backward | erf calls in the code (forward / both) |\n|---|---:|---:|---|")
    for name, (forward, both, erfs) in rows.items():
        print(f"| {name} | {forward:.0f} | {both:.0f} | {erfs} |")
    print("\nGELU(h) alone, us per call: torch compiled, exact " + f"{gelus['none']:.0f}, tanh {gelus['tanh']:.0f}"
          + (f"; JAX jit, exact {gelus['jax False']:.0f}, tanh {gelus['jax True']:.0f}" if "jax True" in gelus else ""))


if __name__ == "__main__":
    main()
