"""Config: shipped files are valid, every error class gives a one-line message with its key path, exit 2."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import pytest

from phplc.config import ConfigError, load_config, parse_config

from .conftest import EMULATOR_TOML, ROOT


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "phplc.cli", *args], capture_output=True, text=True, cwd=ROOT, timeout=60
    )


@pytest.mark.parametrize("name", sorted(p.name for p in (ROOT / "config").glob("*.toml")))
def test_shipped_configs_are_valid(name: str) -> None:
    cfg = load_config(ROOT / "config" / name)
    assert cfg.strategy.kind == "hybrid"
    out = run_cli("check-config", str(ROOT / "config" / name))
    assert out.returncode == 0, out.stderr
    assert "strategy hybrid" in out.stdout
    servo = "stem servo acid 2.0 s against actuator lags 48.1/38.5 s" in out.stdout
    assert servo == (cfg.valves.acid.servo_s > 0.0) == (name in ("pilot-ideal-tuned.toml", "pilot-servo.toml"))


def test_plc_example_is_realistic() -> None:
    cfg = load_config(ROOT / "config" / "plc-example.toml")
    assert len(cfg.devices) == 2
    assert cfg.tag("AT220_pH").type == "int16"
    assert cfg.tag("CV200_cmd").word_order == "little" and cfg.tag("CV200_cmd").type == "float32"


@pytest.mark.parametrize(
    ("config_name", "plant"),
    [
        ("emulator.toml", "pilot"),
        ("pilot-ideal.toml", "pilot-ideal"),
        ("pilot-ideal-tuned.toml", "pilot-ideal"),
        ("pilot-servo.toml", "pilot"),
        ("henson-seborg.toml", "henson-seborg"),
    ],
)
def test_emulator_config_agrees_with_the_emulator_register_map(config_name: str, plant: str) -> None:
    """The emulator's map (`plant-emulator registers --plant P --json`) is the source of truth for the controller
    configs that drive it. A float32 output may carry a unit conversion (controller % onto a flow command in the
    register's units): then its 0–100 % must land inside the register's limits."""
    out = subprocess.run(
        [sys.executable, "-m", "plant_emulator.cli", "registers", "--plant", plant, "--json"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
        check=True,
    ).stdout
    doc = json.loads(out)
    emulator = {r["name"]: r for r in doc["registers"]}
    cfg = load_config(ROOT / "config" / config_name)
    assert cfg.devices[0].unit_id == doc["unit_id"]
    outputs = {cfg.bindings.acid_valve, cfg.bindings.base_valve} - {None}
    for tag in cfg.tags:
        reg = emulator.get(tag.name)
        assert reg is not None, f"{tag.name} is not in the emulator's map"
        assert (tag.table, tag.address, tag.type, tag.word_order) == (
            reg["table"],
            reg["address"],
            reg["type"],
            reg["word_order"],
        ), tag.name
        if tag.name in outputs and tag.type == "float32" and (tag.scale, tag.offset) != (1.0, 0.0):
            lo, hi = ((pct - tag.offset) / tag.scale for pct in (0.0, 100.0))
            assert reg["min"] <= min(lo, hi) and max(lo, hi) <= reg["max"], tag.name
        else:
            assert (tag.scale, tag.offset) == (reg["scale"], reg["offset"]), tag.name
        if tag.table == "holding":
            assert reg["access"] == "rw"
    assert outputs and all(cfg.tag(name).table == "holding" for name in outputs)
    # FC 23 reads the input tags from the emulator's read-only holding mirror: where the config says it is
    dev = cfg.devices[0]
    assert dev.read_write_multiple and dev.input_mirror is not None, "every config that talks to the emulator"
    for tag in cfg.tags:
        if tag.table != "input":
            continue
        mirror = emulator[tag.name + "_mirror"]
        assert (mirror["table"], mirror["address"], mirror["type"], mirror["word_order"], mirror["access"]) == (
            "holding",
            dev.input_mirror + tag.address,
            tag.type,
            tag.word_order,
            "r",
        ), tag.name
        assert mirror["mirror_of"] == tag.name


def base() -> dict[str, Any]:
    return tomllib.loads(EMULATOR_TOML.read_text())


def patched(path: str, value: Any) -> dict[str, Any]:
    data = base()
    node: Any = data
    keys = path.split(".")
    for k in keys[:-1]:
        node = node[int(k)] if k.isdigit() else node.setdefault(k, {})
    last = keys[-1]
    if last.isdigit():
        node[int(last)] = value
    else:
        node[last] = value
    return data


def without_tag(name: str) -> dict[str, Any]:
    data = base()
    data["tags"] = [t for t in data["tags"] if t["name"] != name]
    return data


ERROR_CASES = [
    ("wrong type", patched("scan.period_s", "fast"), "scan.period_s"),
    ("missing tag", without_tag("ph"), "bindings.ph: unknown tag 'ph'"),
    ("overlapping registers", patched("tags.1.address", 1), "tags.1.address"),
    ("unknown strategy", patched("strategy.kind", "neural"), "strategy.kind"),
    ("PID limits reversed", patched("flow_loops.acid", {"out_min": 100.0, "out_max": 0.0}), "flow_loops.acid"),
    ("setpoint limits outside 0-14", patched("setpoint.max", 15.0), "setpoint.max"),
    (
        "fuzzy sets leave the universe uncovered",
        patched(
            "fuzzy.input",
            {"universe": [-5.0, 5.0], "sets": [{"name": "N", "kind": "triangle", "params": [-5.0, -2.5, 0.0]}]},
        ),
        "fuzzy",
    ),
    ("unknown device", patched("tags.0.device", "nowhere"), "tags.0.device: unknown device"),
    ("negative gain", patched("flow_loops.base", {"kp": -1.0}), "flow_loops.base.kp"),
    ("unknown key", patched("scan.perod_s", 0.1), "scan.perod_s"),
    ("lockstep without device", patched("scan.lockstep", {"device": "plc"}), "scan.lockstep.device"),
    ("output bound to an input", patched("bindings.acid_valve", "ph"), "bindings.acid_valve"),
]


@pytest.mark.parametrize(("label", "data", "needle"), ERROR_CASES, ids=[c[0] for c in ERROR_CASES])
def test_config_errors_name_the_key_path(label: str, data: dict[str, Any], needle: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(data, "x.toml")
    assert any(needle in p for p in info.value.problems), info.value.problems


CLI_CASES = [
    ("wrong type", "period_s = 0.1", 'period_s = "fast"', "scan.period_s"),
    ("missing tag", 'ph = "ph"', 'ph = "ph_typo"', "bindings.ph: unknown tag 'ph_typo'"),
    ("overlapping registers", "address = 2\n", "address = 1\n", "overlaps"),
    ("unknown strategy", 'kind = "hybrid"', 'kind = "neural"', "strategy.kind"),
    ("setpoint limits outside 0-14", "max = 12.0", "max = 15.0", "setpoint.max"),
]


@pytest.mark.parametrize(("label", "old", "new", "needle"), CLI_CASES, ids=[c[0] for c in CLI_CASES])
def test_check_config_cli_exit_2_one_line_per_error(
    tmp_path: Path, label: str, old: str, new: str, needle: str
) -> None:
    text = EMULATOR_TOML.read_text()
    assert old in text
    path = tmp_path / "bad.toml"
    path.write_text(text.replace(old, new, 1))
    out = run_cli("check-config", str(path))
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert lines and all(line.startswith(f"{path}: ") for line in lines)
    assert any(needle in line for line in lines), lines


def test_unreadable_and_malformed_files(tmp_path: Path) -> None:
    out = run_cli("check-config", str(tmp_path / "missing.toml"))
    assert out.returncode == 2 and "cannot read" in out.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("[scan\nperiod_s = 1")
    out = run_cli("check-config", str(bad))
    assert out.returncode == 2 and "TOML syntax" in out.stderr
