"""Where the shipped config files are: one lookup for the emulator, the controller, the demo and the experiments.

The repository keeps them in the top-level ``config/``; a wheel carries the same tree as ``plant_emulator/_data``
(pyproject's ``package-dir``), because a wheel has no source tree to climb up to. An editable install and a source
checkout have no ``_data``, so the lookup falls back to ``config/`` beside the package.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from phplc.version import package_version

__all__ = ["config_dir", "config_path", "package_version"]


def config_dir() -> Path:
    """The shipped config directory as a real filesystem path (both install kinds unpack to files)."""
    packaged = files("plant_emulator") / "_data"
    if packaged.is_dir():
        return Path(str(packaged))
    return Path(__file__).resolve().parent.parent / "config"


def config_path(relative: str) -> Path:
    """A shipped config file, e.g. ``config_path("plants/pilot.toml")`` or ``config_path("experiments/step.toml")``."""
    return config_dir() / relative
