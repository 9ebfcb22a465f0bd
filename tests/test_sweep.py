"""Sweeps through submitit (debug and local executors) and their aggregation with rliable."""
import contextlib
import json
import os
import pathlib
import re
import signal
import threading
import time

import numpy as np
import pytest
import submitit

from torchrl_pql import study
from torchrl_pql.checkpoints import ResumeMismatch
from torchrl_pql.cli import main
from torchrl_pql.sweep import Run, Sweep, SweepJob, make_runs, parse_grid, submit, train_run

TINY = ("networks.hidden_sizes=[16]", "data.batch_size=32", "logger.interval=2", "trainer.threads=1")


@pytest.fixture(scope="module")
def cube(tmp_path_factory):
    """The committed 2-episode cube-single play dataset (OGBench's procedure, cut to 50 steps an
    episode), copied here, by path."""
    from helpers import CUBE, copy_fixtures

    return str(copy_fixtures(tmp_path_factory, CUBE, CUBE.replace(".npz", "-val.npz")) / CUBE)


def test_grid_names_and_order():
    runs = make_runs(["ogbench:a", "ogbench:b"], ["pql", "fql+optim.lr=1e-3"], [0, 1], parse_grid(["trainer.steps=10,20"]))
    assert len(runs) == 2 * 2 * 2 * 2
    assert runs[0] == Run("ogbench:a", "pql+trainer.steps=10", 0)
    assert [r.seed for r in runs[:8]] == [0] * 8  # seeds outermost: a partial sweep has every method's first seed
    assert runs[1].name == "fql_optim.lr=1e-3_trainer.steps=10-seed0" and runs[0].group == "ogbench-a"
    assert Run("/data/ogbench/x-v0.npz", "pql", 0).group == "x-v0.npz"  # no machine path in names


@pytest.mark.parametrize("axis", ["trainer.steps", "trainer.steps=", "=1,2", "trainer.steps=1,,2"])
def test_bad_grid_axis_is_named(axis):
    with pytest.raises(ValueError, match="grid axis"):
        parse_grid([axis])


def test_a_run_named_twice_is_refused():
    with pytest.raises(ValueError, match="same run twice"):
        make_runs(["ogbench:a"], ["pql", "pql"], [0])


def test_unknown_cluster_is_named(tmp_path):
    with pytest.raises(ValueError, match="cluster 'ray'"):
        submit([Run("ogbench:a", "pql", 0)], Sweep(tmp_path), cluster="ray")


def test_requeue_resubmits_the_same_runs(tmp_path, monkeypatch, capsys):
    """What submitit does on a SLURM preemption or time-out: the job's checkpoint() gives the same
    job with the same arguments, pickled for the requeued job, which runs it. Run there: the run
    that had finished is read, not retrained; the one cut off after its step-2 checkpoint resumes
    there and trains to the end. (Tiny runs on a synthetic dataset: the loader is stubbed.)"""
    from helpers import synthetic_dataset
    from submitit.helpers import DelayedSubmission

    import torchrl_pql.runs as runs
    import torchrl_pql.trainer as trainer
    from torchrl_pql.config import PQLConfig, apply

    data = synthetic_dataset()
    monkeypatch.setattr(runs, "configure_and_load", lambda dataset, overrides, data_dir=None: (
        apply(PQLConfig(), {"data.dataset": "synthetic"}, list(overrides)), data))
    real_train, trained = trainer.train, []

    def train(cfg, dataset, **kwargs):
        trained.append((cfg.trainer.run_dir, cfg.trainer.steps, kwargs.get("resume")))
        return real_train(cfg, dataset, **kwargs)

    monkeypatch.setattr(trainer, "train", train)
    base = (*TINY, "eval.episodes=0", "trainer.checkpoint_interval=2", "logger.interval=1")
    runs, sweep = [Run("ogbench:a", "pql", 0), Run("ogbench:a", "fql", 0)], Sweep(tmp_path, base=(*base, "trainer.steps=4"))
    train_run(runs[0], sweep)  # finished before the preemption
    finished = sweep.result_file(runs[0]).read_text()
    cut = Sweep(tmp_path, base=(*base, "trainer.steps=2"))  # the second run, stopped after its step-2 checkpoint:
    train_run(runs[1], cut)
    cut.result_file(runs[1]).unlink()  # a killed run has its checkpoints and config.json, no metrics or result
    (sweep.run_dir(runs[1]) / "metrics.json").unlink()
    trained.clear()
    capsys.readouterr()

    delayed = SweepJob().checkpoint(runs, sweep)
    assert isinstance(delayed.function, SweepJob) and delayed.args == (runs, sweep) and delayed.kwargs == {}
    delayed.dump(tmp_path / "requeued.pkl")
    requeued = DelayedSubmission.load(tmp_path / "requeued.pkl")
    assert requeued.result() == [str(sweep.result_file(run)) for run in runs]
    assert trained == [(str(sweep.run_dir(runs[1])), 4, True)]  # the finished run was not trained again
    assert f"resumed {sweep.run_dir(runs[1])} at step 2" in capsys.readouterr().out
    metrics = json.loads((sweep.run_dir(runs[1]) / "metrics.json").read_text())
    assert [r["step"] for r in metrics["train"]] == [1, 2, 3, 4]
    assert sweep.result(runs[1])["variant"] == "fql" and sweep.result_file(runs[0]).read_text() == finished


