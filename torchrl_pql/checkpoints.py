"""Checkpoints that are verified before they are read, never read writable, and never half written.

torchrl 0.15's ``torchrl.checkpoint`` stages a save and renames it into place, so a crash mid-save keeps the previous
checkpoint. What it lacks for a long run, added here:

- its default payload is a tensordict memmap directory, opened shared and writable when read: a truncated tensor file
  loads as zeros and the read extends the file back to full size, and a write on a full disk lands in a mapping with no
  room and kills the process (SIGBUS). Here each component is one ``torch.save`` file (torchrl's own
  ``payload_format="torch"``), written by ordinary writes (a full disk is an ``OSError``) and read by a read-only open;
- nothing checks a payload. Here :class:`VerifiedCheckpoint` writes ``sha256.json`` beside each component's payload
  (every file's size and SHA-256), inside torchrl's staging directory, so it is published atomically with the
  checkpoint; :func:`verify` checks it before any byte is loaded (torchrl's own memmap payload, by the sizes its
  ``meta.json`` implies);
- :func:`ensure_space`: before a save, the filesystem's free space against the last checkpoint's size, with a margin;
- :func:`restore_latest`: the newest checkpoint that verifies is restored, a damaged one named and skipped; one that
  verifies but does not load is another run's (:class:`ResumeMismatch`) and stops the restore;
- :class:`BestCheckpointRotation`: ``keep_best`` over the checkpoints that carry an evaluation.
"""
from __future__ import annotations

import hashlib
import json
import pathlib
import pickle
import shutil

import torch
from torchrl.checkpoint import Checkpoint, CheckpointRotation, StateDictCheckpointAdapter

CHECKSUMS = "sha256.json"  # beside each component's payload: {relative file: [size, sha256]}
SPACE_MARGIN = 1.5  # a save needs this many times the last checkpoint's size free, plus SPACE_SLACK
SPACE_SLACK = 1 << 20


class ResumeMismatch(ValueError):
    """A checkpoint or run directory that does not fit the run's configuration (it is not damaged:
    :func:`restore_latest` stops on it instead of trying an older one)."""


class CheckpointDamaged(RuntimeError):
    """A checkpoint file whose size or checksum is not what was written."""


class CheckpointWriteError(OSError):
    """Too little free space for the next checkpoint, or a checkpoint write that failed (nothing of it is left behind:
    torchrl removes its staging directory)."""


class VerifiedStateDictAdapter(StateDictCheckpointAdapter):
    """torchrl's state-dict adapter with ``payload_format="torch"``, writing :data:`CHECKSUMS` after the payload and
    verifying it before the load. Its id and version are torchrl's, so torchrl's plain
    :class:`~torchrl.checkpoint.Checkpoint` reads these checkpoints too (without the check)."""

    def __init__(self) -> None:
        super().__init__(payload_format="torch")

    def save(self, component, path: pathlib.Path, *, args, kwargs):
        state = super().save(component, path, args=args, kwargs=kwargs)
        files = sorted(p for p in path.rglob("*") if p.is_file())
        sums = {p.relative_to(path).as_posix(): [p.stat().st_size, _sha256(p)] for p in files}
        (path / CHECKSUMS).write_text(json.dumps(sums, sort_keys=True))
        return state

    def load(self, component, path: pathlib.Path, **kwargs):
        verify_component(path)
        return super().load(component, path, **kwargs)


class VerifiedCheckpoint(Checkpoint):
    """torchrl's :class:`~torchrl.checkpoint.Checkpoint` whose state-dict components (every one a
    trainer registers) go through :class:`VerifiedStateDictAdapter`."""

    def register(self, name, component, *, adapter=None, options=None):
        if adapter is None and callable(getattr(component, "state_dict", None)) and callable(getattr(component, "load_state_dict", None)):
            adapter = VerifiedStateDictAdapter()
        return super().register(name, component, adapter=adapter, options=options)


class BestCheckpointRotation(CheckpointRotation):
    """torchrl's rotation whose ``keep_best`` ignores checkpoints without the metric (torchrl's requires it in every
    checkpoint's metadata; one written before an evaluation, or between evaluations, has none)."""

    def _validate_metric(self, metadata) -> None:
        if self.keep_best is not None and self.keep_best[0] in metadata:
            super()._validate_metric(metadata)


