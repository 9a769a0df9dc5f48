"""``phplc replay --verify``: every logged scan re-executed on a fresh controller, all outputs compared bit for bit.

Every /scan message holds the control program's inputs and everything it computed, and every file carries the
effective config, so a log can be executed again: that is the promise of the functional core, checked on real data.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final

from ..config import Config
from ..engine.controller import Controller
from ..log.recorder import encode_json
from ..log.scanrecord import inputs_from_record, output_fields
from ..log.topics import CONFIG_ATTACHMENT
from ..version import package_version
from .log import Log

_MISSING: Final = "<missing from the log>"


@dataclass(frozen=True)
class Divergence:
    """The first scan whose recomputed outputs differ from the logged ones (or where the log breaks off)."""

    scan: int
    t: float | None
    field: str
    logged: Any
    recomputed: Any
    reason: str = "recomputed value differs from the logged one"


@dataclass(frozen=True)
class VerifyResult:
    scans_verified: int  # scans whose every output reproduced, in order from scan 0
    divergence: Divergence | None
    config_source: str
    notes: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return self.divergence is None

    def to_json(self) -> dict[str, Any]:
        d = self.divergence
        return {
            "action": "verify",
            "ok": self.ok,
            "scans_verified": self.scans_verified,
            "config": self.config_source,
            "notes": list(self.notes),
            "divergence": None
            if d is None
            else {
                "scan": d.scan,
                "t": d.t,
                "field": d.field,
                "logged": d.logged,
                "recomputed": d.recomputed,
                "reason": d.reason,
            },
        }


def _first_difference(computed: dict[str, Any], rec: dict[str, Any]) -> tuple[str, Any, Any]:
    """The first output field whose JSON text differs (so -0.0 vs 0.0 and 1 vs 1.0 count as differences); an
    absent field and null are both a missing value, as the recorder writes them."""
    for key, value in computed.items():
        if encode_json({key: value}) != encode_json({key: rec.get(key)}):
            return key, rec.get(key, _MISSING), value
    raise AssertionError("the encodings differ but no field does")  # pragma: no cover


def verify(log: Log, config: Config | None = None, *, config_source: str | None = None) -> VerifyResult:
    """Re-execute every logged scan on a fresh controller and compare all outputs bit for bit.

    ``config``: run with this config instead of the logged one (does this config reproduce the log?). The
    comparison is on the JSON encodings the recorder writes, so NaN→null is handled exactly as on the way in and
    any float that is not the identical double fails (an absent field and null both mean a missing value). The
    log must hold every scan from 0: a dropped record leaves the controller's state unknowable past it, so a gap
    is a failure, not a skip. Logs of older versions (log times from 0, PID terms as lists, nulls) are read
    through :func:`phplc.log.scanrecord.upgrade_record` and verify the same way.
    """
    notes: list[str] = []
    if config is None:
        cfg = log.config()
        source = f"logged {CONFIG_ATTACHMENT}"
        logged_sha = log.info.get("config_sha256")
        if logged_sha and logged_sha != cfg.sha256():
            notes.append(
                f"config hash {cfg.sha256()[:12]} differs from the logged {logged_sha[:12]}: the config model has "
                "changed since recording (new fields or defaults)"
            )
    else:
        cfg = config
        source = config_source or "given config"
    ours = package_version()
    if log.info.get("version") and log.info["version"] != ours:
        notes.append(f"recorded with phplc {log.info['version']}, re-run with phplc {ours}")
    controller = Controller(cfg)
    expected = 0
    for rec in log.scans():
        n = rec.get("scan")
        t = rec.get("t")
        t_f = float(t) if isinstance(t, int | float) else None
        if not isinstance(n, int) or n != expected:
            if isinstance(n, int) and n > expected:
                what = f"scan {expected}" if n == expected + 1 else f"scans {expected}..{n - 1}"
                reason = (
                    f"{what} missing from the log (dropped records, or a later file of a rotated run): the "
                    "controller's state past the gap cannot be reproduced"
                )
            else:
                reason = f"scan number {n!r} where {expected} was due (records out of order, or two runs in one log)"
            return VerifyResult(expected, Divergence(expected, t_f, "scan", n, expected, reason), source, tuple(notes))
        try:
            x = inputs_from_record(rec)
        except (KeyError, TypeError, ValueError) as exc:
            div = Divergence(n, t_f, "x", rec.get("x"), None, f"inputs cannot be rebuilt: {type(exc).__name__}: {exc}")
            return VerifyResult(expected, div, source, tuple(notes))
        computed = output_fields(controller.step(x))
        got = encode_json(computed)
        if got == encode_json({k: rec.get(k) for k in computed}):
            expected += 1
            continue
        key, logged, recomputed = _first_difference(computed, rec)
        return VerifyResult(expected, Divergence(n, t_f, key, logged, recomputed), source, tuple(notes))
    return VerifyResult(expected, None, source, tuple(notes))