def test_a_preemption_signal_checkpoints_the_run_before_submitit_requeues(tmp_path, monkeypatch):
    """submitit's requeue handler (on SIGUSR2 in a job's task) exits where it is; a run training when
    the signal comes must first stop with a checkpoint at that step, then the handler requeues. Here
    the handler is submitit's method, patched to record the newest checkpoint and exit as it would."""
    import os
    import signal

    from helpers import synthetic_dataset
    from submitit.core.job_environment import SignalHandler
    from test_trainer import load_latest_checkpoint

    import torchrl_pql.runs as runs
    import torchrl_pql.trainer as trainer
    from torchrl_pql.config import PQLConfig, apply

    data = synthetic_dataset()
    monkeypatch.setattr(runs, "configure_and_load", lambda dataset, overrides, data_dir=None: (
        apply(PQLConfig(), {"data.dataset": "synthetic"}, list(overrides)), data))
    real_make_trainer = trainer.make_trainer

    def make_trainer(cfg, dataset, **kwargs):  # the scheduler's warning arrives after step 3
        built = real_make_trainer(cfg, dataset, **kwargs)
        built.register_op("post_optim", lambda: built.completed_steps == 3 and os.kill(os.getpid(), signal.SIGUSR2))
        return built

    monkeypatch.setattr(trainer, "make_trainer", make_trainer)
    sweep = Sweep(tmp_path, base=(*TINY, "eval.episodes=0", "trainer.checkpoint_interval=1000", "trainer.steps=1000"))
    runs = [Run("ogbench:a", "pql", 0), Run("ogbench:a", "fql", 0)]
    seen = []

    def requeue(handler, signum, frame=None):
        payload = load_latest_checkpoint(sweep.run_dir(runs[0]))
        seen.append(payload and payload["step"])
        raise SystemExit(-1)  # submitit's _exit, after "scontrol requeue"

    monkeypatch.setattr(SignalHandler, "checkpoint_and_try_requeue", requeue)
    previous = signal.signal(signal.SIGUSR2, SignalHandler.__new__(SignalHandler).checkpoint_and_try_requeue)
    try:
        with pytest.raises(SystemExit):
            SweepJob()(runs, sweep)
    finally:
        signal.signal(signal.SIGUSR2, previous)
    assert seen == [3]  # a checkpoint at the signal's step (the interval's first is at 1000)
    assert not sweep.run_dir(runs[1]).exists()  # the next run did not start


