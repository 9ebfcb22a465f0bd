"""Every patch of third-party behaviour, in one place.

Each one is applied only where the behaviour it mends is there (a feature check), names the upstream change it waits
for, and has a test in ``tests/test_compat.py`` that fails when the patch stops working or stops being needed.

- :func:`import_gymnasium_robotics`: gymnasium-robotics' joint helpers and MuJoCo >= 3.12's enums;
- :func:`repair_minari_storage`: torchrl 0.15's ``MinariExperienceReplay`` stores zeros;
- :class:`CheckedD4RLExperienceReplay`: torchrl's D4RL reader has no hook on a file's contents before it processes them;
- :func:`environment_restored`: torchrl's D4RL download leaves ``D4RL_DATASET_DIR`` set;
- :func:`quiet_hub_retries`: huggingface_hub warns on every retry of a failed download;
- :func:`headless_mujoco_gl`: MuJoCo picks its OpenGL backend once, when first imported;
- :func:`submitit_requeue_signal`: submitit says nowhere public which signal requeues a job;
- :func:`set_offline_fraction`: torchrl's offline/online buffer has no setter for its offline share;
- :func:`traced_as_compiled`: a ``make_fx`` trace is not flagged as compiling, so tensordict caches reads in it;
- :func:`erf_realized_on_reuse`: inductor recomputes ``erf`` (the exact GELU's) in every consumer on a CPU;
- :func:`soft_update`: torchrl's ``SoftUpdate.step`` rebuilds its tensordicts each step.
"""
from __future__ import annotations

import contextlib
import functools
import importlib
import os
import types
from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data.datasets import D4RLExperienceReplay


class _IntJointTypes(types.ModuleType):
    """MuJoCo as gymnasium-robotics' joint helpers mean it: MuJoCo's attributes, ``mjtJoint``'s joint types plain ints."""

    def __init__(self, mujoco):
        super().__init__(mujoco.__name__)
        self._mujoco = mujoco
        self.mjtJoint = types.SimpleNamespace(**{name: int(value) for name, value in mujoco.mjtJoint.__members__.items()})

    def __getattr__(self, name):
        return getattr(self._mujoco, name)


def import_gymnasium_robotics():
    """Imports gymnasium-robotics, which registers D4RL's Adroit, Kitchen and AntMaze environments.

    Upstream: a gymnasium-robotics release after 1.4.2 that compares ints. From MuJoCo 3.12 on (pybind11 3.1),
    ``mjtJoint.mjJNT_HINGE == numpy.int32(3)`` is False, so the joint helpers of gymnasium-robotics 1.4.2
    (``assert joint_type in (mjJNT_HINGE, mjJNT_SLIDE)``) reject every hinge and slide joint and ``FrankaKitchen-v1``
    cannot reset. Where MuJoCo has that behaviour, the helpers' module sees the joint types as plain ints, the
    comparison they mean; nothing else changes.
    """
    import gymnasium_robotics
    import mujoco
    from gymnasium_robotics.utils import mujoco_utils

    hinge = mujoco.mjtJoint.mjJNT_HINGE
    if not hinge == np.int32(int(hinge)) and not isinstance(mujoco_utils.mujoco, _IntJointTypes):
        mujoco_utils.mujoco = _IntJointTypes(mujoco)
    return gymnasium_robotics


def repair_minari_storage(replay, expected: dict) -> TensorDict | None:
    """The transitions of torchrl's ``MinariExperienceReplay`` ``replay``, written from Minari's own arrays ``expected``
    (TorchRL's keys -> arrays) where its storage differs from them; ``None`` if they still differ after the write.

    torchrl 0.15 memory-maps an empty copy of the data it read, so every value is zero. Upstream: a torchrl release
    whose ``MinariExperienceReplay`` keeps the values. Where the storage is right (a fixed torchrl) nothing is written.
    """
    def matches(td) -> bool:
        return all(np.array_equal(td.get(k).numpy().astype(v.dtype).reshape(v.shape), v) for k, v in expected.items())

    stored = replay[:]
    if matches(stored):
        return stored
    fixed = stored.clone()
    for key, value in expected.items():
        fixed.set(key, torch.as_tensor(value).to(fixed.get(key).dtype).reshape(fixed.get(key).shape))
    fixed.set(("next", "done"), fixed.get(("next", "terminated")) | fixed.get(("next", "truncated")))
    replay.storage.set(torch.arange(len(stored)), fixed, set_cursor=False)
    stored = replay[:]
    return stored if matches(stored) else None


