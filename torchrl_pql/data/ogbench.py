"""OGBench's official state-based datasets, read and relabelled by OGBench itself, and the ``ogbench`` prefix of
torchrl's dataset registry (:class:`OGBenchExperienceReplay`)."""
from __future__ import annotations

import dataclasses
import http.client
import pathlib
import re
import zipfile

import numpy as np
from tensordict import TensorDict
from torchrl.data import TensorStorage
from torchrl.data.datasets import BaseDatasetExperienceReplay
from torchrl.data.replay_buffers import RandomSampler

from torchrl_pql.data.common import (
    DatasetError,
    OfflineDataset,
    default_data_dir,
    one_line,
    to_unit_actions,
    transitions,
    validate_transitions,
)
from torchrl_pql.extras import require
from torchrl_pql.options import GENERATED_ENVS

OGBENCH_KEYS = ("observations", "actions", "terminals", "qpos", "qvel")
# The play datasets ``torchrl-pql generate`` makes by OGBench's own procedure (torchrl_pql.data.generate).
REGENERATED = GENERATED_ENVS
# OGBench's official state-based datasets (its README's list): environment -> dataset types. Powderworld (discrete
# actions) and the visual-* datasets (pixels) are not for a flow policy on state vectors, so they are not listed.
_MAZES = ("medium", "large", "giant", "teleport")
OGBENCH_DATASETS: dict[str, tuple[str, ...]] = {
    **{f"pointmaze-{m}": ("navigate", "stitch") for m in _MAZES},
    **{f"antmaze-{m}": ("navigate", "stitch") + (("explore",) if m != "giant" else ()) for m in _MAZES},
    **{f"humanoidmaze-{m}": ("navigate", "stitch") for m in _MAZES[:3]},
    **{f"antsoccer-{m}": ("navigate", "stitch") for m in ("arena", "medium")},
    **{f"cube-{n}": ("play", "noisy") for n in ("single", "double", "triple", "quadruple")},
    "scene": ("play", "noisy"),
    **{f"puzzle-{n}": ("play", "noisy") for n in ("3x3", "4x4", "4x5", "4x6")},
}
# The task OGBench evaluates when a single-task name has no ``-taskN`` (its environments' ``reward_task_id=0``;
# tests/test_datasets.py checks this table against OGBench).
DEFAULT_TASKS = {
    **{env: 1 for env in OGBENCH_DATASETS if "maze" in env},
    **{env: 4 for env in OGBENCH_DATASETS if env.startswith("antsoccer")},
    **{env: 2 for env in OGBENCH_DATASETS if env.startswith(("cube", "scene"))},
    "puzzle-3x3": 4, "puzzle-4x4": 4, "puzzle-4x5": 2, "puzzle-4x6": 2,
}
OGBENCH_EXAMPLE = "antmaze-large-navigate-singletask-v0"


@dataclasses.dataclass(frozen=True)
class OGBenchName:
    """A parsed OGBench name: ``<env>-<type>[-singletask[-taskN]]-v0``."""

    env: str
    type: str
    task: int

    @property
    def dataset(self) -> str:
        """The dataset (file stem) OGBench downloads: ``antmaze-large-navigate-v0``."""
        return f"{self.env}-{self.type}-v0"

    @property
    def singletask(self) -> str:
        """The single-task dataset name: ``antmaze-large-navigate-singletask-task1-v0``."""
        return f"{self.env}-{self.type}-singletask-task{self.task}-v0"

    @property
    def env_id(self) -> str:
        """The gymnasium id of the evaluation environment: ``antmaze-large-singletask-task1-v0``."""
        return f"{self.env}-singletask-task{self.task}-v0"


def parse_ogbench_name(name: str, task: int | None = None) -> OGBenchName:
    """Parses an official OGBench dataset or single-task name; a dataset name (no ``singletask``) means its default
    task, as a single-task name without ``-taskN`` does."""
    match = re.fullmatch(r"(?P<env>[a-z0-9x-]+?)-(?P<type>[a-z]+)(?P<single>-singletask(?:-task(?P<task>\d+))?)?-v0", name)
    if match is None or match["env"] not in OGBENCH_DATASETS:
        import difflib

        names = [f"{env}-{kind}{single}-v0" for env, kinds in OGBENCH_DATASETS.items() for kind in kinds
                 for single in ("", "-singletask", *(f"-singletask-task{t}" for t in range(1, 6)))]
        close = difflib.get_close_matches(name, names, n=1, cutoff=0.8)
        hint = f"did you mean ogbench:{close[0]}?" if close else f"such as ogbench:{OGBENCH_EXAMPLE}"
        raise DatasetError(f"ogbench: {name!r} is not an official OGBench state-based dataset or single-task name ({hint})")
    env, types = match["env"], OGBENCH_DATASETS[match["env"]]
    if match["type"] not in types:
        raise DatasetError(f"ogbench: {name!r}: OGBench has no {match['type']!r} dataset of {env} (it has {', '.join(types)})")
    task = task if task is not None else int(match["task"]) if match["task"] else DEFAULT_TASKS[env]
    if not 1 <= task <= 5:
        raise DatasetError(f"ogbench: task must be 1 to 5, got {task} ({name!r})")
    return OGBenchName(env, match["type"], task)