@pytest.mark.slow
def test_debug_sweep_trains_evaluates_and_reads_finished_runs(cube, tmp_path):
    sweep = Sweep(tmp_path / "sweep", base=(*TINY, "trainer.steps=4", "eval.interval=2", "eval.episodes=1"), final_episodes=1)
    runs = make_runs([cube], ["pql"], [0], parse_grid(["optim.lr=1e-3,3e-4"]))
    jobs = submit(runs, sweep, cluster="debug")
    assert len(jobs) == 1
    files = jobs[0].result()
    assert len(files) == 2
    result = json.loads(open(files[0]).read())
    assert [r["step"] for r in result["eval"]] == [2, 4] and result["final"]["step"] == 4
    assert result["variant"] == "pql" and result["overrides"] == ["optim.lr=1e-3"]
    assert result["dataset"] == "$TORCHRL_PQL_DATA/ogbench/cube-single-play-2ep-v0.npz"
    config = json.loads((sweep.run_dir(runs[0]) / "config.json").read_text())
    assert config["optim"]["lr"] == 1e-3 and config["loss"]["alpha"] == 300.0  # the grid value over the cube preset
    assert submit(runs, sweep, cluster="debug") == []  # finished runs are read, not rerun


@pytest.mark.slow
def test_a_result_of_other_settings_is_not_reused(cube, tmp_path, capsys):
    """The same sweep directory with a longer budget: the stored 4-step result is not the 6-step run's;
    the run resumes to 6 steps and its result is replaced. A setting a resume may not change is refused."""
    base = (*TINY, "eval.interval=2", "eval.episodes=1")
    runs = make_runs([cube], ["pql"], [0])
    short = Sweep(tmp_path / "sweep", base=(*base, "trainer.steps=4"))
    submit(runs, short, cluster="debug")[0].result()
    assert [r["step"] for r in short.result(runs[0])["eval"]] == [2, 4]

    longer = Sweep(tmp_path / "sweep", base=(*base, "trainer.steps=6"))
    assert longer.result(runs[0]) is None and longer.stale(runs[0])
    assert Sweep(tmp_path / "sweep", base=(*base, "trainer.steps=4", "trainer.threads=2")).result(runs[0]) is not None
    submit(runs, longer, cluster="debug")[0].result()
    assert [r["step"] for r in longer.result(runs[0])["eval"]] == [2, 4, 6] and short.result(runs[0]) is None

    other = Sweep(tmp_path / "sweep", base=(*base, "trainer.steps=6", "optim.lr=1e-3"))
    with pytest.raises(ResumeMismatch, match=r"optim.lr: 0.0003 there, 0.001 here"):
        train_run(runs[0], other)  # what the job runs (the debug executor would open pdb on the error)


@pytest.mark.slow
def test_local_job_killed_mid_run_resumes_from_its_checkpoint_when_resubmitted(cube, tmp_path):
    settings = (*TINY, "eval.episodes=0", "trainer.checkpoint_interval=20")
    sweep = Sweep(tmp_path / "sweep", base=(*settings, "trainer.steps=10000000"))  # it cannot finish before the kill
    runs = make_runs([cube], ["pql"], [0])
    [job] = submit(runs, sweep, cluster="local")
    checkpoints = sweep.run_dir(runs[0]) / "checkpoints"
    deadline = time.time() + 300
    while not list(checkpoints.glob("checkpoint-*")) and time.time() < deadline:
        time.sleep(0.2)
    job.cancel()  # SIGINT, then SIGKILL: the run stops part-way
    with pytest.raises(Exception):
        job.result()
    while not job.done():  # the killed process is gone: nothing is written after this
        time.sleep(0.2)
    assert not sweep.result_file(runs[0]).exists()
    saved = max(int(p.name.split("-")[1]) for p in checkpoints.glob("checkpoint-*"))  # what a resume must start from
    shorter = Sweep(tmp_path / "sweep", base=(*settings, f"trainer.steps={saved + 40}"))  # the budget may change
    [again] = submit(runs, shorter, cluster="local")
    again.result()
    log = open(again.paths.stdout).read()
    assert f"at step {saved} " in log and "resumed" in log
    metrics = json.loads((shorter.run_dir(runs[0]) / "metrics.json").read_text())
    assert [r["step"] for r in metrics["train"]][-1] == saved + 40
    assert shorter.result_file(runs[0]).exists()


