"""``make bench``: every benchmark, medians of repeated runs, written flat to bench/results.json and printed."""

from __future__ import annotations

import json
import platform
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import bench_chemistry  # noqa: E402
import bench_control  # noqa: E402
import bench_emulator  # noqa: E402
import bench_fuzzy  # noqa: E402
import bench_live  # noqa: E402
import bench_opcua  # noqa: E402
import bench_plant  # noqa: E402
import bench_record  # noqa: E402
import bench_scan  # noqa: E402


def main() -> int:
    quick = "--quick" in sys.argv
    results: dict[str, float | str] = {"quick": str(quick), "python": platform.python_version()}
    for module in (
        bench_chemistry,
        bench_control,
        bench_plant,
        bench_fuzzy,
        bench_record,
        bench_emulator,
        bench_scan,
        bench_opcua,
        bench_live,
    ):
        results.update(module.run(quick))
    out = HERE / ("results-quick.json" if quick else "results.json")
    out.write_text(json.dumps(results, indent=2) + "\n")
    width = max(len(k) for k in results)
    for key, value in results.items():
        print(f"{key:{width}}  {value:.4g}" if isinstance(value, float) else f"{key:{width}}  {value}")
    print(f"written to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
