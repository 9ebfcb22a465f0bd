"""Is one velocity-network pass over 2B rows faster than two passes over B?

PQL's default evaluates the velocity field twice per update: at the flow term's Beta-time
interpolant (forward and backward) and at the penalty's own uniform-time point (forward, the
JVP's tangent, and both backward). The two passes could be one GEMM of 2B rows per layer, the
tangent taking the second half's rows. This times both forms of that work, compiled, forward
plus backward, in alternating rounds (medians):

    python benchmarks/batched_pass.py --hidden-sizes 256 256
    python benchmarks/batched_pass.py --hidden-sizes 128 128

Prints one line per form. PQLLoss keeps the two passes unless the one pass measures faster.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch
import torch.nn.functional as F

from torchrl_pql import make_pql_networks
from torchrl_pql.jacobian import mlp_jvp
from torchrl_pql.process import flush_denormals


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--hidden-sizes", type=int, nargs="+", default=[256, 256])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--obs", type=int, default=28)
    parser.add_argument("--act", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=9)
    args = parser.parse_args()
    flush_denormals()
    rows, obs, act = args.batch, args.obs, args.act
    flow, _, _ = make_pql_networks(obs, act, hidden_sizes=args.hidden_sizes)
    net = flow.module.velocity_network
    columns = slice(obs, obs + act)
    flow_rows, penalty_rows = torch.randn(rows, obs + act + 1), torch.randn(rows, obs + act + 1)
    probes = torch.randn(1, rows, act)

    def two_passes(flow_rows, penalty_rows, probes):
        velocity = net(flow_rows)
        _, jz = mlp_jvp(net, penalty_rows, probes, columns)
        return velocity.square().mean() + jz.square().mean()

    def one_pass(flow_rows, penalty_rows, probes):
        hidden, tangent = torch.cat([flow_rows, penalty_rows]), probes
        for index, layer in enumerate(net):
            if isinstance(layer, torch.nn.Linear):
                tangent = tangent @ (layer.weight[:, columns] if index == 0 else layer.weight).T
                hidden = F.linear(hidden, layer.weight, layer.bias)
            else:
                tangent = torch.ops.aten.gelu_backward(tangent[0], hidden[rows:], approximate=layer.approximate).unsqueeze(0)
                hidden = layer(hidden)
        return hidden[:rows].square().mean() + tangent.square().mean()

    forms = {"two passes of B rows (PQLLoss)": torch.compile(two_passes), "one pass of 2B rows": torch.compile(one_pass)}
    for form in forms.values():
        for _ in range(3):
            form(flow_rows, penalty_rows, probes).backward()
    times = {name: [] for name in forms}
    for _ in range(args.rounds):
        for name, form in forms.items():
            start = time.perf_counter()
            for _ in range(20):
                form(flow_rows, penalty_rows, probes).backward()
            times[name].append((time.perf_counter() - start) / 20 * 1000)
    for name, values in times.items():
        print(f"{args.hidden_sizes} batch {rows}: {name}: {statistics.median(values):.3f} ms (forward + backward, median of {args.rounds})")


if __name__ == "__main__":
    main()