def validation_path(path: pathlib.Path) -> pathlib.Path:
    return path.with_name(path.name.replace(".npz", "-val.npz"))  # as ogbench.make_env_and_datasets names it


def download_ogbench(name: OGBenchName, root: pathlib.Path) -> pathlib.Path:
    """``<root>/<dataset>.npz`` and its ``-val.npz``, fetched by OGBench's own downloader
    (``ogbench.download_datasets``, what ``make_env_and_datasets`` calls) when either is missing; a present training
    file is used even if its ``-val.npz`` cannot be fetched. A failed download is one line naming the file, where it
    would be saved and, for the manipulation play datasets, the ``torchrl-pql generate`` command that makes it."""
    require("ogbench", "OGBench data")
    import ogbench
    from ogbench.utils import DATASET_URL

    path = root / f"{name.dataset}.npz"
    if path.exists() and validation_path(path).exists():
        return path
    try:
        ogbench.download_datasets([name.dataset], dataset_dir=str(root))
    except (http.client.HTTPException, OSError) as err:  # URLError is an OSError
        for partial in root.glob(f"{name.dataset}*.npz.tmp"):  # what the downloader leaves behind
            partial.unlink()
        if not path.exists():  # (a training file without its -val.npz trains without validation data)
            hint = ""
            if name.type == "play" and name.env in REGENERATED:
                hint = f"; or make it here with `torchrl-pql generate {name.env} --data-dir {root.parent}`"
            raise DatasetError(
                f"ogbench: {path.name} is missing and its download from {DATASET_URL}/{path.name} failed ({one_line(err)}); "
                f"it would be saved as {path}{hint}"
            ) from err
    return path


def check_ogbench_file(path: pathlib.Path) -> None:
    """Opens an OGBench ``.npz`` file and checks its keys, lengths and values."""
    if not path.exists():
        raise DatasetError(f"ogbench: dataset file {path} does not exist")
    try:
        with np.load(path) as file:
            missing = [key for key in ("observations", "actions", "terminals", "qpos") if key not in file.files]
            if missing:
                raise DatasetError(f"{path}: missing key(s) {missing}; it has {sorted(file.files)}")
            arrays = {}
            for key in [key for key in file.files if key in OGBENCH_KEYS + ("button_states",)]:
                try:
                    arrays[key] = file[key]
                except ValueError as err:  # numpy refuses to unpickle an object array
                    bad = DatasetError(f"{path}: key {key!r} holds Python objects (dtype object), which are not loaded")
                    raise bad if "allow_pickle" in str(err) else err from None
    except DatasetError:
        raise
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as err:
        raise DatasetError(f"{path}: the file is truncated or corrupt ({err})") from err
    validate_transitions(arrays, str(path))
    if not arrays["terminals"][-1]:
        raise DatasetError(f"{path}: key 'terminals' does not end an episode at the last row (truncated file?)")


def _ogbench_split(path: pathlib.Path, name: OGBenchName, env, low, high) -> tuple[TensorDict, int]:
    """One OGBench file as transitions, relabelled for the task by OGBench itself: this is
    ``ogbench.make_env_and_datasets(..., dataset_path=...)`` for one file, so training goes on without its ``-val.npz``."""
    require("ogbench", "OGBench data")
    import ogbench
    from ogbench.relabel_utils import relabel_dataset

    check_ogbench_file(path)
    split = ogbench.load_dataset(str(path), compact_dataset=False, add_info=True)
    relabel_dataset(name.env_id, env, split)
    action, clipped = to_unit_actions(split["actions"], low, high, str(path))
    terminated = split["masks"] == 0
    done = (split["terminals"] > 0) | terminated
    episode = np.concatenate([[0], np.cumsum(split["terminals"][:-1] > 0)])
    return transitions(split["observations"], action, split["next_observations"], split["rewards"], terminated, done, episode), clipped


