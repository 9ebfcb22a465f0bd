"""Checkpoints verified before they are read, read without a write, and never half written
(torchrl_pql/checkpoints.py), against what torchrl 0.15's checkpoint does alone."""
import errno
import hashlib
import json
import pathlib
import shutil

import pytest
import torch
from helpers import synthetic_dataset
from test_trainer import checkpoint_files, config
from torchrl.checkpoint import Checkpoint

import torchrl_pql
from torchrl_pql.checkpoints import (
    CHECKSUMS,
    BestCheckpointRotation,
    CheckpointWriteError,
    ResumeMismatch,
    VerifiedCheckpoint,
    restore_latest,
    verify,
)
from torchrl_pql.trainer import CHECKPOINTS, build_loss, train


def digests(directory: pathlib.Path) -> dict:
    """Every file under ``directory`` with its size and SHA-256: a byte-for-byte snapshot."""
    return {p.relative_to(directory).as_posix(): (p.stat().st_size, hashlib.sha256(p.read_bytes()).hexdigest())
            for p in sorted(directory.rglob("*")) if p.is_file()}


def largest_loss_file(checkpoint: pathlib.Path) -> pathlib.Path:
    return max((p for p in checkpoint.rglob("*") if p.is_file() and "loss_module" in str(p) and p.name != CHECKSUMS),
               key=lambda p: p.stat().st_size)


