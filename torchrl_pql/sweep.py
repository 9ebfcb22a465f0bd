"""Sweeps (datasets x variants x seeds x a hyperparameter grid) through submitit.

    torchrl-pql sweep ogbench:cube-single-play-singletask-task2-v0 --variants pql fql --seeds 0 1 2 3 \\
        --grid loss.jacobian_regularizer.weight=0.003,0.015 trainer.steps=40000 --cluster slurm --partition gpu

submitit (``AutoExecutor``) does the scheduling: ``--cluster slurm`` submits one job per run as a SLURM array
(``--array-parallelism`` at a time), ``local`` runs ``--parallel`` local processes, ``debug`` runs in this process.
Every job is ``Checkpointable``: on a SLURM preemption or time-out submitit requeues it with the same arguments (a
training run first checkpoints at the signal: :class:`SweepJob`), and since a run always resumes from its newest
checkpoint and a finished run (its result file exists) is read, not rerun, a requeued job, or the same sweep command run
again, continues where the runs stopped.

Written here because submitit schedules callables, not configurations: ours are the grid, the run names and the compact
per-run result (evaluation curve, a final evaluation with more episodes) that :mod:`torchrl_pql.study` aggregates.
"""
from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import os
import pathlib
import re
import signal
import statistics
import threading
import time
import warnings

from torchrl_pql.extras import require

require("sweep", "torchrl_pql.sweep")

import submitit

from torchrl_pql._compat import submitit_requeue_signal
from torchrl_pql.config import PQLConfig, apply, leaves, to_dict
from torchrl_pql.options import CLUSTERS
from torchrl_pql.process import flushed_denormals
from torchrl_pql.rundir import slug
from torchrl_pql.signals import STOP_SIGNALS, Interrupted, StopOnSignal


def parse_variant(spec: str) -> tuple[str, list[str]]:
    """``"pql"`` or ``"pql+loss.jacobian_regularizer.weight=0.003"``: a variant and its config overrides."""
    variant, *overrides = spec.split("+")
    return variant, overrides


def parse_grid(axes: list[str]) -> dict[str, list[str]]:
    """``["loss.jacobian_regularizer.weight=0.003,0.015", ...]`` -> ``{key: [values]}``."""
    grid = {}
    for axis in axes:
        key, sep, values = axis.partition("=")
        if not sep or not key or not values or "" in values.split(","):
            raise ValueError(f"grid axis {axis!r} is not key=value1,value2,...")
        grid[key] = values.split(",")
    return grid


def dataset_label(dataset: str) -> str:
    """A dataset file is named relative to the data directory: no machine's path goes into results."""
    return dataset if ":" in dataset else f"$TORCHRL_PQL_DATA/ogbench/{pathlib.Path(dataset).name}"


@dataclasses.dataclass(frozen=True)
class Run:
    """One training run of a sweep: a dataset, a variant spec (variant plus overrides) and a seed."""

    dataset: str
    spec: str
    seed: int

    @property
    def name(self) -> str:
        return re.sub(r"[^A-Za-z0-9.=_-]+", "_", self.spec) + f"-seed{self.seed}"

    @property
    def group(self) -> str:
        """The folder of the dataset's runs and results."""
        return slug(dataset_label(self.dataset).replace("$TORCHRL_PQL_DATA/ogbench/", ""))


def make_runs(datasets: list[str], variants: list[str], seeds: list[int], grid: dict[str, list[str]] | None = None) -> list[Run]:
    """Every combination, seeds outermost (so a partly finished sweep has every variant's first seeds)."""
    grid = grid or {}
    points = [[f"{k}={v}" for k, v in zip(grid, values)] for values in itertools.product(*grid.values())]
    runs = [
        Run(dataset, "+".join([variant, *point]), seed)
        for seed in seeds for dataset in datasets for point in points for variant in variants
    ]
    names = [(r.group, r.name) for r in runs]
    if len(set(names)) != len(names):
        raise ValueError("the sweep names the same run twice (repeated variant, seed or grid value)")
    return runs


