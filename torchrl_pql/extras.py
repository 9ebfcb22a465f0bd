"""The application's optional requirements, by the extra that installs them (as torchrl's own are).

``pip install torchrl_pql`` is the core (the loss, regularizer, sampler, networks, ``make_update``): torch, torchrl,
tensordict and numpy. Each application module calls :func:`require` for its extra before it imports any of it, so a
missing package is one line naming the pip command. setup.cfg's ``extras_require`` lists the same packages
(``tests/test_layout.py`` checks that they agree).
"""
from __future__ import annotations

import importlib.util

# extra -> {import name: pip requirement}
EXTRAS: dict[str, dict[str, str]] = {
    "train": {"hydra": "hydra-core>=1.3", "tqdm": "tqdm", "matplotlib": "matplotlib", "gymnasium": "gymnasium>=1.0"},
    # MuJoCo 4.2 simulates differently from 4.1 (the regenerated OGBench data, the committed test
    # datasets): one minor release for every machine, so that each regenerates the same data
    "ogbench": {"ogbench": "ogbench>=1.2", "mujoco": "mujoco>=4.2,<4.3", "gymnasium": "gymnasium>=1.0"},
    # D4RL's hdf5 files are read by torchrl's D4RLExperienceReplay (tensordict's from_h5)
    "minari": {"minari": "minari[hdf5,hf,gcs]>=0.5", "gymnasium_robotics": "gymnasium-robotics>=1.4", "h5py": "h5py"},
    # rliable 1.2 needs arch < 8, and arch 7 fails to import with pandas 3
    "sweep": {"submitit": "submitit>=1.5", "rliable": "rliable>=1.2", "pandas": "pandas<3", "scipy": "scipy"},
    "wandb": {"wandb": "wandb"},
    "tensorboard": {"tensorboard": "tensorboard"},
    "video": {"imageio": "imageio>=2.30", "imageio_ffmpeg": "imageio-ffmpeg"},
}
EVERYTHING = "all"  # the extra with every one of them: what the CLI's README command installs


class MissingExtra(ImportError):
    """An application module's package is not installed (one line, with the pip command)."""


def require(extra: str, user: str) -> None:
    """Raises :class:`MissingExtra` naming ``user`` (a module or command) and the pip command if a
    package of ``extra`` is not installed; imports nothing."""
    missing = [pip for name, pip in EXTRAS[extra].items() if importlib.util.find_spec(name) is None]
    if missing:
        raise MissingExtra(f"{user} needs {', '.join(missing)}: pip install 'torchrl_pql[{extra}]' "
                           f"(or 'torchrl_pql[{EVERYTHING}]' for the whole application)")


def extra_of(module: str) -> str | None:
    """The extra that installs the top-level package ``module``, if one does."""
    return next((extra for extra, names in EXTRAS.items() if module.split(".")[0] in names), None)
