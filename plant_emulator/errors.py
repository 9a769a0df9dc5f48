"""The config-error type, for the emulator's modules: phplc's (``phplc.errors``), the same class, so an
``except ConfigError`` on either side catches what the other raises.

The emulator may import phplc; phplc never imports the emulator (tests/test_imports.py).
"""

from __future__ import annotations

from phplc.errors import ConfigError, read_toml

__all__ = ["ConfigError", "read_toml"]