@pytest.mark.slow
def test_sweep_command_local(cube, tmp_path, capsys):
    argv = ["sweep", cube, *TINY, "trainer.steps=4", "eval.interval=4", "eval.episodes=1", "--variants", "pql",
            "--seeds", "0", "1", "--final-episodes", "0", "--cluster", "local", "--parallel", "2", "--sweep-dir", str(tmp_path)]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "2 runs: 0 finished, 2 submitted as 2 local job(s)" in out and "IQM [95% CI]" in out
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["per_task"]["cube-single-play-2ep-v0.npz"]["pql"]["seeds"] == [0, 1]
    assert (tmp_path / "summary.png").stat().st_size > 1000 and (tmp_path / "summary-table.png").exists()
    assert main(argv) == 0 and "2 runs: 2 finished, 0 submitted" in capsys.readouterr().out


def test_sweep_command_names_a_bad_against_before_it_submits(cube, tmp_path, capsys):
    base = ["sweep", cube, "--variants", "pql", "fql", "--seeds", "0", "--sweep-dir", str(tmp_path)]
    assert main([*base, "--against", "no_pde"]) == 2
    assert "--against no_pde: not one of --variants (pql fql)" in capsys.readouterr().err
    assert main([*base, "--against", "fql", "--final-episodes", "0"]) == 2
    assert "it needs --final-episodes > 0" in capsys.readouterr().err
    assert not (tmp_path / "submitit").exists()  # nothing was submitted


def test_sweep_command_collects_each_variant_less_another_paired_by_seed(tmp_path, capsys):
    _write_results(Sweep(tmp_path), {("t1", "pql"): [90.0, 80.0], ("t1", "fql"): [80.0, 90.0]})
    argv = ["sweep", "ogbench:t1", "--variants", "pql", "fql", "--seeds", "0", "1", "--collect", "--sweep-dir", str(tmp_path)]
    assert main([*argv, "--against", "fql"]) == 0
    assert "| ogbench-t1 | PQL | 2 | +0.0 ± 5.1 | 14.1 | +10, -10 |" in capsys.readouterr().out  # 50 final episodes
    assert json.loads((tmp_path / "summary.json").read_text())["paired"]["against"] == "fql"


def _write_results(sweep, table):
    """Result files as train_run writes them, from {(task, spec): [final success per seed]}."""
    runs = []
    for (task, spec), values in table.items():
        for seed, value in enumerate(values):
            run = Run(f"ogbench:{task}", spec, seed)
            path = sweep.result_file(run)
            path.parent.mkdir(parents=True, exist_ok=True)
            curve = [{"step": 10, "success": value / 2}, {"step": 20, "success": value}]
            variant, *overrides = spec.split("+")
            path.write_text(json.dumps({"variant": variant, "overrides": overrides, "seed": seed, "dataset": run.dataset, "eval": curve, "final": {"step": 20, "success": value}, "steps_per_s_median": 50.0}))
            runs.append(run)
    return runs


def test_aggregation_per_task_and_across_tasks(tmp_path):
    sweep = Sweep(tmp_path)
    pql = {"t1": [10.0, 20.0, 30.0, 40.0], "t2": [50.0, 60.0, 70.0, 100.0]}
    fql = {"t1": [0.0, 0.0, 10.0, 10.0], "t2": [20.0, 20.0, 20.0, 20.0]}
    runs = _write_results(sweep, {**{(t, "pql"): v for t, v in pql.items()}, **{(t, "fql"): v for t, v in fql.items()}})
    result = study.aggregate(study.collect(sweep, runs), reps=500)
    cell = result["per_task"]["ogbench-t1"]["pql"]
    assert cell["mean"] == 25.0 and cell["values"] == [10.0, 20.0, 30.0, 40.0] and cell["std"] == pytest.approx(12.9099, abs=1e-3)
    scores = np.array([pql["t1"], pql["t2"]]).T.ravel()
    q1, q3 = np.percentile(scores, [25, 75])
    iqm = scores[(scores >= q1) & (scores <= q3)].mean()  # the middle half of the 8 runs
    across = result["across_tasks"]["pql"]
    assert across["iqm"] == pytest.approx(iqm) and across["iqm_ci"][0] <= iqm <= across["iqm_ci"][1]
    assert across["mean"] == pytest.approx(scores.mean())
    assert across["profile"]["fraction"][0] == 1.0  # every run scores above 0
    assert across["curve"]["step"] == [10, 20] and across["curve"]["iqm"][1] == pytest.approx(iqm)
    assert result["across_tasks"]["fql"]["iqm"] < across["iqm"]
    md = study.to_markdown(result)
    assert "| ogbench-t1 | 25.0 ± 12.9 (10, 20, 30, 40) | 5.0 ± 5.8 (0, 0, 10, 10) |" in md
    paths = study.write(result, tmp_path / "out" / "table")
    assert [p.name for p in paths] == ["table.json", "table.md", "table.png", "table-table.png"]


