"""A config's data written back as TOML, with a comment above any key that has one (``phplc commission``).

The project reads TOML with the standard library's ``tomllib``, which has no writer, and the config's data is
plain (tables, arrays of tables, scalars, arrays of scalars): this is that writer, no more. ``None`` is left out
(TOML has no null: the key's default applies, which the caller checks by reloading what was written).
"""

from __future__ import annotations

import json
import math
import textwrap
from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["render_toml"]

Comments = Mapping[tuple[str, ...], str]
WIDTH = 118
"""Comments are wrapped to this many characters (the project's line length)."""


def render_toml(data: Mapping[str, Any], comments: Comments, header: Sequence[str] = ()) -> str:
    """``data`` as a TOML document; ``comments[path]`` goes above the key or table at ``path``."""
    lines = [f"# {h}" if h else "#" for h in header]
    _table(lines, (), data, comments)
    return "\n".join(lines).strip("\n") + "\n"


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, Mapping) for x in v)


def _comment(lines: list[str], path: tuple[str, ...], comments: Comments) -> None:
    text = comments.get(path)
    if text:
        lines.extend(f"# {line}" for para in text.splitlines() for line in textwrap.wrap(para, WIDTH - 2) or [""])


def _table(lines: list[str], path: tuple[str, ...], data: Mapping[str, Any], comments: Comments) -> None:
    scalars = [
        (k, v) for k, v in data.items() if v is not None and not isinstance(v, Mapping) and not _is_table_array(v)
    ]
    for k, v in scalars:
        _comment(lines, (*path, k), comments)
        lines.append(f"{_key(k)} = {_value(v)}")
    for k, v in data.items():
        sub = (*path, k)
        if isinstance(v, Mapping):
            lines.append("")
            _comment(lines, sub, comments)
            lines.append(f"[{'.'.join(_key(p) for p in sub)}]")
            _table(lines, sub, v, comments)
        elif _is_table_array(v):
            for item in v:
                lines.append("")
                lines.append(f"[[{'.'.join(_key(p) for p in sub)}]]")
                _table(lines, sub, item, comments)


def _key(k: str) -> str:
    return k if k and all(c.isalnum() or c in "_-" for c in k) and k.isascii() else json.dumps(k)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a JSON string is a TOML basic string
    if isinstance(v, list | tuple):
        if any(x is None for x in v):
            raise ValueError(f"a TOML array cannot hold None: {v!r}")
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items() if x is not None) + " }"
    raise TypeError(f"no TOML form for {type(v).__name__}: {v!r}")
