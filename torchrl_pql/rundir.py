"""A run directory is one run's: held by one process at a time, and resumed only with its own settings.

- :func:`hold`: an ``fcntl`` lock on ``<run dir>/.lock`` for as long as a process trains there, released by the kernel
  when the process ends, so a crash leaves no stale lock. The lock file records the holder's pid and host for the
  message a second process gets. Written by hand: ``filelock`` (torch's dependency) takes the same lock but records no
  holder, and neither torchrl nor submitit locks a directory.
- :func:`check_resume`: the configuration a resume brings against the run's ``config.json``, before anything in the
  directory is written. Only the fields marked ``free_on_resume`` in ``torchrl_pql.options`` (the budget, evaluation,
  logging, device and speed settings) may differ; any other difference is a
  :class:`~torchrl_pql.checkpoints.ResumeMismatch` naming every key with both values.
"""
from __future__ import annotations

import contextlib
import datetime
import errno
import fcntl
import os
import pathlib
import re
import shutil
import socket

from torchrl_pql.checkpoints import ResumeMismatch

LOCK = ".lock"


def slug(text: str) -> str:
    """``text`` as one path component: runs of other characters than letters, digits and ``.=_-``
    become one ``-`` (run directories of ``train`` and of sweeps, sweeps' result files)."""
    return re.sub(r"[^A-Za-z0-9.=_-]+", "-", text).strip("-")


class RunDirBusy(RuntimeError):
    """Another process trains in this run directory."""


class RunExists(ValueError):
    """A new run (no ``--resume``) in a directory that holds a run's checkpoints."""


@contextlib.contextmanager
def hold(run_dir: pathlib.Path):
    """Holds ``run_dir`` (created if needed) for the duration of the block; raises :class:`RunDirBusy` naming the holder
    if another process holds it. A directory it created and in which nothing was written is removed at the end."""
    run_dir = pathlib.Path(run_dir)
    created = not run_dir.exists()
    run_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(run_dir / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    held = False
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            if err.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise
            holder = os.pread(fd, 4096, 0).decode(errors="replace").strip() or "another process"
            raise RunDirBusy(f"run directory {run_dir} is in use by {holder}: wait for it to end, "
                             "or train in another --run-dir") from None
        held = True
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode(), 0)
        yield run_dir
    finally:
        if held and created and [p.name for p in run_dir.iterdir()] == [LOCK]:
            shutil.rmtree(run_dir)  # a run that failed before writing anything leaves no directory behind
        os.close(fd)  # releases the lock; a kept file stays (removing it would race a waiting process)


def check_resume(cfg, run_dir: pathlib.Path) -> list[str]:
    """Raises :class:`ResumeMismatch` if ``cfg`` differs from ``run_dir``'s ``config.json`` in a field that is not
    ``free_on_resume``; returns the free fields that changed, as ``"key: old -> new"`` lines. Reads only."""
    from torchrl_pql.config import get, leaves, read_config

    saved_file = pathlib.Path(run_dir) / "config.json"
    if not saved_file.is_file():
        return []
    try:
        saved = read_config(saved_file)
    except (OSError, ValueError) as err:  # read_config names the keys at fault
        raise ResumeMismatch(f"resume: {saved_file} is not a readable torchrl_pql config "
                             f"({str(err).removeprefix(f'{saved_file}: ')})") from None
    fixed, free = [], []
    for path, f in leaves():
        old, new = get(saved, path), get(cfg, path)
        if path == "data.dataset" and _same_file(old, new):  # a run saved with a relative path (older releases)
            continue
        if old != new:
            (free if f.metadata.get("free_on_resume") else fixed).append(f"{path}: {old!r} -> {new!r}")
    if fixed:
        raise ResumeMismatch(
            f"resume: {run_dir} was trained with other settings: {'; '.join(s.replace(' -> ', ' there, ', 1) + ' here' for s in fixed)}; "
            "resume with the run's values, or train a new --run-dir")
    return free


def _same_file(old, new) -> bool:
    if not isinstance(old, str) or not isinstance(new, str) or ":" in old or ":" in new:
        return False
    return pathlib.Path(old).expanduser().resolve() == pathlib.Path(new).expanduser().resolve()



def run_dir_for(cfg, dataset_name: str, data_dir: pathlib.Path, *, resume: bool = False) -> str:
    """``cfg.trainer.run_dir``, or a new ``<data dir>/runs/<dataset>-<variant>-seed<N>-<time>`` (with ``resume``: the
    newest matching run that has a checkpoint)."""
    if cfg.trainer.run_dir:
        return cfg.trainer.run_dir
    prefix = f"{slug(dataset_name.split(':', 1)[-1])}-{cfg.loss.variant}-seed{cfg.trainer.seed}"
    runs = data_dir / "runs"
    if resume:  # the newest of the matching runs that has a checkpoint (a run that failed before one is no run)
        previous = [p for p in sorted(runs.glob(prefix + "-2*")) if any((p / "checkpoints").glob("checkpoint-*"))]
        if previous:
            return str(previous[-1])
    return str(runs / f"{prefix}-{datetime.datetime.now():%Y%m%d-%H%M%S}")


__all__ = ["RunDirBusy", "RunExists", "check_resume", "hold", "run_dir_for"]
