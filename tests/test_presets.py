"""Presets: every dataset of the paper's Tables 1-3 gets FQL's published settings and PQL's."""
import pytest

from torchrl_pql.config import PQLConfig, apply
from torchrl_pql.data import DatasetError
from torchrl_pql.data.d4rl import parse_d4rl_name
from torchrl_pql.data.ogbench import parse_ogbench_name
from torchrl_pql.presets import PAPER_DATASETS, task_preset

ALL = [(table, paper, name) for table, names in PAPER_DATASETS.items() for paper, name in names.items()]

# FQL's README, per task: (alpha, discount, q_aggregation); None: FQL publishes no alpha.
FQL = {
    "ogbench:antmaze-large-navigate-singletask-v0": (10.0, 0.99, "min"),
    "ogbench:antmaze-giant-navigate-singletask-v0": (10.0, 0.995, "min"),
    "ogbench:humanoidmaze-medium-navigate-singletask-v0": (30.0, 0.995, "mean"),
    "ogbench:humanoidmaze-large-navigate-singletask-v0": (30.0, 0.995, "mean"),
    "ogbench:antsoccer-arena-navigate-singletask-v0": (10.0, 0.995, "mean"),
    "ogbench:cube-single-play-singletask-v0": (300.0, 0.99, "mean"),
    "ogbench:cube-double-play-singletask-v0": (300.0, 0.99, "mean"),
    "ogbench:scene-play-singletask-v0": (300.0, 0.99, "mean"),
    "ogbench:puzzle-3x3-play-singletask-v0": (1000.0, 0.99, "mean"),
    "ogbench:puzzle-4x4-play-singletask-v0": (1000.0, 0.99, "mean"),
    **{f"minari:D4RL/{env}/{level}-v2": (alpha, 0.99, "min") for env, level, alpha in [
        ("pen", "human", 10000.0), ("pen", "cloned", 10000.0), ("pen", "expert", 3000.0),
        ("door", "human", 30000.0), ("door", "cloned", 30000.0), ("door", "expert", 30000.0),
        ("hammer", "human", 30000.0), ("hammer", "cloned", 10000.0), ("hammer", "expert", 30000.0),
        ("relocate", "human", 10000.0), ("relocate", "cloned", 30000.0), ("relocate", "expert", 30000.0)]},
}


def test_the_tables_are_complete():
    assert [len(names) for names in PAPER_DATASETS.values()] == [9, 12, 10]
    assert all(name is not None for _, _, name in ALL)  # every dataset of Tables 1-3 has a name that loads it
    # Table 1 is D4RL's own gym-mujoco files, by D4RL's names
    assert PAPER_DATASETS["Table 1 (D4RL Gym-MuJoCo)"] == {
        f"{env}-{level}-v2": f"d4rl:{env}-{level}-v2"
        for env in ("halfcheetah", "hopper", "walker2d") for level in ("medium-expert", "medium", "medium-replay")
    }
    for name in PAPER_DATASETS["Table 1 (D4RL Gym-MuJoCo)"].values():
        parse_d4rl_name(name[len("d4rl:"):])  # a name the d4rl: loader accepts; raises otherwise


@pytest.mark.parametrize("table,paper,name", ALL, ids=lambda v: str(v))
def test_every_paper_dataset_resolves_to_a_preset(table, paper, name):
    preset = task_preset(name)
    assert preset, f"{paper}: {name} has no preset"
    cfg = apply(PQLConfig(), preset)
    # PQL's lambda and Beta alpha (paper Appendix E.3: for all main experiments)
    assert cfg.loss.jacobian_regularizer.weight == 0.015 and cfg.loss.time_sampler.alpha == 3.0
    assert cfg.trainer.steps == (1_000_000 if name.startswith("ogbench:") else 500_000)  # paper Table 7
    if name in FQL:
        assert (cfg.loss.alpha, cfg.loss.gamma, cfg.loss.q_aggregation) == FQL[name]
    else:  # gym-mujoco: FQL's recommendation without a published alpha
        assert name.startswith("d4rl:") and cfg.loss.normalize_q_loss
    if name.startswith("ogbench:"):
        parse_ogbench_name(name[len("ogbench:"):])  # an official name; raises otherwise


def test_presets_follow_the_resolved_name():
    # A name resolves before presets apply: the default task and a stitch dataset match too.
    assert task_preset("ogbench:antmaze-giant-stitch-singletask-task3-v0") == {"loss.alpha": 10.0, "loss.q_aggregation": "min", "loss.gamma": 0.995}
    assert task_preset("minari:D4RL/antmaze/large-diverse-v1")["loss.alpha"] == 3.0
    assert task_preset("ogbench:pointmaze-large-navigate-singletask-v0") == {}
    # every D4RL gym-mujoco level, and Minari's re-collection, take the gym-mujoco settings
    gym_mujoco = {"loss.normalize_q_loss": True, "trainer.steps": 500_000}
    assert task_preset("d4rl:walker2d-random-v2") == task_preset("minari:mujoco/hopper/medium-v0") == gym_mujoco
    with pytest.raises(DatasetError):
        parse_ogbench_name("antsoccer-giant-navigate-singletask-v0")
