"""Per-task settings, as data: FQL's published values (its README) plus PQL's.

Each entry is ``(glob pattern over the dataset name, overrides)``, overrides keyed by dotted config paths
(``torchrl_pql.config``); every matching entry applies, in order, so later, more specific entries win. Dataset names are
the resolved ones: ``ogbench:<singletask name>``, ``minari:<id>`` or ``d4rl:<name>``. :data:`PAPER_DATASETS` lists every
dataset of the paper's Tables 1-3 by the name that loads it.
"""
from __future__ import annotations

from fnmatch import fnmatch

# PQL's own settings are the config's defaults and hold for every task: lambda = 0.015 and Beta(3, 3) time sampling
# (paper Appendix E.3 and Table 7: "we selected lambda = 0.015 / alpha = 3.0 for all main experiments"); 1M gradient
# steps, 500k on D4RL (Table 7). FQL publishes navigate settings for OGBench locomotion; its stitch and explore
# datasets, and the noisy manipulation ones, take the same (the patterns cover them).

TASK_PRESETS: list[tuple[str, dict]] = [
    # OGBench (FQL README); discount 0.995 for antmaze-giant, humanoidmaze, antsoccer (paper Table 7)
    ("ogbench:antmaze-*", {"loss.alpha": 10.0, "loss.q_aggregation": "min"}),
    ("ogbench:antmaze-giant-*", {"loss.gamma": 0.995}),
    ("ogbench:humanoidmaze-*", {"loss.alpha": 30.0, "loss.gamma": 0.995}),
    ("ogbench:antsoccer-*", {"loss.alpha": 10.0, "loss.gamma": 0.995}),
    ("ogbench:cube-single-*", {"loss.alpha": 300.0}),
    ("ogbench:cube-double-*", {"loss.alpha": 300.0}),
    ("ogbench:scene-*", {"loss.alpha": 300.0}),
    ("ogbench:puzzle-3x3-*", {"loss.alpha": 1000.0}),
    ("ogbench:puzzle-4x4-*", {"loss.alpha": 1000.0}),
    # D4RL through Minari: 500k gradient steps (paper Table 7)
    ("minari:D4RL/*", {"trainer.steps": 500_000}),
    ("minari:D4RL/antmaze/*", {"loss.alpha": 10.0}),
    ("minari:D4RL/antmaze/large-*", {"loss.alpha": 3.0}),
    # Adroit: q_aggregation min, alpha per task
    ("minari:D4RL/pen/*", {"loss.q_aggregation": "min"}),
    ("minari:D4RL/door/*", {"loss.q_aggregation": "min", "loss.alpha": 30000.0}),
    ("minari:D4RL/hammer/*", {"loss.q_aggregation": "min"}),
    ("minari:D4RL/relocate/*", {"loss.q_aggregation": "min"}),
    ("minari:D4RL/pen/human-*", {"loss.alpha": 10000.0}),
    ("minari:D4RL/pen/cloned-*", {"loss.alpha": 10000.0}),
    ("minari:D4RL/pen/expert-*", {"loss.alpha": 3000.0}),
    ("minari:D4RL/hammer/human-*", {"loss.alpha": 30000.0}),
    ("minari:D4RL/hammer/expert-*", {"loss.alpha": 30000.0}),
    ("minari:D4RL/hammer/cloned-*", {"loss.alpha": 10000.0}),
    ("minari:D4RL/relocate/human-*", {"loss.alpha": 10000.0}),
    ("minari:D4RL/relocate/cloned-*", {"loss.alpha": 30000.0}),
    ("minari:D4RL/relocate/expert-*", {"loss.alpha": 30000.0}),
    # Gym-MuJoCo (D4RL's files, and Minari's mujoco/ namespace): FQL publishes no alpha; its README
    # recommends normalize_q_loss and a search over alpha in {0.03, 0.1, 0.3, 1, 3, 10}. 500k steps (D4RL).
    ("d4rl:*", {"loss.normalize_q_loss": True, "trainer.steps": 500_000}),
    ("minari:mujoco/*", {"loss.normalize_q_loss": True, "trainer.steps": 500_000}),
]

# Paper's name -> the dataset name that loads it. Table 1 is D4RL's own gym-mujoco files (d4rl:<name>): Minari does not
# carry them (its mujoco/<env>/medium-v0 is a re-collection on the v5 environments, not the same data).
PAPER_DATASETS: dict[str, dict[str, str]] = {
    "Table 1 (D4RL Gym-MuJoCo)": {
        f"{env}-{level}-v2": f"d4rl:{env}-{level}-v2"
        for env in ("halfcheetah", "hopper", "walker2d") for level in ("medium-expert", "medium", "medium-replay")
    },
    "Table 2 (D4RL Adroit)": {
        f"{env}-{level}-v1": f"minari:D4RL/{env}/{level}-v2"
        for env in ("pen", "door", "hammer", "relocate") for level in ("human", "cloned", "expert")
    },
    "Table 3 (OGBench)": {
        name: f"ogbench:{name}"
        for name in (
            "antmaze-large-navigate-singletask-v0", "antmaze-giant-navigate-singletask-v0",
            "humanoidmaze-medium-navigate-singletask-v0", "humanoidmaze-large-navigate-singletask-v0",
            "antsoccer-arena-navigate-singletask-v0", "cube-single-play-singletask-v0",
            "cube-double-play-singletask-v0", "scene-play-singletask-v0",
            "puzzle-3x3-play-singletask-v0", "puzzle-4x4-play-singletask-v0",
        )
    },
}


def task_preset(dataset_name: str) -> dict:
    """The merged overrides of every preset matching ``dataset_name``."""
    return {key: value for pattern, overrides in TASK_PRESETS if fnmatch(dataset_name, pattern) for key, value in overrides.items()}


# The embedded default (`torchrl-pql train` with no dataset): EMBEDDED_EPISODES episodes of OGBench's cube-single play
# procedure, then these settings on top of the cube preset; sized for 2 CPU cores (benchmarks/README.md).
EMBEDDED_ENV = "cube-single"
EMBEDDED_EPISODES = 150
EMBEDDED_DEFAULT: dict = {
    "networks.hidden_sizes": [128, 128],
    "trainer.steps": 30_000,
    "eval.interval": 10_000,
    "eval.episodes": 25,
    "trainer.checkpoint_interval": 10_000,
    "logger.interval": 500,
    "trainer.compile": True,
}
