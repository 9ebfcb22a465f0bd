"""The fixed cost of one compiled forward-and-backward call, as the number of parameter tensors grows: the smallest
reproduction of the per-call cost left in PQL's compiled update at `[64, 64]` (benchmarks/README, "Op by op").

A chain of ``--layers`` Linear(8, 8) layers (2 parameter tensors each) on a batch of 8: almost no arithmetic, so a
call's time is what the stack costs per call. torch: ``loss.backward()`` of the compiled chain (dynamo + AOT autograd
+ inductor, the gradients into ``.grad``) and the same eagerly; JAX: ``jax.jit(jax.grad(loss))``. One thread each,
alternating rounds, medians:

    python benchmarks/graph_call.py [--layers 1 4 16 48] [--rounds 7] [--calls 200]
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")


def torch_chain(layers: int, compiled: bool):
    import torch

    torch.manual_seed(0)
    net = torch.nn.Sequential(*[torch.nn.Linear(8, 8) for _ in range(layers)])
    x = torch.randn(8, 8)

    def loss(x):
        return net(x).square().mean()

    function = torch.compile(loss) if compiled else loss

    def step():
        function(x).backward()

    return step


def jax_chain(layers: int):
    import jax
    import jax.numpy as jnp

    keys = jax.random.split(jax.random.PRNGKey(0), layers)
    params = [(jax.random.normal(k, (8, 8)) * 0.3, jnp.zeros(8)) for k in keys]
    x = jnp.ones((8, 8))

    def loss(params, x):
        for w, b in params:
            x = x @ w + b
        return jnp.mean(x ** 2)

    grad = jax.jit(jax.grad(loss))

    def step():
        jax.block_until_ready(grad(params, x))

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--layers", type=int, nargs="+", default=[1, 4, 16, 48])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--calls", type=int, default=200)
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    print("| Linear layers (parameter tensors) | torch compiled, us/call | torch eager | JAX jit | compiled / JAX |")
    print("|---:|---:|---:|---:|---:|")
    for layers in args.layers:
        steps = {"compiled": torch_chain(layers, True), "eager": torch_chain(layers, False), "jax": jax_chain(layers)}
        for step in steps.values():
            for _ in range(5):
                step()
        times = {name: [] for name in steps}
        for _ in range(args.rounds):
            for name, step in steps.items():
                start = time.perf_counter()
                for _ in range(args.calls):
                    step()
                times[name].append((time.perf_counter() - start) / args.calls * 1e6)
        us = {name: statistics.median(values) for name, values in times.items()}
        print(f"| {layers} ({2 * layers}) | {us['compiled']:.0f} | {us['eager']:.0f} | {us['jax']:.0f} | {us['compiled'] / us['jax']:.1f}x |",
              flush=True)


if __name__ == "__main__":
    main()