def restore(run_dir, data, log, **kw):
    loss = build_loss(config(run_dir, **kw), data)
    path = restore_latest(VerifiedCheckpoint(loss_module=loss), BestCheckpointRotation(run_dir / CHECKPOINTS, keep_last=2), log=log)
    return path, loss


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A 20-step run with checkpoints at steps 10 and 20 (copied per test before any damage)."""
    run_dir = tmp_path_factory.mktemp("trained") / "run"
    train(config(run_dir, steps=20), synthetic_dataset())
    return run_dir


@pytest.fixture
def run_dir(trained, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(trained, copy)
    config_file = copy / "config.json"
    saved = json.loads(config_file.read_text())
    saved["trainer"]["run_dir"] = str(copy)
    config_file.write_text(json.dumps(saved))
    return copy


def test_every_component_is_one_torch_file_with_its_checksums(run_dir):
    newest = checkpoint_files(run_dir)[0]
    manifest = Checkpoint.manifest(newest)
    for name, record in manifest["components"].items():
        assert sorted(record["files"]) == [CHECKSUMS, "state.pt"], name  # no memmap: nothing is written through a mapping
        sums = json.loads((newest / record["path"] / CHECKSUMS).read_text())
        payload = newest / record["path"] / "state.pt"
        assert sums["state.pt"] == [payload.stat().st_size, hashlib.sha256(payload.read_bytes()).hexdigest()]
    verify(newest)


def test_torchrls_plain_checkpoint_reads_the_verified_ones(run_dir):
    loss = build_loss(config(run_dir), synthetic_dataset())
    Checkpoint(loss_module=loss).load(checkpoint_files(run_dir)[0], components=["loss_module"])


@pytest.mark.parametrize("damage", ["truncated", "flipped byte", "missing"])
def test_a_damaged_checkpoint_is_named_skipped_and_left_as_it_was(run_dir, damage, monkeypatch):
    import torchrl_pql.data as datasets
    from torchrl_pql.runs import load_run

    monkeypatch.setattr(datasets, "load_dataset", lambda *args, **kwargs: synthetic_dataset())

    newest, previous = checkpoint_files(run_dir)
    victim = largest_loss_file(newest)
    data = victim.read_bytes()
    if damage == "truncated":
        victim.write_bytes(data[:17])
    elif damage == "flipped byte":
        middle = len(data) // 2
        victim.write_bytes(data[:middle] + bytes([data[middle] ^ 0x01]) + data[middle + 1:])
    else:
        victim.unlink()
    before = digests(run_dir / CHECKPOINTS)
    messages = []
    path, loss = restore(run_dir, synthetic_dataset(), messages.append)
    assert path == previous
    expected = {"truncated": "is 17 bytes", "flipped byte": "does not match its checksum", "missing": "is missing"}[damage]
    assert len(messages) == 1 and str(victim) in messages[0] and expected in messages[0], messages
    assert digests(run_dir / CHECKPOINTS) == before  # reading wrote nothing, the damaged file included

    reference = build_loss(config(run_dir), synthetic_dataset())
    Checkpoint(loss_module=reference).load(previous, components=["loss_module"])
    assert all(torch.equal(a, b) for a, b in zip(loss.state_dict().values(), reference.state_dict().values()))

    _, _, _, used = load_run(run_dir)  # eval and diagnose read through the same check
    assert used == previous and digests(run_dir / CHECKPOINTS) == before


def test_the_best_checkpoint_is_verified_too(run_dir, monkeypatch):
    import torchrl_pql.data as datasets
    from torchrl_pql.checkpoints import CheckpointDamaged
    from torchrl_pql.runs import load_run

    monkeypatch.setattr(datasets, "load_dataset", lambda *args, **kwargs: synthetic_dataset())

    newest = checkpoint_files(run_dir)[0]
    monkeypatch.setattr(BestCheckpointRotation, "best", lambda self: newest)
    victim = largest_loss_file(newest)
    victim.write_bytes(victim.read_bytes()[:17])
    with pytest.raises(CheckpointDamaged, match="is 17 bytes"):
        load_run(run_dir, best=True)


def test_torchrls_directory_payload_loads_a_truncated_file_as_zeros_and_extends_it(tmp_path):
    """torchrl alone: the memmap payload is opened shared and writable; ours checks its sizes first."""
    data = synthetic_dataset()
    source = build_loss(config(tmp_path), data)
    rotation = BestCheckpointRotation(tmp_path / "legacy", keep_last=2)
    first = rotation.save(Checkpoint(loss_module=source), step=1, metadata={"step": 1})
    newest = rotation.save(Checkpoint(loss_module=source), step=2, metadata={"step": 2})
    victim = max(newest.rglob("*.memmap"), key=lambda p: p.stat().st_size)
    size = victim.stat().st_size
    victim.write_bytes(victim.read_bytes()[:17])

    messages = []
    ours = build_loss(config(tmp_path), data)
    assert restore_latest(Checkpoint(loss_module=ours), rotation, log=messages.append) == first
    assert str(victim) in messages[0] and f"is 17 bytes, {size} were written" in messages[0]
    assert victim.stat().st_size == 17

    torchrl_alone = build_loss(config(tmp_path), data)
    Checkpoint(loss_module=torchrl_alone).load(newest, components=["loss_module"])  # no error ...
    assert victim.stat().st_size == size  # ... the read extended the file, with zeros
    restored = torch.cat([v.flatten() for v in torchrl_alone.state_dict().values() if v.is_floating_point()])
    assert (restored == 0).float().mean() > 0.1


def test_a_checkpoint_that_verifies_but_does_not_fit_stops_the_restore(run_dir):
    before = digests(run_dir)
    messages = []
    with pytest.raises(ResumeMismatch, match=r"checkpoint-000000000020 does not fit this run.s configuration .*shape torch.Size\(\[16, 11\]\)"):
        restore(run_dir, synthetic_dataset(), messages.append, hidden_sizes=[8, 8])
    assert messages == [] and digests(run_dir) == before  # not taken for damage: no older checkpoint was tried


def test_too_little_free_space_stops_the_run_before_the_checkpoint(run_dir, monkeypatch):
    import torchrl_pql.checkpoints as checkpoints

    newest = checkpoint_files(run_dir)[0]
    monkeypatch.setattr(checkpoints.shutil, "disk_usage", lambda path: shutil._ntuple_diskusage(10 << 30, 10 << 30, 1 << 20))
    before = digests(run_dir / CHECKPOINTS)
    with pytest.raises(CheckpointWriteError) as caught:
        train(config(run_dir, steps=30), synthetic_dataset(), resume=True, log=lambda m: None)
    message = str(caught.value)
    assert "step-30" in message and str(run_dir / CHECKPOINTS) in message and "1.0 MiB free" in message
    assert "MiB needed" in message and str(newest) in message
    assert digests(run_dir / CHECKPOINTS) == before


def test_a_failed_write_leaves_nothing_behind_and_is_named(run_dir, monkeypatch):
    import torchrl.checkpoint._checkpoint as torchrl_checkpoint

    real_save = torch.save
    calls = []

    def fail_on_the_third(obj, path, *args, **kwargs):
        calls.append(path)
        if len(calls) == 3:  # two components are on disk in the stage when the disk fills
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_save(obj, path, *args, **kwargs)

    monkeypatch.setattr(torchrl_checkpoint.torch, "save", fail_on_the_third)
    before = digests(run_dir / CHECKPOINTS)
    with pytest.raises(CheckpointWriteError, match=r"step-30 checkpoint could not be written .*No space left on device.*nothing of it was kept"):
        train(config(run_dir, steps=30), synthetic_dataset(), resume=True, log=lambda m: None)
    assert digests(run_dir / CHECKPOINTS) == before  # no stage directory, no partial checkpoint


def test_nothing_in_the_package_unpickles_without_torch_s_weights_only_guard():
    """Checkpoints and datasets are loaded without running code: torchrl's checkpoint loads with
    ``weights_only=True``, numpy with ``allow_pickle=False``; no module of the package turns either off or
    unpickles by itself."""
    root = pathlib.Path(torchrl_pql.__file__).parent
    unsafe = ("weights_only=False", "allow_pickle=True", "pickle.load", "pickle.loads", "torch.load(")
    found = [f"{path.relative_to(root)}: {bad}" for path in root.rglob("*.py") for bad in unsafe if bad in path.read_text()]
    assert not found
