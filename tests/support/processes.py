"""Real processes for the tests: started unbuffered in a session of their own, read line by
line, waited on for a line with a timeout (never a fixed sleep), stopped with a signal."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]

# Generous: loaded CI machines are slow; passing tests never wait this long.
DEFAULT_TIMEOUT = 10.0


def swarm_command(*args: str) -> list[str]:
    """argv running ``swarm <args>`` with this interpreter (no installed script needed)."""
    return [sys.executable, "-m", "swarm.cli", *args]


class RunningProcess:
    """A child process whose stdout and stderr (merged) are read line by line.

    Started unbuffered in its own session (a Ctrl-C on pytest does not reach it; the
    fixture stops it). ``wait_for_line`` consumes lines in order: each call looks only
    at lines after the previous match.
    """

    def __init__(
        self,
        argv: Sequence[str],
        *,
        env: dict[str, str] | None = None,
        cwd: Path = REPO_ROOT,
        name: str | None = None,
        stdin: int = subprocess.DEVNULL,
    ):
        self.argv = list(argv)
        self.name = name or " ".join(self.argv[-3:])
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        full_env["PYTHONPATH"] = os.pathsep.join(
            p for p in (str(REPO_ROOT), full_env.get("PYTHONPATH")) if p
        )
        self.popen = subprocess.Popen(
            self.argv,
            cwd=cwd,
            env=full_env,
            stdin=stdin,  # subprocess.PIPE for a process the test types into
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
            start_new_session=True,
        )
        self._lines: list[str] = []
        self._cursor = 0
        self._eof = False
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, name=f"read {self.name}", daemon=True)
        self._reader.start()

    @property
    def pid(self) -> int:
        return self.popen.pid

    @property
    def returncode(self) -> int | None:
        return self.popen.poll()

    @property
    def output(self) -> str:
        """Everything the process printed so far."""
        with self._cond:
            return "".join(self._lines)

    def _read(self) -> None:
        assert self.popen.stdout is not None
        for line in self.popen.stdout:
            with self._cond:
                self._lines.append(line)
                self._cond.notify_all()
        with self._cond:
            self._eof = True
            self._cond.notify_all()

    def wait_for_line(
        self, pattern: str | re.Pattern[str], timeout: float = DEFAULT_TIMEOUT
    ) -> re.Match[str]:
        """The match of the first new line matching ``pattern`` (re.search).

        Fails the test, with the output so far, on timeout or if the process exits first.
        """
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                while self._cursor < len(self._lines):
                    line = self._lines[self._cursor]
                    self._cursor += 1
                    if match := regex.search(line):
                        return match
                left = deadline - time.monotonic()
                if self._eof or left <= 0:
                    break
                self._cond.wait(left)
        why = "exited" if self._eof else f"printed nothing matching within {timeout} s"
        pytest.fail(
            f"{self.name} {why} (waiting for {regex.pattern!r}; exit code "
            f"{self.popen.poll()}); output:\n{self.output}",
            pytrace=False,
        )

    def wait_for_lines(self, patterns: Sequence[str], timeout: float = DEFAULT_TIMEOUT) -> None:
        """Wait until each pattern has matched a new line, in any order (one deadline)."""
        remaining = list(patterns)
        deadline = time.monotonic() + timeout
        while remaining:
            either = "|".join(f"(?:{p})" for p in remaining)
            line = self.wait_for_line(either, max(deadline - time.monotonic(), 0.1)).string
            remaining = [p for p in remaining if not re.search(p, line)]

    def send_signal(self, sig: int) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(sig)

    def wait(self, timeout: float = DEFAULT_TIMEOUT) -> int:
        """Wait for the exit code; fails the test (after a SIGKILL) on timeout."""
        try:
            code = self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            self.popen.wait()
            pytest.fail(
                f"{self.name} did not exit within {timeout} s (killed); output:\n{self.output}",
                pytrace=False,
            )
        self._reader.join(timeout=1.0)
        return code

    def stop(self, sig: int = signal.SIGINT, timeout: float = DEFAULT_TIMEOUT) -> int:
        """Send ``sig`` (SIGINT: as Ctrl-C) and return the exit code."""
        self.send_signal(sig)
        return self.wait(timeout)

    def kill(self) -> int:
        """SIGKILL: the process gets no chance to clean up (as a crash)."""
        return self.stop(signal.SIGKILL)


def run_scenario(scenario: Path, timeout: float, *args: str) -> dict:
    """``swarm up SCENARIO --out FILE`` run to its end; its summary (the run must exit 0)."""
    import json

    summary_file = scenario.with_suffix(".summary.json")
    up = RunningProcess(
        swarm_command("up", str(scenario), "--out", str(summary_file), *args), name="swarm up"
    )
    code = up.wait(timeout)
    assert code == 0, up.output[-4000:]
    return json.loads(summary_file.read_text())
