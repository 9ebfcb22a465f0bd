"""Peak memory of loading a dataset and building the trainer's replay buffer.

Each measurement is a fresh process (``--child``) that imports torchrl_pql and makes (and closes)
the dataset's evaluation environment once, so that MuJoCo's own memory is in the baseline; then it
loads the dataset (``torchrl_pql.data.load_dataset``) and builds the offline replay buffer the
trainer samples from (``torchrl_pql.online.make_replay_buffer``). It reports, above that baseline,
the peak resident set (``ru_maxrss``) and the resident set held at the end, each over the bytes of
the arrays the buffer holds (the transitions TensorDict: observations, next observations, actions,
rewards, flags). A held ratio near 1 means the data are in memory once; 2, twice.

    torchrl-pql generate cube-single          # the official-size dataset (1M transitions), once
    python benchmarks/memory.py               # about 1 min

Writes ``benchmarks/results/memory.{json,md}`` (``--out`` to change).
"""
from __future__ import annotations

import argparse
import json
import pathlib
import resource
import statistics
import subprocess
import sys

DATASET = "ogbench:cube-single-play-singletask-task2-v0"


def rss_mib() -> float:
    """This process's current resident set (Linux ``/proc/self/statm``)."""
    import os

    pages = int(pathlib.Path("/proc/self/statm").read_text().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def child(dataset: str, data_dir: str | None) -> dict:
    import gc

    import ogbench

    from torchrl_pql.data import load_dataset  # torch, torchrl and the registry: the baseline
    from torchrl_pql.online import make_replay_buffer

    ogbench.make_env_and_datasets(dataset.split(":", 1)[1], env_only=True).close()
    gc.collect()
    before = rss_mib()
    data = load_dataset(dataset, data_dir=data_dir)
    buffer = make_replay_buffer(data, online_capacity=0, balanced=False)
    buffer.sample(256)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**10  # KiB on Linux
    arrays = sum(t.numel() * t.element_size() for t in data.data.values(True, True)) / 2**20
    gc.collect()
    return {"dataset": data.name, "transitions": data.data.shape[0], "arrays_mib": arrays,
            "peak_mib": peak - before, "held_mib": rss_mib() - before}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default=DATASET)
    parser.add_argument("--data-dir", default=None)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / "memory"))
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.dataset, args.data_dir)))
        return
    from machine import hardware

    cmd = [sys.executable, __file__, "--child", "--dataset", args.dataset] + (["--data-dir", args.data_dir] if args.data_dir else [])
    rows = [json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.splitlines()[-1])
            for _ in range(args.repeats)]
    peak, held = (statistics.median(r[k] for r in rows) for k in ("peak_mib", "held_mib"))
    arrays = rows[0]["arrays_mib"]
    result = {**{k: rows[0][k] for k in ("dataset", "transitions", "arrays_mib")}, "peak_mib": peak, "held_mib": held,
              "peak_over_arrays": peak / arrays, "held_over_arrays": held / arrays, "runs": rows, "hardware": hardware(),
              "command": "python benchmarks/memory.py"}
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=2))
    table = (f"| dataset | transitions | arrays (MiB) | peak (MiB) | held at the end (MiB) | peak / arrays | held / arrays |\n"
             "|---|---:|---:|---:|---:|---:|---:|\n"
             f"| {result['dataset']} | {result['transitions']:,} | {arrays:.0f} | {peak:.0f} | {held:.0f} | "
             f"{result['peak_over_arrays']:.2f} | {result['held_over_arrays']:.2f} |\n"
             f"\nMedians of {len(rows)} processes, above the baseline of torchrl_pql imported and the environment made once.\n")
    out.with_suffix(".md").write_text(table)
    print(table)


if __name__ == "__main__":
    main()
