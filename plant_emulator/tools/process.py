"""``plant-emulator serve`` as a child process on a loopback port the OS picks: for the demo, experiments,
benchmarks and tests, which all need the emulator as users run it (its own process, its own interpreter)."""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import TracebackType


class EmulatorProcess:
    """Starts ``python -m plant_emulator.cli serve --port 0 --port-file F [args]`` and waits until it listens.

    ``args`` are further ``serve`` options (``--lockstep``, ``--seed``, ``--set``, ``--scenario`` …); ``port``
    forces a port (e.g. to restart on the same one). ``close`` stops it with SIGTERM (SIGKILL after ``grace_s``).
    """

    def __init__(self, *args: str, port: int = 0, timeout_s: float = 30.0, log_level: str = "warning") -> None:
        self._dir = tempfile.TemporaryDirectory(prefix="plant-emulator-")
        port_file = Path(self._dir.name) / "port"
        # -P: never import from the caller's working directory (a source tree there must not shadow the install).
        cmd = [sys.executable, "-P", "-m", "plant_emulator.cli", "--log-level", log_level, "serve"]
        cmd += ["--port", str(port), "--port-file", str(port_file), *args]
        # stderr to a file, not a pipe: an undrained pipe fills at 64 KiB of log lines and stalls the emulator.
        self.stderr_path = Path(self._dir.name) / "stderr.log"
        self._stderr = self.stderr_path.open("wb")
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=self._stderr)
        deadline = time.monotonic() + timeout_s
        while not (port_file.exists() and port_file.read_text().strip()):
            if self.proc.poll() is not None:
                self._stderr.close()
                err = self.stderr_path.read_text(errors="replace")
                self._dir.cleanup()
                raise RuntimeError(f"plant-emulator exited with {self.proc.returncode}: {err.strip()[-2000:]}")
            if time.monotonic() > deadline:
                self.close()
                raise TimeoutError(f"plant-emulator did not listen within {timeout_s} s")
            time.sleep(0.02)
        self.port = int(port_file.read_text())

    def close(self, grace_s: float = 20.0) -> int:
        """Stop the emulator; returns its exit status."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._stderr.close()
        self._dir.cleanup()
        return int(self.proc.returncode)

    def __enter__(self) -> EmulatorProcess:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