def test_paired_differences_pair_by_seed_with_the_episodes_binomial_error(tmp_path):
    """Each method less the reference over the seeds both finished; the error is the episodes' alone (Agresti-Coull
    rates' p (1 - p) / (n + 4), summed over the pairs, over the seeds squared), the spread the differences' std."""
    sweep = Sweep(tmp_path)
    runs = _write_results(sweep, {("t1", "pql"): [90.0, 80.0, 70.0], ("t1", "fql"): [80.0, 90.0], ("t2", "pql"): [100.0],
                                  ("t2", "fql"): [100.0], ("t3", "pql"): [50.0]})
    table = study.collect(sweep, runs)
    pair = study.paired(table, "fql", episodes=50)
    d = pair["tasks"]["ogbench-t1"]["pql"]
    assert d["seeds"] == [0, 1] and d["differences"] == [10.0, -10.0] and d["mean"] == 0.0  # seed 2 has no FQL to pair

    def var(successes):
        p = (successes + 2) / 54
        return p * (1 - p) / 54

    assert d["binomial_se"] == pytest.approx(100 * (2 * var(45) + 2 * var(40)) ** 0.5 / 2)  # 5.1 points
    assert d["seed_std"] == pytest.approx(14.142, abs=1e-3)
    same = pair["tasks"]["ogbench-t2"]["pql"]
    assert same["seed_std"] is None and same["binomial_se"] == pytest.approx(100 * (2 * var(50)) ** 0.5)  # 100% is not certain
    assert "ogbench-t3" not in pair["tasks"]  # no FQL there
    assert pair["unpaired"] == {"ogbench-t1": {"pql": [2]}, "ogbench-t3": {"pql": [0]}}
    md = study.to_markdown({**study.aggregate(table, reps=100), "paired": pair})
    assert "| ogbench-t1 | PQL | 2 | +0.0 ± 5.1 | 14.1 | +10, -10 |" in md
    assert "| ogbench-t2 | PQL | 1 | +0.0 ± 3.6 | – | +0 |" in md
    assert "Not paired (one side has not finished): ogbench-t1 PQL seed 2; ogbench-t3 PQL seed 0." in md
    returns = {"d4rl-hopper": {m: {"seeds": [0], "final": [v], "score": "normalized_score"} for m, v in (("pql", 60.0), ("fql", 50.0))}}
    assert study.paired(returns, "fql", episodes=50)["tasks"]["d4rl-hopper"]["pql"]["binomial_se"] is None  # not a rate
    assert table["ogbench-t1"]["pql"]["score"] == "success"
    assert study._signed(-1.9e-6, 0) == "+0" and study._signed(-1e-7, 1) == "+0.0"  # float32 noise is no "-0"
    with pytest.raises(ValueError, match="against='no_pde' has no finished run"):
        study.paired(table, "no_pde", episodes=50)
    with pytest.raises(ValueError, match="episodes=0"):
        study.paired(table, "fql", episodes=0)


def test_aggregation_uses_the_seeds_every_task_finished(tmp_path):
    sweep = Sweep(tmp_path)
    runs = _write_results(sweep, {("t1", "pql"): [10.0, 20.0, 30.0], ("t2", "pql"): [40.0]})
    result = study.aggregate(study.collect(sweep, runs), reps=100)
    assert result["per_task"]["ogbench-t1"]["pql"]["seeds"] == [0, 1, 2]
    assert result["across_tasks"]["pql"]["seeds"] == [0]