# Settings that change how fast or where a run goes, not what it learns: a stored result stays the
# run's when only these differ (the budget, evaluation and every other key do not).
NEUTRAL = frozenset(path for path, f in leaves() if f.metadata["neutral"])  # speed, logging and places (config.arg)


def settings(overrides) -> dict[str, str]:
    """``key=value`` overrides as a dict without the :data:`NEUTRAL` keys: what a result depends on."""
    pairs = (o.split("=", 1) for o in overrides)
    return {key.strip(): value.strip() for key, value in pairs if key.strip() not in NEUTRAL}


@dataclasses.dataclass
class Sweep:
    """Where a sweep's runs and results live, and what every run shares."""

    sweep_dir: pathlib.Path
    results_dir: pathlib.Path | None = None  # default: <sweep_dir>/results
    base: tuple[str, ...] = ()  # key=value overrides for every run
    final_episodes: int = 0  # a final evaluation with this many episodes (0: the last training evaluation)
    data_dir: str | None = None
    match_settings: bool = True  # False: any stored result is read (tables over the results of several sweeps)

    def __post_init__(self):
        self.sweep_dir = pathlib.Path(self.sweep_dir)
        self.results_dir = pathlib.Path(self.results_dir or self.sweep_dir / "results")

    def run_dir(self, run: Run) -> pathlib.Path:
        return self.sweep_dir / "runs" / run.group / run.name

    def result_file(self, run: Run) -> pathlib.Path:
        return self.results_dir / run.group / f"{run.name}.json"

    def result(self, run: Run) -> dict | None:
        """The run's stored result, if it was made with this sweep's settings (``base`` and the
        run's overrides, :data:`NEUTRAL` keys aside); a result of other settings is not the run's."""
        path = self.result_file(run)
        if not path.exists():
            return None
        result = json.loads(path.read_text())
        return result if not self.match_settings or self.matches(run, result) else None

    def matches(self, run: Run, result: dict) -> bool:
        if "base" not in result:  # written before results recorded their settings: taken as the run's
            return True
        _, overrides = parse_variant(run.spec)
        return settings([*result.get("base", []), *result.get("overrides", [])]) == settings([*self.base, *overrides])

    def stale(self, run: Run) -> bool:
        """A result file is there, but of other settings (it will be replaced when the run is trained)."""
        return self.result_file(run).exists() and self.result(run) is None


def train_run(run: Run, sweep: Sweep, log=print, stop_signals=STOP_SIGNALS) -> pathlib.Path:
    """Trains (or resumes) one run, evaluates it once more with ``final_episodes``, and writes its compact result; a run
    whose result exists is not touched. ``stop_signals``: as :func:`~torchrl_pql.trainer.train`'s."""
    from torchrl_pql.runs import configure_and_load, evaluate_run
    from torchrl_pql.trainer import train

    result_file = sweep.result_file(run)
    if sweep.result(run) is not None:
        return result_file
    start = time.time()
    variant, overrides = parse_variant(run.spec)
    run_dir = sweep.run_dir(run)
    fixed = [f"loss.variant={variant}", f"trainer.seed={run.seed}", f"trainer.run_dir={run_dir}", "logger.progress=false"]
    cfg, dataset = configure_and_load(run.dataset, [*sweep.base, *overrides, *fixed], data_dir=sweep.data_dir)
    metrics = json.loads((run_dir / "metrics.json").read_text()) if (run_dir / "metrics.json").exists() else None
    if metrics is None or settings(_overrides(metrics["config"])) != settings(_overrides(to_dict(cfg))):
        # not trained, or trained with other settings: a resume continues it (a longer budget) or
        # refuses it, naming the keys (rundir.check_resume)
        metrics = train(cfg, dataset, resume=True, log=log, stop_signals=stop_signals)
    final = None
    if sweep.final_episodes:
        final = evaluate_run(run_dir, episodes=sweep.final_episodes, data_dir=sweep.data_dir)
        final.pop("checkpoint", None)
    summary = {
        "variant": variant, "overrides": overrides, "seed": run.seed, "dataset": dataset_label(run.dataset),
        "base": list(sweep.base), "eval": metrics["eval"], "final": final,
        "steps_per_s_median": statistics.median(r["steps_per_s"] for r in metrics["train"]),
        "wall_s_this_invocation": round(time.time() - start),
    }
    result_file.parent.mkdir(parents=True, exist_ok=True)
    tmp = result_file.with_suffix(".tmp")
    tmp.write_text(json.dumps(summary, indent=2))
    tmp.replace(result_file)  # a reader never sees half a result
    log(f"{run.group}/{run.name}: done after {summary['wall_s_this_invocation']} s")
    return result_file


