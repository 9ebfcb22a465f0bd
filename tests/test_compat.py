"""Each third-party patch of ``torchrl_pql._compat``: that it mends what it names, and that what it
mends is still broken upstream (a test here failing on an upgrade says the patch can go)."""
import os

import numpy as np
import pytest

from helpers import create_minari_dataset
from test_datasets import d4rl_file, serve_d4rl  # noqa: F401  (a fixture, and D4RL's server as a stub)


@pytest.fixture
def minari_dataset(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    return create_minari_dataset(tmp_path / "datasets", "pqltest/pendulum/random-v0", episodes=3, steps=40), tmp_path


def test_torchrl_015_minari_bug_is_real(minari_dataset, tmp_path):
    """The bug our loader repairs: torchrl 0.15's MinariExperienceReplay stores zeros."""
    from torchrl.data.datasets import MinariExperienceReplay

    replay = MinariExperienceReplay(
        "pqltest/pendulum/random-v0", batch_size=1, root=str(tmp_path), load_from_local_minari=True
    )
    assert len(replay) == 120
    assert (replay[:]["observation"] == 0).all() and (replay[:]["action"] == 0).all()


def test_repair_minari_storage_writes_nothing_where_torchrl_is_right(minari_dataset, tmp_path):
    from torchrl.data.datasets import MinariExperienceReplay

    from torchrl_pql._compat import repair_minari_storage

    replay = MinariExperienceReplay("pqltest/pendulum/random-v0", batch_size=1, root=str(tmp_path / "t"), load_from_local_minari=True)
    zeros = {"action": np.zeros((120, 1), np.float32)}  # what torchrl 0.15 holds: it matches, so it stays
    stored = repair_minari_storage(replay, zeros)
    assert stored is not None and (stored["action"] == 0).all()
    ones = {"action": np.ones((120, 1), np.float32)}
    assert (repair_minari_storage(replay, ones)["action"] == 1).all()  # written, and read back


def test_gymnasium_robotics_joint_types_are_compared_as_ints():
    """MuJoCo >= 3.12's enums are not equal to numpy ints from the model's side, which
    breaks gymnasium-robotics 1.4.2's joint helpers; import_gymnasium_robotics mends only that."""
    import mujoco
    from gymnasium_robotics.utils import mujoco_utils

    from torchrl_pql._compat import import_gymnasium_robotics

    import_gymnasium_robotics()
    import_gymnasium_robotics()  # idempotent
    seen = mujoco_utils.mujoco
    assert seen.mj_name2id is mujoco.mj_name2id and seen.mjtObj is mujoco.mjtObj
    assert np.int32(3) in (seen.mjtJoint.mjJNT_HINGE, seen.mjtJoint.mjJNT_SLIDE)
    assert seen.mjtJoint.mjJNT_FREE == int(mujoco.mjtJoint.mjJNT_FREE)
    model = mujoco.MjModel.from_xml_string('<mujoco><worldbody><body><joint name="j" type="slide"/><geom size="0.1"/></body></worldbody></mujoco>')
    data = mujoco.MjData(model)
    data.qpos[0] = 0.25
    assert mujoco_utils.get_joint_qpos(model, data, "j").tolist() == [0.25]


def test_gymnasium_robotics_joint_helpers_still_reject_mujocos_enums():
    """Without the patch, gymnasium-robotics' helper fails on a slide joint (the day it does not,
    import_gymnasium_robotics's patch can go)."""
    import mujoco
    from gymnasium_robotics.utils import mujoco_utils

    model = mujoco.MjModel.from_xml_string('<mujoco><worldbody><body><joint name="j" type="slide"/><geom size="0.1"/></body></worldbody></mujoco>')
    patched, mujoco_utils.mujoco = mujoco_utils.mujoco, mujoco
    try:
        with pytest.raises(AssertionError):
            mujoco_utils.get_joint_qpos(model, mujoco.MjData(model), "j")
    finally:
        mujoco_utils.mujoco = patched


def test_checked_d4rl_reader_refuses_a_torchrl_without_its_hook(monkeypatch):
    from torchrl.data.datasets import D4RLExperienceReplay

    from torchrl_pql._compat import CheckedD4RLExperienceReplay

    assert "_process_data_from_env" in vars(D4RLExperienceReplay)  # the private method the check rides on
    monkeypatch.delattr(D4RLExperienceReplay, "_process_data_from_env")
    with pytest.raises(RuntimeError, match="has no _process_data_from_env: torchrl_pql cannot check"):
        CheckedD4RLExperienceReplay("hopper-medium-replay-v2", check=lambda raw: None, batch_size=1)


def test_torchrls_d4rl_download_leaves_its_directory_in_the_environment(d4rl_file, tmp_path, monkeypatch):  # noqa: F811
    from torchrl.data.datasets import D4RLExperienceReplay

    from torchrl_pql._compat import environment_restored

    monkeypatch.setenv("D4RL_DATASET_DIR", "")  # so that monkeypatch removes what torchrl leaves
    monkeypatch.delenv("D4RL_DATASET_DIR")
    serve_d4rl(monkeypatch, d4rl_file[0])
    D4RLExperienceReplay("hopper-medium-replay-v2", batch_size=1, direct_download=True, root=str(tmp_path / "alone"))
    assert "D4RL_DATASET_DIR" in os.environ  # torchrl alone
    monkeypatch.delenv("D4RL_DATASET_DIR")
    with environment_restored("D4RL_DATASET_DIR"):
        D4RLExperienceReplay("hopper-medium-replay-v2", batch_size=1, direct_download=True, root=str(tmp_path / "ours"))
    assert "D4RL_DATASET_DIR" not in os.environ


def test_quiet_hub_retries_restores_the_level():
    from huggingface_hub.utils import logging as hub_logging

    from torchrl_pql._compat import quiet_hub_retries

    level = hub_logging.get_verbosity()
    with quiet_hub_retries():
        assert hub_logging.get_verbosity() == hub_logging.ERROR
    assert hub_logging.get_verbosity() == level
