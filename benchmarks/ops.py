"""What one update executes on a CPU, torch against JAX, op by op, and what each class of op costs.

For PQL's compiled ``make_update`` (``scope="update"`` and ``"graph"``), torchrl's ``FQLLoss`` through
``make_update``, FQL's update in JAX (``jax_fql.py``, jitted) and the floor of both (a plain-MLP regression step:
33 -> H -> H -> 5, GELU, Adam; torch compiled whole, as one gradient graph as ``scope="graph"`` builds it, and eager;
JAX jitted), at ``[64, 64]`` batch 64 and ``[256, 256]`` batch 256, each thread count in a process of its own pinned
to that many cores (``taskset``; torch threads and XLA's Eigen pool set to match):

- steps/s, unprofiled: the contenders of one process alternate in rounds (``--rounds`` x ``--steps``), medians;
- ops per step by class, and their time, from a profile of ``--profiled`` steps: for torch, ``torch.profiler`` with
  inductor's kernel profile on (each generated C++ kernel a record): dynamo frames and their guard checks, the AOT
  graphs' wrappers (Python; C++ under ``cpp_wrapper``, as ``scope="graph"`` compiles on a CPU), inductor kernels,
  extern GEMMs (aten mm/addmm/bmm, or the C++ wrapper's ``aoti_torch_cpu_*mm*`` calls), the other aten ops a graph calls,
  aten ops run outside any compiled graph (the optimizer's foreach and fused-Adam calls, autograd's gradient
  accumulation), autograd's engine; for JAX, ``jax.profiler``'s trace of XLA's executed thunks, classed by the
  optimized HLO instruction each one runs (GEMMs: dot and YNNPACK/oneDNN fusions; loop and reduction fusions; copies;
  the rest). Times are each class's exclusive time under the profiler (which adds about a microsecond per torch
  record); "outside any record" is the profiled step's wall time less all of them: Python between records.

    python benchmarks/ops.py                          # both sizes, 1 and 2 threads (about 25 min on 2 cores)
    python benchmarks/ops.py --sizes 64 --threads 1   # one case

Writes ``benchmarks/results/ops.json`` and ``ops.md``.
"""
from __future__ import annotations

import argparse
import collections
import datetime
import glob
import json
import os
import pathlib
import re
import shlex
import statistics
import subprocess
import sys
import tempfile
import time

HERE = pathlib.Path(__file__).parent
CASES = {64: ((64, 64), 64), 256: ((256, 256), 256)}  # --sizes: hidden sizes and batch
OBS, ACT = 28, 5  # cube-single
PQL, FQL, MLP, MLP_EAGER, JAX_FQL, JAX_MLP = ("pql make_update (compiled)", "torchrl FQLLoss make_update (compiled)",
                                             "mlp step (torch, compiled)", "mlp step (torch, eager)",
                                             "fql update (jax, jit)", "mlp step (jax, jit)")
PQL_GRAPH, MLP_GRAPH = "pql make_update (compiled, scope='graph')", "mlp step (torch, one graph)"
COLUMNS = [PQL, PQL_GRAPH, FQL, JAX_FQL, MLP, MLP_GRAPH, MLP_EAGER, JAX_MLP]
GEMMS = {"aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::_addmm_activation", "aten::linear", "aten::matmul"}
WRAPPERS = {"Pregraph bytecode", "AOTDispatcher Runtime Wrapper Prologue", "CompiledFunction", "CompiledFunctionBackward"}


# ----------------------------------------------------------------------------- the contenders

