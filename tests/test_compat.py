"""Each third-party patch of ``torchrl_pql._compat``: that it mends what it names, and that what it
mends is still broken upstream (a test here failing on an upgrade says the patch can go)."""
import contextlib
import os

import numpy as np
import pytest
import torch
from helpers import create_minari_dataset
from test_datasets import d4rl_file, serve_d4rl  # noqa: F401  (a fixture, and D4RL's server as a stub)


@pytest.fixture
def minari_dataset(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    return create_minari_dataset(tmp_path / "datasets", "pqltest/pendulum/random-v0", episodes=3, steps=40), tmp_path


def test_torchrl_015_minari_bug_is_real_and_the_repair_mends_it(minari_dataset, tmp_path):
    """The bug our loader repairs: torchrl 0.15's MinariExperienceReplay stores zeros; and on that
    very replay, repair_minari_storage writes Minari's own episodes (read by the loader's
    _minari_arrays) into its storage, where torchrl's own indexing then reads them back."""
    import minari
    from torchrl.data.datasets import MinariExperienceReplay

    from torchrl_pql._compat import repair_minari_storage
    from torchrl_pql.data.minari import _minari_arrays

    replay = MinariExperienceReplay(
        "pqltest/pendulum/random-v0", batch_size=1, root=str(tmp_path), load_from_local_minari=True
    )
    assert len(replay) == 120
    assert (replay[:]["observation"] == 0).all() and (replay[:]["action"] == 0).all()
    expected, _ = _minari_arrays(minari.load_dataset("pqltest/pendulum/random-v0"))
    episodes = sorted(minari_dataset[0].iterate_episodes(), key=lambda e: e.id)
    np.testing.assert_array_equal(expected["action"], np.concatenate([e.actions for e in episodes]))  # Minari's, by hand
    assert np.abs(expected[("observation",)]).sum() > 0
    stored = repair_minari_storage(replay, expected)
    assert stored is not None
    for key, value in expected.items():
        np.testing.assert_array_equal(replay[:].get(key).numpy().astype(value.dtype).reshape(value.shape), value, err_msg=str(key))
    np.testing.assert_array_equal(replay[:]["next", "done"].numpy(), (expected[("next", "terminated")] | expected[("next", "truncated")]))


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


def test_headless_mujoco_gl_makes_mujocos_renderer_draw_without_a_display(monkeypatch):
    import mujoco
    from mujoco.rendering.classic import gl_context

    from torchrl_pql._compat import RenderError, headless_mujoco_gl

    model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><light pos='0 0 3'/><geom size='0.2'/></worldbody></mujoco>")
    monkeypatch.setattr(gl_context, "GLContext", gl_context.GLContext)  # what MuJoCo picked at import comes back
    if not os.environ.get("MUJOCO_GL"):  # MuJoCo alone, in a fresh process: GLFW, which needs a display (a Renderer aborts)
        import subprocess
        import sys

        picked = subprocess.run([sys.executable, "-c", "from mujoco.rendering.classic import gl_context; "
                                 "print(gl_context.GLContext.__module__)"], capture_output=True, text=True, timeout=120)
        assert picked.stdout.strip() == "mujoco.glfw", picked.stderr[-500:]
    try:
        headless_mujoco_gl()
    except RenderError as err:
        pytest.skip(f"no OpenGL backend for MuJoCo here: {err}")
    renderer = mujoco.Renderer(model, 16, 16)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)  # the geoms' poses
    renderer.update_scene(data)
    frame = renderer.render()
    renderer.close()
    assert frame.shape == (16, 16, 3) and frame.std() > 0  # the sphere against the background


def test_headless_mujoco_gl_names_each_backend_tried(monkeypatch):
    from torchrl_pql._compat import RenderError, headless_mujoco_gl

    monkeypatch.setenv("MUJOCO_GL", "nonesuch")
    with pytest.raises(RenderError, match=r"MUJOCO_GL tried: nonesuch \(No module named 'mujoco.nonesuch'\)\); install EGL"):
        headless_mujoco_gl()


def test_submitit_requeue_signal_finds_submitit_s_own_handler():
    """What the sweep's pre-emption checkpoint reads: the signal submitit's requeue handler is installed for
    (through submitit's private SignalHandler: this fails if submitit renames it)."""
    import signal

    from submitit.core.job_environment import SignalHandler

    from torchrl_pql._compat import submitit_requeue_signal

    previous = signal.signal(signal.SIGUSR2, SignalHandler.__new__(SignalHandler).checkpoint_and_try_requeue)
    try:
        assert submitit_requeue_signal() == signal.SIGUSR2
    finally:
        signal.signal(signal.SIGUSR2, previous)
    assert submitit_requeue_signal() is None


