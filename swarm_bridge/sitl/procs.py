"""Child processes of the launcher: each in its own process group, tied to the launcher's life, and stopped in order.

A child gets its own session (so a terminal's Ctrl-C reaches the launcher only, which then stops children in a
deliberate order) and, on Linux, PR_SET_PDEATHSIG: if the launcher itself is killed, the kernel sends the child
SIGTERM, so not even `kill -9` of the launcher leaves an orphan flying."""

from __future__ import annotations

import ctypes
import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import IO, Sequence

PR_SET_PDEATHSIG = 1


def _tie_to_parent() -> None:  # runs in the child between fork and exec
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):  # not Linux: the process group still lets the launcher clean up
        pass


class Child:
    """One started child process and where its output goes."""

    def __init__(self, name: str, argv: Sequence[str], log_path: Path | None, stdout_pipe: bool = False,
                 env: dict | None = None):
        self.name = name
        self.argv = list(argv)
        self.log_path = log_path
        self._log: IO | None = open(log_path, "w") if log_path is not None else None
        self.proc = subprocess.Popen(
            self.argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE if stdout_pipe else (self._log or subprocess.DEVNULL),
            stderr=self._log or subprocess.DEVNULL, start_new_session=True,
            preexec_fn=_tie_to_parent if sys.platform.startswith("linux") else None, text=True, env=env)
        self.pid = self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 5.0) -> int | None:
        """Signal the child's process group, wait, then SIGKILL the group; returns the exit code."""
        if self.alive():
            self._signal_group(sig)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self._signal_group(signal.SIGKILL)
                self.proc.wait(5.0)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        if self._log is not None:
            self._log.close()
            self._log = None
        return self.proc.returncode

    def _signal_group(self, sig: int) -> None:
        if self.proc.returncode is not None:
            return  # reaped: its group id may already belong to someone else
        try:
            os.killpg(self.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def wait_ready(self, timeout_s: float = 60.0) -> dict | None:
        """The first {"event": "ready", ...} line the child prints on its stdout pipe (other lines are skipped), or
        None when it exits or `timeout_s` passes first; the caller raises its own error with `log_tail`."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            ready, _, _ = select.select([self.proc.stdout], [], [], 0.2)
            if ready:
                line = self.proc.stdout.readline()
                if line:
                    info = json.loads(line)
                    if info.get("event") == "ready":
                        return info
            if not self.alive():
                return None
        return None

    def log_tail(self, lines: int = 15) -> str:
        if self.log_path is None or not self.log_path.exists():
            return ""
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])


class ChildGroup:
    """Every child the launcher started, stopped in reverse start order (agents before their emulator)."""

    def __init__(self) -> None:
        self.children: list[Child] = []
        self.pids: list[int] = []

    def start(self, *args, **kw) -> Child:
        child = Child(*args, **kw)
        self.children.append(child)
        self.pids.append(child.pid)
        return child

    def stop(self, which: list[Child] | None = None, sig: int = signal.SIGTERM, timeout_s: float = 5.0) -> None:
        targets = list(reversed(self.children)) if which is None else which
        for c in targets:  # signal all first, so they shut down in parallel, then wait for each
            if c.alive():
                c._signal_group(sig)
        deadline = time.monotonic() + timeout_s
        for c in targets:
            c.stop(sig, max(0.1, deadline - time.monotonic()))
            if c in self.children:
                self.children.remove(c)