def test_each_task_has_its_own_iqm_over_its_own_seeds(tmp_path):
    """With one seed in common the across-task row has no interval, and says so; each task's IQM
    uses every seed of that task."""
    sweep = Sweep(tmp_path)
    runs = _write_results(sweep, {("t1", "pql"): [10.0, 20.0, 30.0, 40.0], ("t2", "pql"): [0.0]})
    result = study.aggregate(study.collect(sweep, runs), reps=200)
    cell = result["per_task"]["ogbench-t1"]["pql"]
    assert cell["iqm"] == pytest.approx(25.0) and cell["iqm_ci"][0] < 25.0 < cell["iqm_ci"][1]
    assert "iqm" not in result["per_task"]["ogbench-t2"]["pql"]  # one seed: no IQM of its own
    md = study.to_markdown(result)
    assert "| **IQM [95% CI]** | 5.0 (1 seed, no interval) |" in md and "| PQL (1 seed) | 2 | 5 |" in md
    assert f"| ogbench-t1 | 25.0 [{cell['iqm_ci'][0]:.1f}, {cell['iqm_ci'][1]:.1f}] |" in md and "| ogbench-t2 | – |" in md
    assert "| ogbench-t2 | 0.0 (1 seed) |" in md and "± 0.0" not in md  # one seed has no spread to print
    assert study.write(result, tmp_path / "out" / "t")[-1].stat().st_size > 1000  # the table image: the first table only


def test_aggregation_is_reproducible_whatever_numpy_s_global_state(tmp_path):
    """rliable 1.2 resamples with numpy's global generator, not the random_state it is handed:
    the same table gives the same intervals, and the caller's global state is left as it was."""
    sweep = Sweep(tmp_path)
    runs = _write_results(sweep, {("t1", "pql"): [10.0, 20.0, 30.0, 40.0], ("t2", "pql"): [50.0, 60.0, 70.0, 100.0]})
    table = study.collect(sweep, runs)
    np.random.seed(1)
    first = study.aggregate(table, reps=200)
    after = np.random.random()
    np.random.seed(2)
    assert study.aggregate(table, reps=200) == first
    np.random.seed(1)
    assert np.random.random() == after  # the caller's global state is put back


def test_a_step_evaluated_twice_is_one_curve_point_with_both_evaluations(tmp_path):
    sweep = Sweep(tmp_path)
    runs = _write_results(sweep, {("t1", "fql"): [40.0, 60.0]})
    path = sweep.result_file(runs[1])
    result = json.loads(path.read_text())
    result["eval"].append({"step": 20, "success": 70.0})  # the same weights evaluated again after a resume
    path.write_text(json.dumps(result))
    table = study.collect(sweep, runs)
    assert table["ogbench-t1"]["fql"]["curves"] == [[[10, 20.0], [20, 40.0]], [[10, 30.0], [20, 65.0]]]
    assert study.aggregate(table, reps=100)["across_tasks"]["fql"]["curve"]["step"] == [10, 20]
    assert study.final_score({"eval": result["eval"]}) == 65.0  # no final evaluation: the last curve point


def test_an_evaluation_without_a_score_is_named():
    with pytest.raises(KeyError, match="step 7 has neither"):
        study.score({"step": 7, "return": 1.0})


def test_collecting_a_results_folder_finds_every_run(tmp_path):
    sweep = Sweep(tmp_path)
    runs = _write_results(sweep, {("t1", "fql"): [1.0, 2.0], ("t1", "pql+loss.jacobian_regularizer.weight=0.003"): [3.0],
                                  ("t2", "pql"): [4.0]})
    found = study.collect_dir(sweep.results_dir)
    assert found == study.collect(sweep, runs)
    assert list(found["ogbench-t1"]) == ["pql+loss.jacobian_regularizer.weight=0.003", "fql"]  # PQL's variants first
    other = next(r for r in runs if r.group == "ogbench-t2")
    stored = json.loads(sweep.result_file(other).read_text())
    stored["base"] = ["trainer.steps=40000"]  # as a sweep with settings of its own wrote it
    sweep.result_file(other).write_text(json.dumps(stored))
    assert "ogbench-t2" not in study.collect(sweep, runs)  # not this sweep's settings ...
    assert study.collect_dir(sweep.results_dir)["ogbench-t2"]["pql"]["seeds"] == [0]  # ... but the folder's result
    # a result written before results recorded their settings (no "base") is taken as the run's by any sweep
    assert Sweep(tmp_path, base=("trainer.steps=40000",)).result(runs[0]) is not None
    (sweep.results_dir / "ogbench-t2" / "pql-seed0.json").rename(sweep.results_dir / "ogbench-t2" / "fql-seed0.json")
    with pytest.raises(ValueError, match="holds the result of ogbench-t2/pql-seed0"):
        study.collect_dir(sweep.results_dir)