class TorchMLP:
    """The floor: one regression step of a plain MLP, as ``make_update`` is built (zero_grad, loss, backward, fused
    Adam), compiled whole or eager; or as ``scope="graph"`` builds it (``compiled="graph"``: the loss's
    ``torch.func`` gradient compiled as one graph, the fused Adam step eager after it)."""

    def __init__(self, hidden, batch, compiled):
        import torch

        torch.manual_seed(0)
        widths = [OBS + ACT, *hidden, ACT]
        layers = []
        for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
            layers += [torch.nn.Linear(a, b), *([torch.nn.GELU()] if i + 2 < len(widths) else [])]
        self.net = torch.nn.Sequential(*layers)
        self.optim = torch.optim.Adam(self.net.parameters(), 3e-4, fused=True)
        self.x, self.y = torch.randn(batch, OBS + ACT), torch.randn(batch, ACT)
        self.name = MLP_GRAPH if compiled == "graph" else MLP if compiled else MLP_EAGER
        self.run = self._graph_step if compiled == "graph" else torch.compile(self._step) if compiled else self._step
        if compiled == "graph":
            self.params = dict(self.net.named_parameters())
            self.detached = {k: v.detach() for k, v in self.params.items()}

            def objective(params, x, y):
                return (torch.func.functional_call(self.net, params, (x,)) - y).square().mean()

            import torch._inductor
            from torch.fx.experimental.proxy_tensor import make_fx

            keys = list(self.params)

            def gradient(*flat):  # flat in and out, each gradient in its parameter's layout, as make_update's graph
                params = dict(zip(keys, flat[:len(keys)]))
                grads, loss = torch.func.grad_and_value(objective)(params, *flat[len(keys):])
                return [*(g if g.stride() == params[k].stride() else torch.empty_like(params[k]).copy_(g)
                          for k, g in grads.items()), loss]

            example = [*self.detached.values(), self.x, self.y]
            traced = make_fx(gradient, tracing_mode="fake")(*example)
            self.grad = torch._inductor.compile(traced, example, options={"cpp_wrapper": True})  # as make_update's

    def _graph_step(self, x, y):
        *grads, loss = self.grad(*self.detached.values(), x, y)
        for param, grad in zip(self.params.values(), grads):
            param.grad = grad
        self.optim.step()
        return loss

    def _step(self, x, y):
        self.optim.zero_grad(set_to_none=True)
        loss = (self.net(x) - y).square().mean()
        loss.backward()
        self.optim.step()
        return loss.detach()

    def step(self):
        self.run(self.x, self.y)


class TorchUpdate:
    """``make_update`` over PQLLoss or FQLLoss (``speed.Contender``), compiled whole (or as one graph)."""

    def __init__(self, name, hidden, batch):
        from speed import Contender, make_batch

        setting = None if name == FQL else {"scope": "graph"} if name == PQL_GRAPH else {}
        self.contender = Contender(name, setting, hidden, OBS, ACT, "cpu", True)
        self.batch, self.name = make_batch(batch, OBS, ACT, "cpu"), name

    def step(self):
        self.contender.step(self.batch)


class JaxStep:
    """A jitted JAX step: FQL's update (``jax_fql.compile_fql``) or the MLP floor, state donated."""

    def __init__(self, name, hidden, batch):
        import jax

        self.jax, self.name = jax, name
        if name == JAX_FQL:
            from jax_fql import compile_fql

            self.compiled, self.state, self.data, _, _ = compile_fql(hidden, OBS, ACT, batch)
        else:
            self.compiled, self.state, self.data = jax_mlp(hidden, batch)
        self.hlo = self.compiled.as_text()

    def step(self):
        self.state, _ = self.compiled(self.state, self.data)
        self.jax.block_until_ready(self.state)


def jax_mlp(hidden, batch):
    """The MLP floor in JAX: the same network (PyTorch's default init is not needed: speed only), jax_fql.py's Adam
    (optax's update rule), jitted with the state donated."""
    import jax
    import jax.numpy as jnp
    from jax_fql import adam

    widths = [OBS + ACT, *hidden, ACT]
    keys = jax.random.split(jax.random.PRNGKey(0), len(widths))
    params = [{"w": jax.random.normal(k, (a, b)) / a ** 0.5, "b": jnp.zeros(b)} for k, a, b in zip(keys, widths[:-1], widths[1:])]

    def loss_fn(params, x, y):
        for i, layer in enumerate(params):
            x = x @ layer["w"] + layer["b"]
            if i + 1 < len(params):
                x = jax.nn.gelu(x, approximate=False)
        return jnp.square(x - y).mean()

    def update(state, data):
        loss, grads = jax.value_and_grad(loss_fn)(state["params"], *data)
        params, m, v, count = adam(state["params"], state["m"], state["v"], state["count"], grads)
        return {"params": params, "m": m, "v": v, "count": count}, loss

    zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
    state = {"params": params, "m": zeros, "v": jax.tree_util.tree_map(jnp.zeros_like, params), "count": jnp.zeros((), jnp.int32)}
    data = (jax.random.normal(keys[-1], (batch, OBS + ACT)), jax.random.normal(keys[0], (batch, ACT)))
    return jax.jit(update, donate_argnums=0).lower(state, data).compile(), state, data