def _sha256(path: pathlib.Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def verify_component(path: pathlib.Path) -> None:
    """Checks one component directory against its :data:`CHECKSUMS` (without one, as torchrl's own memmap payload
    has, its tensor files against the sizes their ``meta.json`` implies); raises :class:`CheckpointDamaged` naming
    the file. Files are only read."""
    path = pathlib.Path(path)
    if (sums := path / CHECKSUMS).is_file():
        try:
            expected = json.loads(sums.read_text())
        except ValueError as err:
            raise CheckpointDamaged(f"{sums} is unreadable ({err})") from None
        for name, (size, digest) in sorted(expected.items()):
            file = path / name
            if not file.is_file():
                raise CheckpointDamaged(f"{file} is missing")
            if (actual := file.stat().st_size) != size:
                raise CheckpointDamaged(f"{file} is {actual} bytes, {size} were written")
            if _sha256(file) != digest:
                raise CheckpointDamaged(f"{file} does not match its checksum (its bytes changed after the save)")
    for meta in [] if sums.is_file() else path.rglob("meta.json"):  # a tensordict memmap payload
        try:
            entries = json.loads(meta.read_text())
        except ValueError as err:
            raise CheckpointDamaged(f"{meta} is unreadable ({err})") from None
        for key, entry in entries.items():
            if isinstance(entry, dict) and "shape" in entry and "dtype" in entry:
                file = meta.parent / f"{key}.memmap"
                size = getattr(torch, str(entry["dtype"]).removeprefix("torch.")).itemsize * torch.Size(entry["shape"]).numel()
                actual = file.stat().st_size if file.is_file() else None
                if actual != size:
                    raise CheckpointDamaged(f"{file} is {'missing' if actual is None else f'{actual} bytes'}, {size} were written")


def verify(path: pathlib.Path) -> dict:
    """Checks every component of the checkpoint at ``path`` (:func:`verify_component`); returns its manifest."""
    manifest = Checkpoint.manifest(path)
    for record in manifest["components"].values():
        verify_component(pathlib.Path(path) / record["path"])
    return manifest


def ensure_space(rotation: CheckpointRotation, *, step: int) -> None:
    """Raises :class:`CheckpointWriteError` (naming directory, needed and free sizes, step and last good checkpoint) when
    the rotation's filesystem has less room than :data:`SPACE_MARGIN` times the last checkpoint + :data:`SPACE_SLACK`."""
    directory = pathlib.Path(rotation.directory)
    latest = rotation.latest()
    size = sum(p.stat().st_size for p in pathlib.Path(latest).rglob("*") if p.is_file()) if latest else 0
    needed = int(SPACE_MARGIN * size) + SPACE_SLACK
    free = shutil.disk_usage(directory if directory.exists() else directory.parent).free
    if free < needed:
        raise CheckpointWriteError(
            f"no room for the step-{step} checkpoint in {directory}: {needed / 2**20:.1f} MiB needed, "
            f"{free / 2**20:.1f} MiB free; the last good checkpoint is {latest or 'none'} (free space, then --resume)")


def restore_latest(checkpoint: Checkpoint, rotation: CheckpointRotation, log=print) -> pathlib.Path | None:
    """Restores the newest checkpoint of ``rotation`` that verifies (:func:`verify`) into ``checkpoint``'s components
    (the RNG state last); a damaged one, or one holding objects that torch refuses to unpickle (``weights_only``
    loading, torchrl's, so nothing in it runs), is named and skipped. Returns the checkpoint used, or None when there
    is none; :class:`CheckpointDamaged` when every one was refused. One that verifies but does not load (another
    network size, another dataset) does not fit this run: :class:`ResumeMismatch`, nothing restored from an older one."""
    refused = []
    for path in reversed(rotation.checkpoints()):
        try:
            records = verify(path)["components"]
        except Exception as err:  # CheckpointDamaged, or torchrl's CheckpointError on the manifest
            log(f"warning: checkpoint {path} is corrupt or truncated ({_first_line(err)}); trying the previous one")
            continue
        saved = set(records)
        verified = all((path / record["path"] / CHECKSUMS).is_file() for record in records.values())
        try:
            names = {n for n in checkpoint.components if n in saved and n != "rng"}
            checkpoint.load(path, components=names)
            if "rng" in saved and "rng" in checkpoint:
                checkpoint.load(path, components=["rng"])
            return path
        except Exception as err:  # a payload that does not load raises many types (RuntimeError, KeyError, ...)
            cause = err
            while cause is not None and not isinstance(cause, ResumeMismatch):
                cause = cause.__cause__  # torchrl's Checkpoint raises a CheckpointError from the component's error
            if cause is not None:
                raise cause from None
            if _unpickling_refused(err):
                refused.append(path)
                log(f"warning: checkpoint {path} holds objects other than tensors and state: not loaded; trying the previous one")
                continue
            if verified:  # its bytes are those written: the checkpoint is sound, and not this run's
                raise ResumeMismatch(f"checkpoint {path} does not fit this run's configuration ({_first_line(err)})") from None
            log(f"warning: checkpoint {path} is corrupt or truncated ({_first_line(err)}); trying the previous one")
    if refused:
        raise CheckpointDamaged(f"checkpoint {refused[0]} holds objects other than tensors and state: not loaded "
                                "(nor is any older one)")
    return None


def _unpickling_refused(err: BaseException | None) -> bool:
    """Whether ``err`` (or what caused it) is torch's ``weights_only`` refusal of a pickled object."""
    while err is not None:
        if isinstance(err, pickle.UnpicklingError):
            return True
        err = err.__cause__ or err.__context__
    return False


def _first_line(err: Exception) -> str:
    """The error's type and first line; where that line only announces a list (torch's
    "Error(s) in loading state_dict for X:"), its first item too."""
    lines = [line.strip() for line in str(err).splitlines() if line.strip()] or [""]
    text = lines[0] if not lines[0].endswith(":") or len(lines) == 1 else f"{lines[0]} {lines[1]}"
    return f"{type(err).__name__}: {text[:300]}"


__all__ = ["BestCheckpointRotation", "CheckpointDamaged", "CheckpointWriteError", "ResumeMismatch", "VerifiedCheckpoint",
           "ensure_space", "restore_latest", "verify"]