class CheckedD4RLExperienceReplay(D4RLExperienceReplay):
    """torchrl's ``D4RLExperienceReplay``, calling ``check`` on the downloaded file's contents before it processes them.

    The one place torchrl hands them over is its private ``_process_data_from_env``; if a torchrl release renames it,
    this class refuses to be made rather than skip the check. Upstream: a public hook (or validation) on the raw file.
    """

    def __init__(self, dataset_id: str, *, check: Callable[[TensorDict], None], **kwargs) -> None:
        if "_process_data_from_env" not in vars(D4RLExperienceReplay):
            raise RuntimeError("torchrl's D4RLExperienceReplay has no _process_data_from_env: "
                               "torchrl_pql cannot check the D4RL file's contents with this torchrl")
        self._check = check
        super().__init__(dataset_id, **kwargs)

    def _process_data_from_env(self, dataset, env=None):
        self._check(dataset)
        return super()._process_data_from_env(dataset, env)


@contextlib.contextmanager
def environment_restored(*names: str):
    """Leaves the environment variables ``names`` as they were before the block: torchrl's D4RL download sets
    ``D4RL_DATASET_DIR`` to its temporary directory and never restores it (upstream: a torchrl release that does)."""
    previous = {name: os.environ.get(name) for name in names}
    try:
        yield
    finally:
        for name, value in previous.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


@contextlib.contextmanager
def quiet_hub_retries():
    """huggingface_hub (Minari's remote client) at error level for the block: it warns on every retry of a failed
    download, before our one-line error. Upstream: none (its choice)."""
    from huggingface_hub.utils import logging as hub_logging

    level = hub_logging.get_verbosity()
    hub_logging.set_verbosity_error()
    try:
        yield
    finally:
        hub_logging.set_verbosity(level)


GL_BACKENDS = ("egl", "osmesa", "glfw")  # headless first, as MuJoCo documents them


class RenderError(RuntimeError):
    """No way to draw frames here (one line: what was tried, what to install)."""


def headless_mujoco_gl() -> str:
    """Makes ``mujoco.Renderer`` draw through a backend that works here: ``MUJOCO_GL``'s if set, else the first of
    :data:`GL_BACKENDS` that creates a context; returns its name. MuJoCo reads ``MUJOCO_GL`` once, at its first import
    (made by torchrl_pql's own imports, with none set: GLFW, which needs a display), so the context class is set on its
    ``gl_context`` module, which ``Renderer`` reads when built. Raises :class:`RenderError` naming each value tried and
    why it failed. Upstream: none (MuJoCo's choice); the patch checks that ``gl_context.GLContext`` is still there."""
    from mujoco.rendering.classic import gl_context

    platform = os.environ.get("PYOPENGL_PLATFORM")
    tried = []
    for name in [os.environ["MUJOCO_GL"].lower()] if os.environ.get("MUJOCO_GL") else GL_BACKENDS:
        try:
            context_class = importlib.import_module(f"mujoco.{name}").GLContext
            context_class(1, 1).free()
        except Exception as err:  # an ImportError, a missing library, no display: the next one
            tried.append(f"{name} ({str(err).splitlines()[0] if str(err) else type(err).__name__})")
            continue
        finally:  # mujoco.egl / .osmesa set it for PyOpenGL, which has read it by now
            if platform is None:
                os.environ.pop("PYOPENGL_PLATFORM", None)
        if not hasattr(gl_context, "GLContext"):
            raise RuntimeError("mujoco.rendering.classic.gl_context has no GLContext: this MuJoCo picks its backend elsewhere")
        gl_context.GLContext = context_class
        return name
    raise RenderError(f"cannot render: no MuJoCo OpenGL backend works here (MUJOCO_GL tried: {'; '.join(tried)}); "
                       "install EGL (libegl1) or OSMesa (libosmesa6), or set MUJOCO_GL to one that works")


