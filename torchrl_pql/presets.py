"""Per-task settings, as data: FQL's published values (its README) plus PQL's.

Each entry is ``(glob pattern over the dataset name, overrides)``; every
matching entry applies, in order, so later, more specific entries win.
Dataset names are the resolved ones: ``ogbench:<singletask name>`` or
``minari:<id>``.
"""
from __future__ import annotations

from fnmatch import fnmatch

# PQL's own settings (lambda = 0.015, Beta(3, 3); paper Table 7) are TrainConfig's defaults.

TASK_PRESETS: list[tuple[str, dict]] = [
    # OGBench (FQL README)
    ("ogbench:antmaze-*", {"alpha": 10.0, "q_aggregation": "min"}),
    ("ogbench:antmaze-giant-*", {"discount": 0.995}),
    ("ogbench:humanoidmaze-*", {"alpha": 30.0, "discount": 0.995}),
    ("ogbench:antsoccer-*", {"alpha": 10.0, "discount": 0.995}),
    ("ogbench:cube-single-*", {"alpha": 300.0}),
    ("ogbench:cube-double-*", {"alpha": 300.0}),
    ("ogbench:scene-*", {"alpha": 300.0}),
    ("ogbench:puzzle-3x3-*", {"alpha": 1000.0}),
    ("ogbench:puzzle-4x4-*", {"alpha": 1000.0}),
    # D4RL through Minari: 500k gradient steps (paper Table 7)
    ("minari:D4RL/*", {"steps": 500_000}),
    ("minari:D4RL/antmaze/*", {"alpha": 10.0}),
    ("minari:D4RL/antmaze/large-*", {"alpha": 3.0}),
    # Adroit: q_aggregation min, alpha per task
    ("minari:D4RL/pen/*", {"q_aggregation": "min"}),
    ("minari:D4RL/door/*", {"q_aggregation": "min", "alpha": 30000.0}),
    ("minari:D4RL/hammer/*", {"q_aggregation": "min"}),
    ("minari:D4RL/relocate/*", {"q_aggregation": "min"}),
    ("minari:D4RL/pen/human-*", {"alpha": 10000.0}),
    ("minari:D4RL/pen/cloned-*", {"alpha": 10000.0}),
    ("minari:D4RL/pen/expert-*", {"alpha": 3000.0}),
    ("minari:D4RL/hammer/human-*", {"alpha": 30000.0}),
    ("minari:D4RL/hammer/expert-*", {"alpha": 30000.0}),
    ("minari:D4RL/hammer/cloned-*", {"alpha": 10000.0}),
    ("minari:D4RL/relocate/human-*", {"alpha": 10000.0}),
    ("minari:D4RL/relocate/cloned-*", {"alpha": 30000.0}),
    ("minari:D4RL/relocate/expert-*", {"alpha": 30000.0}),
    # D4RL gym-mujoco: FQL publishes no alpha; its README recommends normalize_q_loss
    # and a search over alpha in {0.03, 0.1, 0.3, 1, 3, 10}.
    ("minari:mujoco/*", {"normalize_q_loss": True}),
    ("minari:D4RL/halfcheetah/*", {"normalize_q_loss": True}),
    ("minari:D4RL/hopper/*", {"normalize_q_loss": True}),
    ("minari:D4RL/walker2d/*", {"normalize_q_loss": True}),
]


def task_preset(dataset_name: str) -> dict:
    """The merged overrides of every preset matching ``dataset_name``."""
    merged: dict = {}
    for pattern, overrides in TASK_PRESETS:
        if fnmatch(dataset_name, pattern):
            merged.update(overrides)
    return merged
