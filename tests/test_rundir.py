"""One process per run directory, and a resume only with the run's own settings (torchrl_pql/rundir.py)."""
import json
import os

import pytest
from helpers import synthetic_dataset
from test_trainer import config

from torchrl_pql.checkpoints import ResumeMismatch
from torchrl_pql.config import leaves, to_dict
from torchrl_pql.rundir import LOCK, RunDirBusy, RunExists, check_resume, hold
from torchrl_pql.trainer import train


def test_a_held_directory_refuses_a_second_holder_naming_the_first(tmp_path):
    run_dir = tmp_path / "run"
    with hold(run_dir):
        (run_dir / "config.json").write_text("{}")
        with pytest.raises(RunDirBusy, match=f"{run_dir} is in use by pid {os.getpid()} on "):
            with hold(run_dir):
                pass
    with hold(run_dir):  # released at the end of the block
        pass
    assert (run_dir / "config.json").exists()


def test_a_directory_created_for_a_run_that_wrote_nothing_is_removed(tmp_path):
    with pytest.raises(ValueError):
        with hold(tmp_path / "run"):
            raise ValueError("the run failed before writing anything")
    assert not (tmp_path / "run").exists()
    (tmp_path / "kept").mkdir()
    with hold(tmp_path / "kept"):
        pass
    assert [p.name for p in (tmp_path / "kept").iterdir()] == [LOCK]  # not created by it: kept


def test_only_the_free_settings_may_change_on_resume(tmp_path):
    cfg = config(tmp_path, steps=20)
    (tmp_path / "config.json").write_text(json.dumps(to_dict(cfg)))
    changed = check_resume(config(tmp_path, steps=40, threads=1, eval_episodes=5, compile=True), tmp_path)
    assert changed == ["eval.episodes: 0 -> 5", "trainer.steps: 20 -> 40", "trainer.threads: None -> 1", "trainer.compile: False -> True"]
    with pytest.raises(ResumeMismatch) as caught:
        check_resume(config(tmp_path, steps=40, lr=1e-3, hidden_sizes=[8, 8]), tmp_path)
    assert str(caught.value) == (f"resume: {tmp_path} was trained with other settings: networks.hidden_sizes: [16, 16] there, "
                                 "[8, 8] here; optim.lr: 0.0003 there, 0.001 here; resume with the run's values, or train a new --run-dir")
    free = sorted(path for path, f in leaves() if f.metadata["free_on_resume"])
    assert all(p.startswith(("trainer.", "eval.", "logger.", "data.data_dir")) for p in free)
    assert not {"trainer.seed", "trainer.tau", "data.batch_size", "data.task", "data.dataset"} & set(free)


def test_a_run_saved_with_a_relative_dataset_path_resumes_with_the_absolute_one(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "data.npz").write_bytes(b"")
    (tmp_path / "config.json").write_text(json.dumps(to_dict(config(tmp_path, **{"data.dataset": "data.npz"}))))
    assert check_resume(config(tmp_path, **{"data.dataset": str(tmp_path / "data.npz")}), tmp_path) == []
    with pytest.raises(ResumeMismatch, match="data.dataset: 'data.npz' there, 'other.npz' here"):
        check_resume(config(tmp_path, **{"data.dataset": "other.npz"}), tmp_path)


def test_an_unreadable_config_is_named(tmp_path):
    (tmp_path / "config.json").write_text('{"networks": {"hidden_sizes": "wide"}}')
    with pytest.raises(ResumeMismatch, match=r"config.json is not a readable torchrl_pql config"):
        check_resume(config(tmp_path), tmp_path)


def test_a_new_run_in_a_directory_that_holds_one_is_refused(tmp_path):
    data = synthetic_dataset()
    train(config(tmp_path, steps=10), data)
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file() and p.name != LOCK}
    with pytest.raises(RunExists, match="holds a run .checkpoint-000000000010.: continue it with --resume"):
        train(config(tmp_path, steps=10), data)
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file() and p.name != LOCK} == before