def submitit_requeue_signal():
    """The signal that submitit's requeue handler is installed for in this process (in a submitit job's task:
    SIGUSR2 unless ``SUBMITIT_PREEMPT_SIGNAL`` says otherwise), or None. Upstream: submitit has no public way to
    ask; this reads its private ``SignalHandler``, and finds none where that class is gone."""
    import signal

    handler_class = getattr(importlib.import_module("submitit.core.job_environment"), "SignalHandler", None)
    requeue = getattr(handler_class, "checkpoint_and_try_requeue", None)
    for number in signal.valid_signals():
        if requeue is not None and getattr(signal.getsignal(number), "__func__", None) is requeue:
            return signal.Signals(number)
    return None


def set_offline_fraction(buffer, fraction: float) -> None:
    """Sets an ``OfflineToOnlineReplayBuffer``'s current offline share (a restored checkpoint's). Upstream: torchrl
    0.15 changes it only by ``anneal``; a setter, or the share in the buffer's own state, would remove this."""
    if not hasattr(buffer, "_offline_fraction"):
        raise RuntimeError("torchrl's OfflineToOnlineReplayBuffer keeps no _offline_fraction: update _compat.set_offline_fraction")
    buffer._offline_fraction = fraction


@contextlib.contextmanager
def traced_as_compiled():
    """A ``make_fx`` trace that libraries see as a compile (``torch.compiler.is_compiling()`` true), as torch.export's
    non-strict trace is.

    A locked tensordict (a loss's ``TensorDictParams``) caches what some methods return, ``detach()`` among them, except
    while compiling. Under an unflagged trace the cache keeps the trace's fake tensors: the next trace then mixes two fake
    modes, and eager code after it gets fake tensors back (``make_update(scope="graph")`` traces once per batch
    signature). torch's own context for a compile run sets the flag; torch has no public one. Waits for a public
    way to flag a trace (or for tensordict to skip its cache under ``make_fx``).
    """
    with torch.compiler._compile_session_context():
        yield


@contextlib.contextmanager
def erf_realized_on_reuse():
    """Inductor, while this is open, stores a reused CPU value computed with ``erf`` (read by more than one kernel, or
    broadcast), instead of recomputing it in each.

    Inductor decides per value whether to store it or to recompute it inside each consumer. On a CPU it stores a reused
    value whose computation calls ``exp``, ``log``, ``tanh`` or ``sigmoid`` (``StorageBox.should_realize_on_reuse``'s
    "heavy ops"), but not ``erf``: the exact GELU's output, which a LayerNorm reads three times (its mean, its
    variance, its normalization) and its backward again, is recomputed, ``erf`` and all, in each. A GELU + LayerNorm
    block on ``(2, 256, 256)`` ran 2x slower compiled than eagerly for it, and ``FQLLoss``'s ``[256, 256]`` update
    through ``make_update(scope="graph")`` spent 13.5 ms a step in inductor's kernels where XLA spends 7.9
    (``benchmarks/README.md``, "A reused erf stored once"). Storing it takes the scope to 1.12x the steps/s at
    ``[64, 64]`` and ``[256, 256]`` (``python benchmarks/graph_compile.py --variants inductor-cpp erf-recomputed``).
    The mathematics is the same; the kernels split differently, so float32 rounding can differ (at most 8e-8 in any
    parameter after 5 steps at ``[64, 64]``).

    Applied only where the heuristic is there and does not already name ``erf``, and where inductor lowers in this
    process (``TORCHINDUCTOR_FX_COMPILE_MODE`` unset: a compile subprocess would not see the patch). While it is,
    ``torch.compiler.config``'s ``cache_key_tag`` (torch's tag for keys of code a cache cannot see) carries its name, so
    a graph compiled without it is not loaded from inductor's caches in its place. Waits for ``erf`` in inductor's CPU
    heavy ops.
    """
    from torch._inductor import ir

    original = getattr(ir.StorageBox, "should_realize_on_reuse", None)
    if (original is None or not hasattr(ir, "is_cpu") or _names_erf(original)
            or not hasattr(torch.compiler.config, "cache_key_tag")  # untagged, the caches would mix the two codes
            or not _lowers_in_process()):  # a compile subprocess would lower unpatched code under the tag
        yield
        return

    def should_realize_on_reuse(self, users, *args, **kwargs):
        data = self.data
        if (users > 1 and isinstance(data, (ir.Pointwise, ir.Reduction)) and ir.is_cpu(data)
                and "erf" in data.inner_fn_opcount().used_ops):
            return True
        return original(self, users, *args, **kwargs)

    tag = "+".join(filter(None, (torch.compiler.config.cache_key_tag, "torchrl_pql.erf_realized_on_reuse")))
    ir.StorageBox.should_realize_on_reuse = should_realize_on_reuse
    try:
        with torch.compiler.config.patch(cache_key_tag=tag):
            yield
    finally:
        ir.StorageBox.should_realize_on_reuse = original


