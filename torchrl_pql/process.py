"""The process state a run sets and gives back: torch's threads, denormal flushing, the global
generators (torch, CUDA, NumPy, Python) and wandb's service."""
from __future__ import annotations

import contextlib
import os
import random
import sys

import numpy as np
import torch


def flush_denormals() -> bool:
    """Turns on flushing denormal floats to zero (``torch.set_flush_denormal``) for this thread and the torch threads
    started after; returns whether the CPU can. :func:`train` does it for the run and restores the caller's setting
    after, ``torchrl-pql`` for the process.

    Denormals slow CPU kernels as they accumulate in long compiled runs (``benchmarks/speed.py --no-flush-denormal``
    measures it). The setting is per thread and torch's worker threads copy it when they start, so it covers them only
    if set before torch's first parallel operation (``torchrl-pql`` sets it at start-up);
    :func:`denormal_flush_coverage` measures how much it covers.
    """
    return torch.set_flush_denormal(True)


def denormal_flush_coverage() -> float:
    """The share of a parallel operation's chunks that flush denormals now: 1.0 when every torch
    thread does, 0.0 where none does (or the CPU cannot)."""
    probe = torch.full((1 << 20,), 1e-39)  # large enough to be split across the threads
    return (probe * 1.0 == 0).float().mean().item()


def denormals_flushed() -> bool:
    """Whether this thread flushes denormal floats to zero now (torch has no getter: a probe)."""
    return bool((torch.tensor([1e-39]) * 1.0 == 0).item())


@contextlib.contextmanager
def flushed_denormals(enabled: bool = True):
    """The block with denormals flushed (:func:`flush_denormals`, if ``enabled``); this thread's setting as it was
    after."""
    before = denormals_flushed()
    if enabled:
        flush_denormals()
    try:
        yield
    finally:
        torch.set_flush_denormal(before)


@contextlib.contextmanager
def run_state(device: str, *, threads: int | None, flush_denormal: bool, wandb: bool, log=print):
    """The block with ``threads`` torch threads (if set) and denormals flushed (if asked), its global generators forked;
    the caller's threads, flushing and generators come back after, and a wandb service the block started is stopped."""
    device = torch.device(device)
    cuda = [device.index if device.index is not None else torch.cuda.current_device()] if device.type == "cuda" else []
    before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    numpy_state, python_state = np.random.get_state(), random.getstate()
    wandb_service = os.environ.get("WANDB_SERVICE")  # wandb's service, if the caller had one running
    try:
        with torch.random.fork_rng(devices=cuda), flushed_denormals(flush_denormal):
            if flush_denormal and (covered := denormal_flush_coverage()) < 1:
                log(f"note: denormals are flushed on {covered:.0%} of a parallel operation's work: torch's threads "
                    "started before; call torchrl_pql.process.flush_denormals() before any torch work to cover them")
            yield
    finally:
        torch.set_num_threads(before)
        np.random.set_state(numpy_state)
        random.setstate(python_state)
        if wandb and wandb_service is None and "wandb" in sys.modules:
            sys.modules["wandb"].teardown()  # finishes the run and stops the service it started


__all__ = ["denormal_flush_coverage", "denormals_flushed", "flush_denormals", "flushed_denormals", "run_state"]
