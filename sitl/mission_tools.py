"""Running the project's other tools as separate processes, as a user would.

sitl/ must never import `homing.train` or `homing.firmware_bridge` (design.md), so the mission
and the campaigns run `homing-train`, `homing-export` and `homing-onboard` as processes: the
console script next to `sys.executable` when it is installed, else the same entry point in a
fresh interpreter. Output goes to a log file and, when asked, to our stderr as it comes.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import BinaryIO, Final, TextIO

# console script -> (module, function): pyproject's [project.scripts]
ENTRY_POINTS: Final = {
    "homing-train": ("homing.train.cli", "train_main"),
    "homing-export": ("homing.train.export_cli", "main"),
    "homing-eval": ("homing.train.cli", "eval_main"),
    "homing-onboard": ("homing.deploy.onboard", "main"),
    "homing-sitl": ("homing.sitl.cli", "main"),
}


class ToolError(RuntimeError):
    """A tool failed; the message names it, its exit code and its log."""


def tool_argv(name: str) -> list[str]:
    """The argv prefix that runs console script `name` with this interpreter."""
    script = Path(sys.executable).parent / name
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script)]
    module, func = ENTRY_POINTS[name]
    return [sys.executable, "-c", f"import sys; from {module} import {func}; sys.exit({func}())"]


def _pump(stream: BinaryIO, log: TextIO, echo: TextIO | None) -> None:
    # Chunks, not lines: a partial line shows at once. (A child writes its progress as whole
    # lines here: its stderr is this pipe, not a terminal; homing.deploy.formats.progress.)
    while chunk := stream.read1(4096):
        text = chunk.decode(errors="replace")
        log.write(text)
        log.flush()
        if echo is not None:
            echo.write(text)
            echo.flush()


class ToolProcess:
    """A tool in a subprocess, stdout + stderr into `log_path` (and echoed if `echo`)."""

    def __init__(self, name: str, args: list[str], log_path: Path, *, cwd: Path | None = None,
                 echo: bool = False) -> None:
        self.name = name
        self.argv = tool_argv(name) + [str(a) for a in args]
        self.log_path = log_path
        log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(log_path, "w", encoding="utf-8")  # noqa: SIM115 (closed in wait)
        self._log.write("$ " + " ".join(self.argv) + "\n")
        self._log.flush()
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.process = subprocess.Popen(self.argv, stdout=subprocess.PIPE,
                                        stderr=subprocess.STDOUT, cwd=cwd, env=env)
        self._thread = threading.Thread(target=_pump, daemon=True, args=(
            self.process.stdout, self._log, sys.stderr if echo else None))
        self._thread.start()

    def poll(self) -> int | None:
        return self.process.poll()

    def wait(self, timeout_s: float | None = None) -> int:
        """Exit code; on timeout the process is stopped and ToolError raised."""
        try:
            code = self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.stop()
            raise ToolError(f"{self.name} did not finish within {timeout_s:g} s "
                            f"(log: {self.log_path})") from None
        self._finish()
        return code

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> int:
        """Ask it to stop (SIGTERM: our tools hold, flush and exit), then SIGKILL."""
        p = self.process
        if p.poll() is None:
            p.send_signal(sig)
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5.0)
        self._finish()
        return p.returncode

    def _finish(self) -> None:
        self._thread.join(timeout=5.0)
        if not self._log.closed:
            self._log.close()

    def tail(self, chars: int = 600) -> str:
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return " ".join(text[-chars:].split())

    def __enter__(self) -> ToolProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def run_tool(name: str, args: list[str], log_path: Path, *, timeout_s: float,
             cwd: Path | None = None, echo: bool = False) -> float:
    """Run a tool to completion; returns its wall time in seconds, ToolError if it fails."""
    t0 = time.monotonic()
    with ToolProcess(name, args, log_path, cwd=cwd, echo=echo) as tool:
        code = tool.wait(timeout_s)
        if code != 0:
            raise ToolError(f"{name} exited with {code}: {tool.tail()} (log: {log_path})")
    return time.monotonic() - t0
