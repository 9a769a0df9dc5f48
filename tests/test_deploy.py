"""The systemd units and the installer: systemd-analyze verify and security, the ExecStart command lines, the
hardening's effect on the controller (W^X memory, the system call filter), and an install into a scratch root.

``systemd-analyze verify`` insists that ExecStart binaries exist, so the fast checks verify copies of the units
whose ``/opt/phplc/venv/bin/`` is rewritten to a scratch directory of stand-in executables; the install test
verifies the installed units against the real entry points in its scratch root.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from phplc.cli.main import build_parser as phplc_parser
from plant_emulator.cli import build_parser as emulator_parser

from .conftest import ROOT

DEPLOY = ROOT / "deploy"
UNITS = ("phplc@.service", "plant-emulator.service")
VENV_BIN = "/opt/phplc/venv/bin/"
ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed")


def unit_settings(path: Path) -> dict[str, list[str]]:
    """key -> values in file order (systemd allows repeated keys), sections flattened."""
    out: dict[str, list[str]] = {}
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";", "[")):
            continue
        key, _, value = line.partition("=")
        out.setdefault(key.strip(), []).append(value.strip())
    return out


def doc_ini_block(heading: str) -> str:
    """The first ```ini block under a heading of docs/deploy.md (so the documented drop-ins are checked too)."""
    text = (ROOT / "docs" / "deploy.md").read_text()
    section = text.split(f"## {heading}", 1)[1]
    match = re.search(r"```ini\n(.*?)```", section, re.S)
    assert match, heading
    return match.group(1)


def unit_dir(tmp_path: Path, bin_dir: Path | None = None) -> Path:
    """Copies of the units pointing at ``bin_dir`` (stand-ins by default), plus the documented drop-ins."""
    d = tmp_path / "units"
    d.mkdir()
    if bin_dir is None:
        bin_dir = tmp_path / "bin"
        bin_dir.mkdir()
        for name in ("phplc", "plant-emulator"):
            stub = bin_dir / name
            stub.write_text("#!/bin/sh\nexit 0\n")
            stub.chmod(0o755)
    for unit in UNITS:
        (d / unit).write_text((DEPLOY / unit).read_text().replace(VENV_BIN, f"{bin_dir}/"))
    for instance, heading in (("rt", "Optional: real-time priority"), ("allowlist", "Hardening")):
        drop = d / f"phplc@{instance}.service.d"
        drop.mkdir()
        (drop / "site.conf").write_text(doc_ini_block(heading))
    return d


def verify(units: Path, *names: str) -> subprocess.CompletedProcess[str]:
    assert ANALYZE is not None
    return subprocess.run(
        [ANALYZE, "verify", "--recursive-errors=yes", "--man=no", *names],
        env={**os.environ, "SYSTEMD_UNIT_PATH": f"{units}:", "SYSTEMD_LOG_COLOR": "0"},
        capture_output=True,
        text=True,
        timeout=60,
    )


@needs_analyze
def test_units_and_documented_drop_ins_verify(tmp_path: Path) -> None:
    d = unit_dir(tmp_path)
    out = verify(d, "phplc@plant1.service", "phplc@rt.service", "phplc@allowlist.service", "plant-emulator.service")
    assert out.returncode == 0 and out.stderr == "", out.stderr
    # The check has teeth here: a misspelt directive fails it.
    (d / "phplc@.service").write_text((d / "phplc@.service").read_text().replace("ProtectHome=", "ProtectHom="))
    bad = verify(d, "phplc@plant1.service")
    assert bad.returncode != 0 and "ProtectHom" in bad.stderr


def exposure(root: Path, unit: str) -> float:
    assert ANALYZE is not None
    out = subprocess.run(
        [ANALYZE, "security", "--offline=true", f"--root={root}", "--no-pager", unit],
        capture_output=True,
        text=True,
        timeout=60,
    )
    match = re.search(r"Overall exposure level for (\S+): ([0-9.]+)", out.stdout)
    assert match and match.group(1) == unit, out.stdout + out.stderr
    return float(match.group(2))


@needs_analyze
def test_security_exposure_at_most_3(tmp_path: Path) -> None:
    system = tmp_path / "root" / "etc" / "systemd" / "system"
    shutil.copytree(unit_dir(tmp_path), system)
    scores = {u: exposure(tmp_path / "root", u) for u in ("phplc@plant1.service", "plant-emulator.service")}
    scores["phplc@rt.service"] = exposure(tmp_path / "root", "phplc@rt.service")  # with the real-time drop-in
    print("systemd-analyze security --offline=true:", scores)
    assert all(s <= 3.0 for s in scores.values()), scores


def test_exec_start_lines_are_valid_command_lines() -> None:
    """What the units run must parse with the programs' own argument parsers, and log where systemd lets it write."""
    phplc = unit_settings(DEPLOY / "phplc@.service")
    (line,) = phplc["ExecStart"]
    argv = shlex.split(line.replace("%i", "plant1"))
    assert argv[0] == VENV_BIN + "phplc"
    args = phplc_parser().parse_args(argv[1:])
    assert args.command == "run" and args.config == "/etc/phplc/plant1.toml"
    assert args.log_dir == "/var/lib/" + phplc["StateDirectory"][0].replace("%i", "plant1")  # the one writable place
    assert phplc["Type"] == ["notify"] and phplc["NotifyAccess"] == ["main"] and phplc["WatchdogSec"]
    assert phplc["Restart"] == ["on-failure"] and phplc["CapabilityBoundingSet"] == [""]
    emulator = unit_settings(DEPLOY / "plant-emulator.service")
    (line,) = emulator["ExecStart"]
    argv = shlex.split(line)
    assert argv[0] == VENV_BIN + "plant-emulator"
    args = emulator_parser().parse_args(argv[1:])
    assert args.command == "serve" and not args.lockstep  # real time by default


HARDENED_RUN = """
import ctypes, mmap, sys, tempfile
from pathlib import Path
if sys.argv[1] == "mdwe":
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(65, 1, 0, 0, 0) != 0:  # PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN
        sys.exit(77)
    try:
        mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
        sys.exit("W^X is not in force")
    except OSError:
        pass
sys.path.insert(0, sys.argv[2])
from tests.conftest import controller_config
from plant_emulator.plants.params import PlantParams
from plant_emulator.plants.plant import Plant
from plant_emulator.devices.registers import RegisterMap
from plant_emulator.devices.server import EmulatorDevice, EmulatorServer, ThreadedEmulator
from phplc.ops.service import Service
from pymodbus.client import ModbusTcpClient
import urllib.request
device = EmulatorDevice(Plant(PlantParams.default(), seed=1), RegisterMap.build(), lockstep=True, step_dt_s=0.1)
emu = ThreadedEmulator(EmulatorServer(device, port=0))
emu.start()
tmp = Path(tempfile.mkdtemp())
try:  # the OPC UA server too, when its extra is installed: RSA, AES and X.509 under the same hardening
    import asyncio, socket
    from asyncua import Client
    from asyncua.crypto import cert_gen
    from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
    from cryptography import x509
    from cryptography.hazmat.primitives.serialization import Encoding
    from cryptography.x509.oid import ExtendedKeyUsageOID
    from phplc.ops.opcua_security import add_user
except ImportError:
    opcua = {}
else:
    state = tmp / "opcua"
    add_user(state / "users.json", "viewer", "read-only", password="pw")
    key = cert_gen.generate_private_key()
    names = [x509.UniformResourceIdentifier("urn:t"), x509.DNSName(socket.gethostname())]
    cert = cert_gen.generate_self_signed_app_certificate(key, "t", {}, names, [ExtendedKeyUsageOID.CLIENT_AUTH])
    (state / "trusted").mkdir()
    (state / "trusted" / "t.der").write_bytes(cert.public_bytes(Encoding.DER))
    (tmp / "t.der").write_bytes(cert.public_bytes(Encoding.DER))
    (tmp / "t.pem").write_bytes(cert_gen.dump_private_key_as_pem(key))
    opcua = {"opcua": {"enabled": True, "port": 0, "state_dir": str(state)}}
cfg = controller_config(
    emu.port, tmp, operator={"enabled": True, "port": 0}, metrics={"enabled": True, "port": 0}, **opcua
)
svc = Service(cfg)
engine = svc.start()
for _ in range(100):
    engine.scan_once()
if opcua:
    async def read_scan_number():
        c = Client(f"opc.tcp://127.0.0.1:{svc.opcua.port}/phplc/", timeout=10)
        c.application_uri = "urn:t"
        await c.set_security(SecurityPolicyBasic256Sha256, str(tmp / "t.der"), str(tmp / "t.pem"))
        c.set_user("viewer")
        c.set_password("pw")
        async with c:
            for _ in range(100):
                n = await c.nodes.objects.get_child(["2:pilot", "2:Status", "2:scan_number"])
                if await n.read_value() == 99:
                    return
                await asyncio.sleep(0.05)
        raise AssertionError("OPC UA did not serve scan 99")
    asyncio.run(read_scan_number())
client = ModbusTcpClient("127.0.0.1", port=svc.operator.port, timeout=2, retries=0)
client.connect()
assert not client.read_input_registers(0, count=31, device_id=1).isError()
client.close()
urllib.request.urlopen(f"http://127.0.0.1:{svc.metrics.port}/metrics", timeout=5).read()
summary = svc.stop()
emu.stop()
assert summary.scans == 100 and summary.dropped == 0, summary
print("ok", summary.scans, "with opcua" if opcua else "")
"""


def hardened_run(tmp_path: Path, mode: str, wrapper: list[str] | None = None) -> subprocess.CompletedProcess[str]:
    script = tmp_path / "hardened_run.py"
    script.write_text(HARDENED_RUN)
    return subprocess.run(
        [*(wrapper or []), sys.executable, str(script), mode, str(ROOT)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )


def test_the_controller_runs_with_write_xor_execute_memory(tmp_path: Path) -> None:
    """MemoryDenyWriteExecute=yes: the kernel's own W^X switch (PR_SET_MDWE, Linux ≥ 6.3) refuses the same
    mappings; CPython, numpy, pydantic, pymodbus, the HTTP server and (with its extra) the OPC UA server with an
    encrypted session must run a closed loop under it."""
    out = hardened_run(tmp_path, "mdwe")
    if out.returncode == 77:
        pytest.skip("this kernel has no PR_SET_MDWE (Linux < 6.3)")
    assert out.returncode == 0 and "ok 100" in out.stdout, out.stderr[-3000:]
    assert ("with opcua" in out.stdout) == (importlib.util.find_spec("asyncua") is not None)


def filter_groups(name: str) -> set[str]:
    """The system calls of a systemd filter group, nested groups expanded."""
    assert ANALYZE is not None
    text = subprocess.run(
        [ANALYZE, "syscall-filter", "--no-pager", name], capture_output=True, text=True, check=True, timeout=30
    ).stdout
    calls: set[str] = set()
    for line in text.splitlines()[1:]:
        item = line.strip()
        if item and not item.startswith("#"):
            calls |= filter_groups(item) if item.startswith("@") else {item}
    return calls


def allowed_syscalls(unit: Path) -> set[str]:
    """Evaluate a unit's SystemCallFilter= lines as systemd does when the first one is an allow list."""
    lines = unit_settings(unit)["SystemCallFilter"]
    assert not lines[0].startswith("~"), "expected an allow list first"
    allowed: set[str] = set()
    for line in lines:
        deny = line.startswith("~")
        names: set[str] = set()
        for item in line.lstrip("~").split():
            names |= filter_groups(item) if item.startswith("@") else {item}
        allowed = allowed - names if deny else allowed | names
    return allowed


@needs_analyze
@pytest.mark.skipif(shutil.which("strace") is None, reason="strace is not installed")
def test_every_system_call_of_a_closed_loop_run_passes_the_units_filter(tmp_path: Path) -> None:
    """With ``SystemCallErrorNumber=EPERM`` a call outside the filter fails instead of killing the process, which
    could go unnoticed: so trace a closed-loop run (controller, emulator, operator, metrics) and compare."""
    trace = tmp_path / "strace.txt"
    out = hardened_run(tmp_path, "plain", ["strace", "-f", "-c", "-o", str(trace)])
    if out.returncode != 0 and "ptrace" in out.stderr:
        pytest.skip(f"strace cannot trace here: {out.stderr.strip()[:200]}")
    assert out.returncode == 0 and "ok 100" in out.stdout, out.stderr[-3000:]
    used = set()
    for line in trace.read_text().splitlines():
        m = re.match(r"^\s*[\d.]+\s+[\d.]+\s+\d+\s+\d+\s+(?:\d+\s+)?(\w+)\s*$", line)
        if m and m.group(1) != "total":
            used.add(m.group(1))
    assert len(used) > 20, trace.read_text()[:2000]
    for unit in UNITS:
        assert used <= allowed_syscalls(DEPLOY / unit), (unit, sorted(used - allowed_syscalls(DEPLOY / unit)))


@pytest.mark.install
def test_install_into_a_scratch_root(tmp_path: Path) -> None:
    """deploy/install.sh with DESTDIR: the venv, the units, the configs (an existing one kept), no systemctl.

    The dependencies come from the hashed runtime lock (from the pip cache once warm) and phplc itself, built from
    this tree, with ``--no-deps``: the installed versions are exactly the locked ones.
    """
    root = tmp_path / "root"
    conf = root / "etc" / "phplc"
    conf.mkdir(parents=True)
    (conf / "plant.toml").write_text("# the site's own plant file\n")
    fake_bin = tmp_path / "fake-bin"
    fake_bin.mkdir()
    calls = tmp_path / "systemctl-called"
    (fake_bin / "systemctl").write_text(f'#!/bin/sh\necho "$@" >> {calls}\n')
    (fake_bin / "systemctl").chmod(0o755)
    env = {
        **os.environ,
        "DESTDIR": str(root),
        "PREFIX": "/opt/phplc",
        "PYTHON": sys.executable,
        "PIP_ARGS": "",
        "PATH": f"{fake_bin}:{os.environ['PATH']}",
    }
    out = subprocess.run(["sh", str(DEPLOY / "install.sh")], env=env, capture_output=True, text=True, timeout=600)
    print(out.stdout)
    assert out.returncode == 0, out.stderr[-3000:]
    assert not calls.exists()  # a staging install never touches the running system
    venv = root / "opt" / "phplc" / "venv"
    system = root / "etc" / "systemd" / "system"
    for path in (
        system / "phplc@.service",
        system / "plant-emulator.service",
        system / "phplc@emulator.service.d" / "10-emulator.conf",
        conf / "emulator.toml",
        conf / "plc-example.toml",
        root / "opt" / "phplc" / "share" / "doc" / "deploy.md",
        venv / "bin" / "phplc",
        venv / "bin" / "plant-emulator",
    ):
        assert path.is_file(), path
    assert (system / "phplc@.service").read_text() == (DEPLOY / "phplc@.service").read_text()
    assert (conf / "plant.toml").read_text() == "# the site's own plant file\n"  # kept, not overwritten
    assert f"kept existing {conf / 'plant.toml'}" in out.stdout
    assert (conf / "emulator.toml").read_text() == (ROOT / "config" / "emulator.toml").read_text()
    # The entry points are written for the final location, not the staging root.
    assert (venv / "bin" / "phplc").read_text().splitlines()[0] == "#!/opt/phplc/venv/bin/python"
    py = str(venv / "bin" / "python")
    freeze = subprocess.run([py, "-m", "pip", "list", "--format=freeze"], capture_output=True, text=True, timeout=120)

    def norm(name: str) -> str:
        return re.sub(r"[-_.]+", "-", name).lower()

    have = {norm(n): v for n, v in (line.split("==") for line in freeze.stdout.split() if "==" in line)}
    lock = (ROOT / "requirements-runtime.lock").read_text()
    locked = {norm(n): v for n, v in re.findall(r"^([A-Za-z0-9_.-]+)==(\S+)", lock, re.M)}
    assert len(locked) > 10 and all(have.get(n) == v for n, v in locked.items()), (locked, freeze.stdout)

    def installed(*argv: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([py, *argv], capture_output=True, text=True, timeout=120, cwd=tmp_path)

    where = installed("-c", "import phplc, plant_emulator; print(phplc.__file__, plant_emulator.__file__)")
    assert where.returncode == 0 and where.stdout.count(str(venv)) == 2, where  # the installed copy, not this tree
    assert installed(str(venv / "bin" / "phplc"), "--help").returncode == 0
    for name, plant in (("emulator.toml", "'pilot'"), ("plc-example.toml", "'plant1'")):
        check = installed(str(venv / "bin" / "phplc"), "check-config", str(conf / name))
        assert check.returncode == 0 and f"plant {plant}" in check.stdout, check.stderr
    regs = installed(str(venv / "bin" / "plant-emulator"), "registers")  # its default config: package data
    assert regs.returncode == 0 and "acid_valve_cmd" in regs.stdout, regs.stderr
    # The installed drop-in's command line is valid, and the installed units verify against the real entry points.
    dropin = unit_settings(system / "phplc@emulator.service.d" / "10-emulator.conf")
    assert dropin["ExecStart"][0] == ""  # resets the unit's ExecStart
    args = phplc_parser().parse_args(shlex.split(dropin["ExecStart"][1].replace("%i", "emulator"))[1:])
    assert args.clock == "realtime" and args.config == "/etc/phplc/emulator.toml"
    if ANALYZE is not None:
        units = tmp_path / "verify"
        shutil.copytree(system, units)
        for f in units.rglob("*"):
            if f.is_file():
                f.write_text(f.read_text().replace("/opt/phplc/", f"{root}/opt/phplc/"))
        result = verify(units, "phplc@emulator.service", "plant-emulator.service")
        assert result.returncode == 0 and result.stderr == "", result.stderr


@pytest.mark.parametrize("missing", ["interpreter", "venv"])
def test_install_checks_its_prerequisites_and_says_what_to_install(tmp_path: Path, missing: str) -> None:
    """Without the interpreter, or without its venv module (Debian's python3-venv: ensurepip missing), the
    installer stops at once, exit 2, naming the package to install, and has created nothing."""
    python = str(tmp_path / "no-such-python")
    if missing == "venv":
        shadow = tmp_path / "shadow"
        shadow.mkdir()
        (shadow / "ensurepip.py").write_text("raise ImportError('ensurepip is not available')\n")
        wrapper = tmp_path / "python3"
        wrapper.write_text(f'#!/bin/sh\nPYTHONPATH={shadow} exec {sys.executable} "$@"\n')
        wrapper.chmod(0o755)
        python = str(wrapper)
    root = tmp_path / "root"
    env = {**os.environ, "DESTDIR": str(root), "PYTHON": python}
    out = subprocess.run(["sh", str(DEPLOY / "install.sh")], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out
    assert ("python3-venv" if missing == "venv" else "install Python >= 3.11") in out.stderr, out.stderr
    assert not root.exists()


def test_the_opcua_extras_package_list_is_asyncuas_closure_beyond_the_runtime_lock() -> None:
    """install.sh's PHPLC_EXTRAS=opcua installs these blocks of requirements.lock: a package missing from the list
    would make the hashed install fail on the target, an extra one would install what nothing needs."""
    from importlib.metadata import requires

    from packaging.requirements import Requirement

    def norm(name: str) -> str:
        return re.sub(r"[-_.]+", "-", name).lower()

    closure: set[str] = set()
    todo = ["asyncua"]
    while todo:
        name = todo.pop()
        if norm(name) in closure:
            continue
        closure.add(norm(name))
        for line in requires(name) or []:
            req = Requirement(line)
            if req.marker is None or req.marker.evaluate({"extra": ""}):
                todo.append(req.name)
    runtime = {
        norm(m.group(1))
        for m in re.finditer(r"^([A-Za-z0-9][\w.-]*)==", (ROOT / "requirements-runtime.lock").read_text(), re.M)
    }
    script = (DEPLOY / "install.sh").read_text()
    listed = re.search(r'^OPCUA_PACKAGES="([^"]+)"', script, re.M)
    assert listed is not None
    assert set(listed.group(1).split()) == closure - runtime
    locked = {
        norm(m.group(1))
        for m in re.finditer(r"^([A-Za-z0-9][\w.-]*)==", (ROOT / "requirements.lock").read_text(), re.M)
    }
    assert closure - runtime <= locked


def test_install_with_the_opcua_and_live_extras(tmp_path: Path) -> None:
    """PHPLC_EXTRAS=opcua,live: asyncua and its closure and foxglove-sdk at the locked versions, hash-checked, and
    the installed phplc can build its OPC UA server's certificate (cryptography works in that venv) and import the
    live view's SDK."""
    root = tmp_path / "root"
    env = {**os.environ, "DESTDIR": str(root), "PREFIX": "/opt/phplc", "PYTHON": sys.executable, "PIP_ARGS": "",
           "PHPLC_EXTRAS": "opcua,live"}  # fmt: skip
    env.pop("PYTHONPATH", None)
    out = subprocess.run(["sh", str(DEPLOY / "install.sh")], env=env, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "(extra opcua)" in out.stdout and "(extra live)" in out.stdout
    py = str(root / "opt" / "phplc" / "venv" / "bin" / "python")
    code = (
        "import asyncua, cryptography, foxglove, pathlib, sys;"
        "from phplc.ops.opcua_security import ensure_server_certificate;"
        "c, k = ensure_server_certificate(pathlib.Path(sys.argv[1]), 'urn:phplc:x', 'x'); print(asyncua.__file__)"
    )
    got = subprocess.run(
        [py, "-c", code, str(tmp_path / "state")], capture_output=True, text=True, timeout=120, env=env
    )
    assert got.returncode == 0 and str(root) in got.stdout, got.stderr[-2000:]
    assert (tmp_path / "state" / "server-cert.der").stat().st_size > 500
    bad_env = {**env, "PHPLC_EXTRAS": "nope", "DESTDIR": str(tmp_path / "r2")}
    bad = subprocess.run(["sh", str(DEPLOY / "install.sh")], env=bad_env, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "unknown extra 'nope'" in bad.stderr
    assert not (tmp_path / "r2").exists()  # refused before it created anything