def test_local_jobs_get_sigint_back_when_this_process_ignores_it():
    """Under nohup or '&', SIGINT is ignored here and would be in submitit's local controller too,
    so job.cancel() could not stop a run; submit's local jobs are spawned with SIGINT restored."""
    import signal
    import subprocess
    import sys

    from torchrl_pql.sweep import _sigint_inheritable

    probe = [sys.executable, "-c", "import signal; print(signal.getsignal(signal.SIGINT) is signal.SIG_IGN)"]
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        assert subprocess.run(probe, capture_output=True, text=True).stdout.strip() == "True"
        with _sigint_inheritable(True):
            assert subprocess.run(probe, capture_output=True, text=True).stdout.strip() == "False"
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN  # restored
        with _sigint_inheritable(False):  # debug and slurm: untouched
            assert subprocess.run(probe, capture_output=True, text=True).stdout.strip() == "True"
    finally:
        signal.signal(signal.SIGINT, previous)


def test_a_signal_outside_training_lets_the_run_finish_and_starts_no_other(tmp_path, monkeypatch):
    """A job's runs train one after another; a SIGTERM during a run's final evaluation (or its data
    loading) must not start the next run, which would train to its end before the job stopped."""
    import os
    import signal

    from torchrl_pql import sweep as sweep_module
    from torchrl_pql.signals import Interrupted

    trained = []

    def train_run(run, sweep, **kwargs):
        trained.append(run.name)
        os.kill(os.getpid(), signal.SIGTERM)  # outside the trainer's handler, as in the final evaluation
        return tmp_path / run.name

    monkeypatch.setattr(sweep_module, "train_run", train_run)
    runs = make_runs(["ogbench:cube-single-play-singletask-task2-v0"], ["pql"], [0, 1])
    with pytest.raises(Interrupted, match="SIGTERM before .*pql-seed1 started"):
        SweepJob()(runs, Sweep(tmp_path))
    assert trained == ["pql-seed0"]
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


class EndedJob(submitit.LocalJob):
    """A local job that has ended, as ``job.result()`` reports it; the first one asked is where a
    SIGTERM reaches the sweep process."""

    def __init__(self, job_id: str, error: str | None, signal_here: bool = False):
        self._job_id, self.error, self.signal_here = job_id, error, signal_here

    def done(self, force_check=False):
        return True

    def result(self):
        if self.signal_here:
            os.kill(os.getpid(), signal.SIGTERM)
        if self.error is not None:
            raise submitit.core.utils.FailedJobError(f"Job (task=0) failed during processing with trace:\n{self.error}")
        return ["result.json"]

    def __del__(self):
        pass


class LingeringJob(EndedJob):
    """Its result is readable while its controller is still exiting: ``done()`` is False ``polls`` times."""

    def __init__(self, job_id: str, polls: int):
        super().__init__(job_id, None)
        self.polls = polls

    def done(self, force_check=False):
        self.polls -= 1
        return self.polls < 0


def test_a_local_sweep_returns_once_its_controllers_have_exited():
    """The sweep used to return as soon as it could read the results, while the run's process and its
    controller were still exiting: a process was left in the group after the sweep had exited."""
    from torchrl_pql.sweep import wait

    job = LingeringJob("1", polls=3)
    assert wait([job]) == [["result.json"]] and job.polls < 0
    job, results = LingeringJob("1", polls=3), []  # off the main thread no signal is handled; the wait is the same
    thread = threading.Thread(target=lambda: results.append(wait([job])))
    thread.start()
    thread.join()
    assert results == [[["result.json"]]] and job.polls < 0
    with pytest.warns(RuntimeWarning, match=r"local job\(s\) 2 still running 0.1 s after their result"):
        assert wait([LingeringJob("2", polls=10**9)], linger_s=0.1) == [["result.json"]]