def _lowers_in_process() -> bool:
    from torch._inductor import compile_fx

    mode = getattr(compile_fx, "FxCompileMode", None)
    return (mode is not None and getattr(compile_fx, "fx_compile_mode", None) is mode.NORMAL
            and not getattr(compile_fx, "fx_compile_async", False))


@functools.cache
def _names_erf(heuristic) -> bool:
    import inspect

    try:
        return '"erf"' in inspect.getsource(heuristic)
    except (OSError, TypeError):  # no source to read: patch, as the heuristic's behaviour is unknown
        return False


def soft_update(updater) -> Callable[[], None]:
    """``updater.step`` for torchrl's ``SoftUpdate``, as the one ``torch._foreach_lerp_`` it runs, over lists made once.

    ``SoftUpdate.step`` builds, each step, tensordicts of its sources' and targets' ``.data`` (tensordict's apply and
    lock propagation) before that one foreach lerp: 230-350 us a step for PQL's ``[64, 64]`` networks on a 2-core AMD
    EPYC, a tenth of ``make_update(scope="graph")``'s step. The lists alias the parameters' storage, so the optimizer's
    and ``load_state_dict``'s in-place writes show through, and the weight is read each step: the same kernel on the same
    tensors with the same weight, so bit for bit ``SoftUpdate.step``. Any other updater (a subclass, ``HardUpdate``), one
    whose targets are still lazy, or one ``SoftUpdate.step`` would refuse keeps its own ``step``. Waits for torchrl to
    keep its lists between steps.
    """
    from torchrl.objectives import SoftUpdate

    if type(updater) is not SoftUpdate or not updater.initialized:
        return updater.step
    for name in updater._target_names:  # as step() does: the loss fills a lazy module's targets on this access
        if getattr(getattr(updater.loss_module, name), "uninitialized_keys", None):
            return updater.step  # still lazy: its targets' tensors are yet to be made
    sources, targets = [], []
    for key, source in updater._sources.items():
        target = updater._targets.get(f"target_{key}")
        if target.requires_grad:
            return updater.step  # it raises "the target parameter is part of a graph"
        if isinstance(source, torch.Tensor):
            sources.append(source.data)
            targets.append(target.data)
            continue
        for leaf in target.keys(True, True):  # paired by key, as tensordict's lerp_ pairs them
            sources.append(source.get(leaf).data)
            targets.append(target.get(leaf).data)

    def step() -> None:
        torch._foreach_lerp_(targets, sources, 1 - updater.eps)

    return step