def _overrides(config: dict, prefix: str = "") -> list[str]:
    """A saved config (``to_dict``) as ``key=value`` strings, nested keys dotted."""
    return [item for key, value in config.items()
            for item in (_overrides(value, f"{prefix}{key}.") if isinstance(value, dict) else [f"{prefix}{key}={json.dumps(value)}"])]


class SweepJob(submitit.helpers.Checkpointable):
    """A submitit job: its runs, one after another. ``Checkpointable``'s requeue resubmits it with the same runs, which
    then skip what finished and resume what did not.

    submitit's requeue handler runs on the scheduler's pre-emption signal (SLURM's warning before a time limit or a
    pre-emption; the local controller's before its time-out) and exits at once, wherever training is. While a run
    trains, the signal first stops it with a checkpoint (its trainer handles it like SIGTERM), from which the requeued
    run resumes; then it is raised again for submitit, which requeues the job. (submitit leaves this to the job;
    hand-written.)
    """

    def __call__(self, runs: list[Run], sweep: Sweep) -> list[str]:
        # First, so that no signal falls between submitit's handlers (which ignore SIGTERM) and these: a signal while a
        # run trains stops it there (its trainer's handler, a checkpoint); one while it loads stops it before its first
        # step; one in its final evaluation lets it finish; no next run starts. Denormals are flushed before any torch
        # work (torch's worker threads inherit it) and restored after (the debug cluster runs jobs in the caller's
        # process).
        with StopOnSignal() as stop, flushed_denormals(apply(PQLConfig(), list(sweep.base)).trainer.flush_denormal):
            preemption = submitit_requeue_signal()
            stop_signals = (*STOP_SIGNALS, *([preemption] if preemption else []))
            done = []
            for run in runs:
                if stop.requested:
                    raise Interrupted(f"{stop.signal_name} before {run.group}/{run.name} started", signals=stop.received)
                try:
                    done.append(str(train_run(run, sweep, stop_signals=stop_signals)))
                except Interrupted as err:
                    if preemption is None or preemption.name not in err.signals:
                        raise
                    interrupted = err
                    break
            else:
                return done
        signal.raise_signal(preemption)  # submitit's handler, restored: it requeues the job and exits
        raise interrupted  # a handler that neither requeued nor exited


def submit(runs: list[Run], sweep: Sweep, *, cluster: str = "local", parallel: int = 1, partition: str | None = None,
           gpus_per_job: int = 0, cpus_per_job: int | None = None, time_limit_min: int = 24 * 60,
           array_parallelism: int = 64, slurm_options: dict | None = None) -> list:
    """Submits the runs without a result; returns submitit jobs (``job.result()`` waits). ``slurm``: one job per run, an
    array of at most ``array_parallelism`` running at once; ``local``: ``parallel`` processes, each training its share
    of the runs in turn; ``debug``: one job, run in this process when its result is asked for."""
    if cluster not in CLUSTERS:
        raise ValueError(f"cluster {cluster!r} is not one of {', '.join(CLUSTERS)}")
    if parallel < 1:
        raise ValueError(f"parallel={parallel} must be at least 1")
    todo = [run for run in runs if sweep.result(run) is None]
    if not todo:
        return []
    executor = submitit.AutoExecutor(folder=sweep.sweep_dir / "submitit" / "%j", cluster=cluster)
    params, shares = {"name": "torchrl-pql", "timeout_min": time_limit_min}, [todo]  # debug: one job, every run
    if cluster == "slurm":
        params.update(slurm_array_parallelism=array_parallelism, gpus_per_node=gpus_per_job, tasks_per_node=1,
                      cpus_per_task=cpus_per_job or 2, **({"slurm_partition": partition} if partition else {}),
                      **({"slurm_additional_parameters": slurm_options} if slurm_options else {}))
        shares = [[run] for run in todo]
    elif cluster == "local":
        params.update(gpus_per_node=gpus_per_job)
        shares = [todo[i::parallel] for i in range(min(parallel, len(todo)))]
    executor.update_parameters(**params)
    with _sigint_inheritable(cluster == "local"):
        return executor.map_array(SweepJob(), shares, [sweep] * len(shares))