def test_after_a_signal_a_sweep_reports_stopped_jobs_as_stopped_and_failed_ones_as_failures():
    from torchrl_pql.signals import Interrupted
    from torchrl_pql.sweep import wait

    stopped = "Traceback ...\ntorchrl_pql.signals.Interrupted: SIGTERM at step 7; checkpoint c-7\n"
    with pytest.raises(Interrupted, match=r"SIGTERM: 2 job\(s\) stopped \(job 1: SIGTERM at step 7; checkpoint c-7; job 3: .*\), 1 had finished"):
        wait([EndedJob("1", stopped, signal_here=True), EndedJob("2", None), EndedJob("3", stopped)])
    crash = "Traceback ...\ntorchrl_pql.update.NonFiniteError: loss_qvalue is NaN at step 5\n"
    with pytest.raises(submitit.core.utils.FailedJobError, match="NonFiniteError"):  # not "stopped", not exit 130
        wait([EndedJob("1", stopped, signal_here=True), EndedJob("2", crash)])
    assert wait([EndedJob("1", None, signal_here=True)]) == [["result.json"]]  # it had finished: no interrupt
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def live_in_group(pgid: int) -> list[str]:
    """The processes of group ``pgid`` still running, from /proc: a zombie (dead, for its new parent,
    init, to reap) is not one, and this machine's init reaps them seconds late."""
    live = []
    for stat in pathlib.Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError):
            state, _, group = stat.read_text().rsplit(")", 1)[1].split()[:3]
            if int(group) == pgid and state != "Z":
                live.append(f"{stat.parent.name} {(stat.parent / 'cmdline').read_bytes()[:200]!r}")
    return live


@pytest.mark.slow
@pytest.mark.parametrize("target", ["sweep process", "process group"])
def test_a_signal_stops_a_local_sweep_with_a_checkpoint_and_leaves_no_run_behind(cube, tmp_path, target):
    """``kill <sweep pid>``: submitit's local controllers outlive the sweep process, so the sweep forwards
    the signal and waits. ``kill -- -<pgid>``: each run gets copies of the signal, which must not cost it
    the checkpoint."""
    import os
    import signal
    import subprocess
    import sys

    from test_trainer import wait_for

    argv = [sys.executable, "-m", "torchrl_pql.cli", "sweep", cube, *TINY, "trainer.steps=10000000", "eval.episodes=0",
            "trainer.checkpoint_interval=1000000", "--variants", "pql", "--seeds", "0", "--final-episodes", "0",
            "--cluster", "local", "--sweep-dir", str(tmp_path)]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    run_dir = Sweep(tmp_path).run_dir(make_runs([cube], ["pql"], [0])[0])
    try:
        wait_for(run_dir / "logs" / "scalars" / "train" / "loss_flow.csv", timeout=300)
        if target == "sweep process":
            proc.send_signal(signal.SIGTERM)
        else:
            os.killpg(proc.pid, signal.SIGTERM)
        out, err = proc.communicate(timeout=120)
        controller = re.search(r"job (\d+): SIGTERM at step", err)
        if controller:  # the sweep reaped its controller, which reaped its run, before it exited
            with pytest.raises(ProcessLookupError):
                os.kill(int(controller.group(1)), 0)
        # what the run started (multiprocessing's resource tracker) ends with it, orphaned: within a moment
        deadline = time.monotonic() + 10
        while (left := live_in_group(proc.pid)) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not left, left
    finally:  # a 10^7-step run is not left behind
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    assert proc.returncode == 130, err[-3000:]
    assert "torchrl-pql: interrupted: SIGTERM: 1 job(s) stopped" in err and controller, err[-3000:]
    checkpoints = list((run_dir / "checkpoints").glob("checkpoint-*"))
    assert len(checkpoints) == 1 and int(checkpoints[0].name.split("-")[1]) > 0
