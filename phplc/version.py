"""The installed distribution's version, for ``--version``, the logs' metadata and replay's notes.

Both packages ship in one wheel (distribution ``phplc``), so there is one look-up of it; the emulator takes it from
here (``plant_emulator.resources``), since the controller runs without the emulator.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version


def package_version() -> str:
    """The installed distribution's version: both commands' ``--version``, the logs' metadata, replay's notes."""
    try:
        return version("phplc")
    except PackageNotFoundError:  # a source tree on sys.path, never installed
        return "0+unknown"