def load_ogbench(name: str, path: pathlib.Path, *, task: int | None = None) -> OfflineDataset:
    """Loads an OGBench file (and its ``-val.npz`` where it exists), with OGBench's reward relabelling for the task.

    Reward and success timing are OGBench 1.2's: a transition's relabelled reward is ``successes(s) - number of subtasks``
    (locomotion: ``success(s) - 1``) of the state *before* the action, ``mask = 0`` where ``s`` succeeds, and the
    single-task environments (``success_timing="pre"``) reward and terminate the same way. The reference FQL pins OGBench
    1.1.0, whose datasets are labelled the same but whose environments judge the state *after* the action: a successful
    evaluation episode ends one step earlier, with a return higher by one, and a goal first reached by an episode's very
    last action counts there and not here; success rates otherwise agree.
    """
    require("ogbench", "OGBench data")
    import ogbench

    parsed = parse_ogbench_name(name, task)
    with ogbench.make_env_and_datasets(parsed.singletask, env_only=True) as env:  # closed also when a file is bad
        low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
        data, clipped = _ogbench_split(path, parsed, env, low, high)
        val_path = validation_path(path)
        validation, note = None, f"none: {val_path} is missing, training without validation data"
        if val_path.exists():
            validation, _ = _ogbench_split(val_path, parsed, env, low, high)
            note = f"{validation.shape[0]:,} transitions ({val_path})"
    return OfflineDataset(
        name=f"ogbench:{parsed.singletask}",
        source=str(path),
        data=data,
        make_env=lambda **kwargs: ogbench.make_env_and_datasets(parsed.singletask, env_only=True, **kwargs),
        action_low=low,
        action_high=high,
        hub="ogbench",
        clipped_actions=clipped,
        validation=validation,
        validation_note=note,
    )


class OGBenchExperienceReplay(BaseDatasetExperienceReplay):
    """An OGBench single-task dataset as a TorchRL replay buffer: the ``ogbench`` prefix of
    :func:`torchrl.data.datasets.load_dataset` (registered by ``import torchrl_pql``).

        >>> from torchrl.data.datasets import load_dataset
        >>> buffer = load_dataset("ogbench:cube-single-play-singletask-task2-v0", batch_size=256)  # doctest: +SKIP
        >>> buffer.sample()["action"].shape  # doctest: +SKIP
        torch.Size([256, 5])

    Transitions have the layout of ``torchrl_pql.data``'s docstring (rewards relabelled by OGBench for the task, actions
    in [-1, 1]); ``offline`` is the :class:`OfflineDataset` with the evaluation environment.

    Args:
        dataset_id (str): an official OGBench dataset or single-task name (``-taskN`` optional; a dataset name means its
            default task).
        batch_size (int, optional): default sampling batch size.

    Keyword Args:
        root (path, optional): directory holding ``<dataset>.npz`` (default ``<data dir>/ogbench``); ignored with
            ``dataset_path``.
        download (bool, optional): fetch a missing file with OGBench's downloader (default ``True``).
        dataset_path (path, optional): an OGBench-format ``.npz`` file to read instead.
        task (int, optional): evaluation task 1-5, overriding the name's.
        sampler, writer, transform, prefetch: as for any TorchRL replay buffer (default: uniform, with replacement).
    """

    def __init__(self, dataset_id: str, batch_size: int | None = None, *, root=None, dataset_path=None, task: int | None = None,
                 download: bool = True, sampler=None, writer=None, transform=None, prefetch: int | None = None) -> None:
        self.dataset_id = dataset_id
        self.root = pathlib.Path(root).expanduser() if root is not None else default_data_dir() / "ogbench"
        if dataset_path is not None:
            self._path = pathlib.Path(dataset_path).expanduser()
        else:
            name = parse_ogbench_name(dataset_id, task)
            self._path = download_ogbench(name, self.root) if download else self.root / f"{name.dataset}.npz"
        self.offline = load_ogbench(dataset_id, self._path, task=task)
        super().__init__(  # the storage is the transitions themselves, not a copy
            storage=TensorStorage(self.offline.data), sampler=sampler or RandomSampler(), writer=writer,
            batch_size=batch_size, transform=transform, prefetch=prefetch,
        )

    @property
    def data_path(self) -> pathlib.Path:
        return self._path

    @property
    def data_path_root(self) -> pathlib.Path:
        return self._path.parent

    def _is_downloaded(self) -> bool:
        return self._path.exists()