def test_set_offline_fraction_sets_the_share_torchrl_samples():
    """torchrl's buffer has no setter for its offline share (only ``anneal``); a restored one takes effect."""
    import torch
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, OfflineToOnlineReplayBuffer, ReplayBuffer

    from torchrl_pql._compat import set_offline_fraction

    offline = ReplayBuffer(storage=LazyTensorStorage(10))
    offline.extend(TensorDict({"x": torch.zeros(10)}, [10]))
    buffer = OfflineToOnlineReplayBuffer(offline, online_storage=LazyTensorStorage(10), offline_fraction=0.5, batch_size=8)
    buffer.extend(TensorDict({"x": torch.ones(10)}, [10]))
    set_offline_fraction(buffer, 0.25)
    assert buffer.offline_fraction == 0.25 and buffer.sample()["x"].sum() == 6  # 2 of 8 rows offline



def _trace_two_signatures(graph_update):
    """Traces ``make_update(scope="graph")``'s update for two batch signatures (no compile: tracing alone)."""
    from helpers import make_batch

    batch = make_batch()
    graph_update._trace(batch, list(batch.items(True, True)))
    grown = batch.clone().set("td_error", torch.zeros(batch.batch_size))  # the batch the loss has written into
    graph_update._trace(grown, list(grown.items(True, True)))
    return batch


def test_a_trace_seen_as_compiled_leaves_no_fake_tensor_in_tensordicts_lock_cache(monkeypatch):
    # The loss's critic parameters are a locked TensorDictParams whose detach() is cached (FQLLoss' actor loss calls it).
    from test_update import build

    import torchrl_pql._compat as compat
    from torchrl_pql.update import make_update

    loss, optimizer, target = build(hidden=(16, 16))
    batch = _trace_two_signatures(make_update(loss, optimizer, target, scope="graph")._function)
    assert torch.isfinite(loss(batch)["loss_qvalue"])  # eager code after the traces gets real tensors
    monkeypatch.setattr(compat, "traced_as_compiled", contextlib.nullcontext)
    loss, optimizer, target = build(hidden=(16, 16))
    with pytest.raises(RuntimeError, match="Mixing fake modes"):  # unflagged, the second trace meets the first one's
        _trace_two_signatures(make_update(loss, optimizer, target, scope="graph")._function)


def test_soft_update_is_softupdates_step_bit_for_bit_and_leaves_other_updaters_alone():
    from test_update import build
    from torchrl.objectives import HardUpdate, SoftUpdate

    from torchrl_pql._compat import soft_update

    runs = []
    for fast in (False, True):
        loss, _, updater = build(hidden=(16, 16))
        step = soft_update(updater) if fast else updater.step
        for i in range(3):
            with torch.no_grad():
                for p in loss.parameters():  # the sources move, as an optimizer step moves them
                    p.add_(torch.randn(p.shape, generator=torch.Generator().manual_seed(i)))
            step()
        runs.append({k: v.clone() for k, v in loss.state_dict().items() if "target_" in k})
    assert runs[0] and all(torch.equal(runs[0][k], runs[1][k]) for k in runs[0])
    assert any(not torch.equal(v, build(hidden=(16, 16))[0].state_dict()[k]) for k, v in runs[1].items())  # it moved

    class Halfway(SoftUpdate):
        def _step(self, source, target):
            target.data.lerp_(source.data, 0.5)

    loss, _, _ = build(hidden=(16, 16))
    for other in (Halfway(loss, tau=0.005), HardUpdate(loss, value_network_update_interval=10)):
        assert soft_update(other) == other.step


def test_inductor_stores_a_reused_erf_once_while_erf_realized_on_reuse_is_open(tmp_path, monkeypatch):
    from torch._dynamo.utils import counters
    from torch._inductor import config
    from torch._inductor.utils import run_and_get_code

    from torchrl_pql._compat import erf_realized_on_reuse

    def block(x):  # the critic's GELU + LayerNorm: the GELU's output is read by the mean, the variance and the norm
        return torch.nn.functional.layer_norm(torch.nn.functional.gelu(x), (64,))

    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path))  # an empty cache, on: the patch must miss it
    x = torch.randn(32, 64)
    erfs, outs = [], []
    for context in (contextlib.nullcontext, erf_realized_on_reuse):
        torch._dynamo.reset()
        misses = counters["inductor"]["fxgraph_cache_miss"]
        with config.patch(fx_graph_cache=True), context():
            out, code = run_and_get_code(torch.compile(block), x)
        assert counters["inductor"]["fxgraph_cache_miss"] > misses  # the cache was on, and missed: compiled anew
        torch.testing.assert_close(out, block(x))
        erfs.append("".join(code).count("erf("))
        outs.append(out)
    assert erfs[1] == 1 < erfs[0], erfs  # recomputed per consumer upstream; stored, computed once, not the cached code
    assert torch.equal(outs[0], outs[1])  # here the same float32 arithmetic, stored and read