# ----------------------------------------------------------------------------- counting

def torch_classes(contender, steps) -> tuple[dict, float]:
    """``{class: {"ops": per step, "us": per step}}`` from torch.profiler over ``steps`` steps, and the profiled
    wall time per step (us)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        start = time.perf_counter()
        for _ in range(steps):
            contender.step()
        wall = (time.perf_counter() - start) / steps * 1e6
    events = list(prof.events())
    in_graph = {}

    def inside_graph(e):
        if id(e) not in in_graph:
            parent = e.cpu_parent
            in_graph[id(e)] = parent is not None and (parent.name.startswith("## Call CompiledFxGraph") or inside_graph(parent))
        return in_graph[id(e)]

    def own_class(e):
        name = e.name
        if name.startswith("Torch-Compiled Region"):
            return "dynamo frames (their Python between graphs)"
        if name == "TorchDynamo Cache Lookup":
            return "guard checks (one set per frame)"
        if name in WRAPPERS or name.startswith("## Call CompiledFxGraph"):
            return "AOT graph calls (their wrappers)"
        if "cpp_fused" in name:
            return "inductor kernels"
        if name.startswith("autograd::engine") or name.startswith("torch::autograd"):
            return "autograd engine (AccumulateGrad, node dispatch)"
        if name.startswith("Optimizer."):
            return "optimizer's Python (zero_grad, step)"
        if name in GEMMS or (name.startswith("aoti_torch_cpu_") and "mm" in name):  # the C++ wrapper's calls
            return "GEMMs (aten, MKL/oneDNN)"
        if name.startswith("aten::"):
            return "aten ops a graph calls" if inside_graph(e) else "aten ops outside any graph"
        return "other records"

    def class_of(e):  # an aten op called by an aten op belongs to its caller, and is not counted
        parent = e.cpu_parent
        if e.name.startswith("aten::") and parent is not None and parent.name.startswith("aten::"):
            return class_of(parent)[0], False
        return own_class(e), True

    totals = collections.defaultdict(lambda: {"ops": 0.0, "us": 0.0})
    for e in events:
        name, root = class_of(e)
        totals[name]["ops"] += root / steps
        totals[name]["us"] += e.self_cpu_time_total / steps
    totals["outside any record (Python)"] = {"ops": 0.0, "us": wall - sum(v["us"] for v in totals.values())}
    return dict(totals), wall


def hlo_kinds(hlo: str) -> dict[str, str]:
    """Instruction name -> class, for the entry computation of an optimized HLO module."""
    kinds = {}
    entry = hlo[hlo.index("\nENTRY"):]
    for line in entry.splitlines()[1:]:
        match = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = \S+ ([\w\-]+)\(", line)
        if match is None:
            continue
        name, opcode = match.groups()
        if opcode in ("parameter", "constant", "get-tuple-element", "tuple", "bitcast"):
            continue
        if opcode == "dot" or (opcode == "fusion" and ("ynn" in name or "onednn" in line or "kCustom" in line)):
            kinds[name] = "GEMMs (dot, YNNPACK/oneDNN fusions)"
        elif opcode == "fusion":
            kinds[name] = "loop and reduction fusions (XLA's kernels)"
        elif opcode == "copy":
            kinds[name] = "copies"
        else:
            kinds[name] = f"other thunks ({opcode})"
    return kinds


def jax_classes(contender, steps) -> tuple[dict, float]:
    """As :func:`torch_classes`, for a JaxStep: XLA's thunks from jax.profiler's trace."""
    jax = contender.jax
    from jax._src.lib import _profile_data

    kinds = hlo_kinds(contender.hlo)
    with tempfile.TemporaryDirectory() as folder:
        jax.profiler.start_trace(folder)
        start = time.perf_counter()
        for _ in range(steps):
            contender.step()
        wall = (time.perf_counter() - start) / steps * 1e6
        jax.profiler.stop_trace()
        trace = _profile_data.ProfileData.from_file(glob.glob(f"{folder}/**/*.xplane.pb", recursive=True)[-1])
    totals = collections.defaultdict(lambda: {"ops": 0.0, "us": 0.0})
    for plane in trace.planes:
        for line in plane.lines:
            for event in line.events:
                if event.name in kinds:
                    totals[kinds[event.name]]["ops"] += 1 / steps
                    totals[kinds[event.name]]["us"] += event.duration_ns / 1000 / steps
    totals["outside any thunk (dispatch, Python)"] = {"ops": 0.0, "us": wall - sum(v["us"] for v in totals.values())}
    return dict(totals), wall


# ----------------------------------------------------------------------------- one process: one thread count

def child(args) -> list[dict]:
    import torch

    torch.set_num_threads(args.threads)
    torch._inductor.config.cpp.enable_kernel_profile = True  # a record per kernel; costs nothing unless profiling
    torch._dynamo.config.recompile_limit = 256
    sys.path.insert(0, str(HERE))
    from torchrl_pql.process import flush_denormals

    flush_denormals()  # as training does, and as XLA does
    rows = []
    for size in args.sizes:
        hidden, batch = CASES[size]
        contenders = [TorchUpdate(PQL, hidden, batch), TorchUpdate(PQL_GRAPH, hidden, batch), TorchUpdate(FQL, hidden, batch),
                      JaxStep(JAX_FQL, hidden, batch),
                      TorchMLP(hidden, batch, True), TorchMLP(hidden, batch, "graph"), TorchMLP(hidden, batch, False),
                      JaxStep(JAX_MLP, hidden, batch)]
        for c in contenders:
            for _ in range(3):  # compile, and the optimizer's state
                c.step()
        times = {c.name: [] for c in contenders}
        for _ in range(args.rounds):
            for c in contenders:
                steps = args.steps * (10 if c.name in (MLP, MLP_GRAPH, MLP_EAGER, JAX_MLP) else 1)
                start = time.perf_counter()
                for _ in range(steps):
                    c.step()
                times[c.name].append((time.perf_counter() - start) / steps)
        for c in contenders:
            count = torch_classes if isinstance(c, (TorchMLP, TorchUpdate)) else jax_classes
            classes, wall = count(c, args.profiled)
            ms = statistics.median(times[c.name]) * 1000
            rows.append({"contender": c.name, "hidden": list(hidden), "batch": batch, "threads": args.threads,
                         "ms_per_step": ms, "steps_per_s": 1000 / ms, "rounds_ms": [1000 * t for t in times[c.name]],
                         "profiled_us_per_step": wall, "classes": classes})
            print(f"{args.threads} thread(s) {hidden} b{batch} {c.name:<40} {ms:7.2f} ms  {1000 / ms:7.1f}/s  "
                  f"{sum(v['ops'] for v in classes.values()):6.0f} ops/step", flush=True)
    return rows


def to_markdown(result) -> str:
    lines = ["# What one update executes, torch against JAX, on a CPU", "",
             f"- machine: {result['machine']}", f"- versions: {result['versions']}", f"- command: `{result['command']}`",
             "- each thread count a process of its own, pinned to that many cores; steps/s unprofiled (alternating rounds, "
             "medians); ops and microseconds per step from a profile (exclusive time per class, profiler on)", ""]
    rows = result["rows"]
    lines += ["| threads | hidden, batch | " + " | ".join(COLUMNS) + " | PQL / JAX FQL | PQL one graph / JAX FQL |",
              "|---|---|" + "---:|" * (len(COLUMNS) + 2)]
    for (threads, hidden, batch), group in _groups(rows).items():
        speed = {r["contender"]: r["steps_per_s"] for r in group}
        lines.append(f"| {threads} | {hidden}, {batch} | " + " | ".join(f"{speed[n]:.1f}" for n in COLUMNS)
                     + f" | {speed[PQL] / speed[JAX_FQL]:.2f}x | {speed[PQL_GRAPH] / speed[JAX_FQL]:.2f}x |")
    lines.append("")
    for (threads, hidden, batch), group in _groups(rows).items():
        by = {r["contender"]: r for r in group}
        for torch_name, jax_name in ((PQL, JAX_FQL), (PQL_GRAPH, JAX_FQL), (MLP, JAX_MLP), (MLP_GRAPH, JAX_MLP)):
            t, j = by[torch_name], by[jax_name]
            lines += [f"## {torch_name} against {jax_name}: {hidden}, batch {batch}, {threads} thread(s)", "",
                      f"steps/s {t['steps_per_s']:.1f} against {j['steps_per_s']:.1f}; profiled step "
                      f"{t['profiled_us_per_step'] / 1000:.2f} ms against {j['profiled_us_per_step'] / 1000:.2f} ms", "",
                      "| side | class | ops/step | us/step | us/op |", "|---|---|---:|---:|---:|"]
            for side, r in (("torch", t), ("jax", j)):
                for name, v in sorted(r["classes"].items(), key=lambda kv: -kv[1]["us"]):
                    per_op = f"{v['us'] / v['ops']:.1f}" if v["ops"] else ""
                    lines.append(f"| {side} | {name} | {v['ops']:.0f} | {v['us']:.0f} | {per_op} |")
            lines.append("")
    return "\n".join(lines) + "\n"


def _groups(rows):
    groups = collections.defaultdict(list)
    for r in rows:
        groups[(r["threads"], str(r["hidden"]), r["batch"])].append(r)
    return groups


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", choices=sorted(CASES), default=sorted(CASES))
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--steps", type=int, default=10, help="per round (x10 for the MLP steps)")
    parser.add_argument("--profiled", type=int, default=10, help="steps profiled for the op counts")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--out", default=str(HERE / "results"))
    args = parser.parse_args()
    if args.child:
        print("ROWS " + json.dumps(child(argparse.Namespace(**{**vars(args), "threads": args.threads[0]}))))
        return
    rows = []
    for threads in args.threads:
        env = {**os.environ, "XLA_FLAGS": f"--xla_cpu_multi_thread_eigen={'true' if threads > 1 else 'false'} "
                                           f"intra_op_parallelism_threads={threads}"}
        command = ["taskset", "-c", ",".join(map(str, range(threads))), sys.executable, __file__, "--child",
                   "--threads", str(threads), "--sizes", *map(str, args.sizes), "--rounds", str(args.rounds),
                   "--steps", str(args.steps), "--profiled", str(args.profiled)]
        out = subprocess.run(command, env=env, stdout=subprocess.PIPE, text=True, check=True).stdout
        rows += json.loads(next(line for line in out.splitlines() if line.startswith("ROWS "))[5:])
    import jax
    import tensordict
    import torch
    import torchrl
    from machine import hardware

    result = {"date": datetime.datetime.now().isoformat(timespec="seconds"), "machine": hardware("cpu"),
              "versions": f"torch {torch.__version__}, torchrl {torchrl.__version__}, tensordict {tensordict.__version__}, "
                          f"jax {jax.__version__}",
              "command": shlex.join(["python", "benchmarks/ops.py", *sys.argv[1:]]), "rows": rows}
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "ops.json").write_text(json.dumps(result, indent=2))
    (out / "ops.md").write_text(to_markdown(result))
    print(to_markdown(result))


if __name__ == "__main__":
    main()