@contextlib.contextmanager
def _sigint_inheritable(enabled: bool):
    """Started in the background (``nohup``, ``&``), this process ignores SIGINT, and so would submitit's local
    controller it spawns: ``job.cancel()`` (a SIGINT) would then do nothing and the run would train to the end. A
    Python-level handler here resets to the default in the child at exec, so the controller and its task get SIGINT
    back. (Neither submitit nor torchrl does this; hand-written.)"""
    if not enabled or threading.current_thread() is not threading.main_thread() \
            or signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def wait(jobs: list, *, linger_s: float = 60.0) -> list:
    """Each job's result, in order (``job.result()``, which raises if a run failed).

    A SIGINT or SIGTERM while it waits stops the local jobs and keeps their work: each controller gets one SIGTERM,
    which it forwards to its run (a checkpoint, then a stop); once all have stopped,
    :class:`~torchrl_pql.signals.Interrupted` says how each did. submitit's local controllers outlive this process by
    design, and neither submitit nor torchrl stops them (hand-written). SLURM jobs are left to the scheduler
    (``scancel``). A Ctrl-C in a terminal also reaches the controllers, and submitit's kills its run one second after a
    SIGINT, so a run evaluating then resumes from its previous checkpoint (upstream: a grace period in submitit's
    ``Controller.kill_tasks``); ``kill <pid>`` has no such limit. It returns (or raises) once the local runs and
    controllers have exited, or ``linger_s`` later with a warning naming them.
    """
    local = [job for job in jobs if isinstance(job, submitit.LocalJob)]
    if not local or threading.current_thread() is not threading.main_thread():
        results = [job.result() for job in jobs]
        _wait_for_exit(local, linger_s)
        return results

    def stop_local_jobs(name: str) -> None:
        for job in local:
            if not job.done():
                with contextlib.suppress(ProcessLookupError):
                    os.kill(int(job.job_id), signal.SIGTERM)  # a local job's id is its controller's pid

    results, stopped, failed = [], [], []
    with StopOnSignal(on_request=stop_local_jobs) as stop:
        for job in jobs:
            try:
                results.append(job.result())
            except Exception as err:  # noqa: BLE001 -- after a signal, every job is waited for first
                if not stop.requested:
                    raise
                how = [line.split("Interrupted:", 1)[1].strip() for line in str(err).splitlines() if "Interrupted:" in line]
                if how:
                    stopped.append(f"job {job.job_id}: {how[-1]}")
                else:
                    failed.append(err)
        _wait_for_exit(local, linger_s)
    if failed:  # a job that failed otherwise is reported as it would have been without the signal
        raise failed[0]
    if stopped:  # after a signal, jobs that had finished all their runs are results like any other
        raise Interrupted(f"{stop.signal_name}: {len(stopped)} job(s) stopped ({'; '.join(stopped)}), {len(results)} had finished; "
                          "the same command resumes the runs from their checkpoints", signals=stop.received)
    return results


def _wait_for_exit(local: list, linger_s: float) -> None:
    """Waits until each local job's controller has exited (``done()`` polls it, and it reaps its run
    before it exits), for at most ``linger_s``; warns naming the controllers still running."""
    deadline = time.monotonic() + linger_s
    while any(not job.done() for job in local) and time.monotonic() < deadline:
        time.sleep(0.05)
    if left := [job.job_id for job in local if not job.done()]:
        warnings.warn(f"local job(s) {', '.join(left)} still running {linger_s:g} s after their result "
                      "(a local job's id is its controller's pid)", RuntimeWarning, stacklevel=3)


def threads_per_job(parallel: int) -> int:
    return max(1, (os.cpu_count() or 1) // parallel)
