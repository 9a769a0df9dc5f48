"""The hash of the shipped experiments' outputs, for "behaviour unchanged" across a refactor.

Runs every scenario of ``config/experiments/`` (``--short`` by default) through ``phplc experiment`` and hashes,
per experiment, what the controller and the plant computed: every /scan record of every run's MCAP without the
wall-clock fields (latency, execution time, missed and overrun counts), and the scored metrics and targets of
``metrics.json`` without the runs' wall time. Prints JSON: one hash per experiment and one over all of them.
``--records-only``: the /scan records alone, for a change that adds metrics or moves targets but must not move
what the controller did.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from phplc.log.reader import iter_messages  # noqa: E402

#: Fields that measure the host, not the control (they differ from run to run): in /scan, and in metrics.json.
WALL_FIELDS = ("lat_ms", "exec_ms", "missed", "overruns")
WALL_METRICS = ("wall_s",)


def _without(obj: object, keys: tuple[str, ...]) -> object:
    if isinstance(obj, dict):
        return {k: _without(v, keys) for k, v in obj.items() if k not in keys}
    if isinstance(obj, list):
        return [_without(v, keys) for v in obj]
    return obj


def _canonical(obj: object) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=True).encode()


def hash_run(out: Path, records_only: bool = False) -> str:
    h = hashlib.sha256()
    for mcap in sorted(out.glob("*.mcap")):
        h.update(mcap.name.encode())
        for msg in iter_messages(mcap, "/scan"):
            rec = {k: v for k, v in msg.data.items() if k not in WALL_FIELDS}
            h.update(_canonical(rec))
    if records_only:
        return h.hexdigest()
    metrics = json.loads((out / "metrics.json").read_text())
    h.update(_canonical(_without({"metrics": metrics["metrics"], "targets": metrics["targets"]}, WALL_METRICS)))
    return h.hexdigest()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="full-length runs instead of --short")
    ap.add_argument("--records-only", action="store_true", help="hash the /scan records alone, not the metrics")
    ap.add_argument("--only", nargs="*", help="experiment names (default: all of config/experiments/)")
    args = ap.parse_args()
    names = args.only or sorted(p.stem for p in (ROOT / "config" / "experiments").glob("*.toml"))
    phplc = Path(sys.executable).with_name("phplc")
    result: dict[str, str] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            out = Path(tmp) / name
            cmd = [str(phplc), "experiment", name, "--out", str(out), *([] if args.full else ["--short"])]
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=3600)
            result[name] = hash_run(out, args.records_only)
    total = hashlib.sha256("".join(result[n] for n in names).encode()).hexdigest()
    doc = {"experiments": result, "all": total, "short": not args.full, "records_only": args.records_only}
    print(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
