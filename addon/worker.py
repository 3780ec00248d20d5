"""Background jobs: the CLI run as a worker process, its progress read from stderr.

The sidebar starts ``blender -b --command pvrt ...`` (or, under the ``bpy`` module, the
project's ``tools/pvrt_main.py``) so that Blender stays responsive; the worker reports
``PVRT-PROGRESS {json}`` lines that :class:`BackgroundJob` parses. Cancelling terminates the
worker; the bake cache keeps every finished chunk.
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

PROGRESS_PREFIX = "PVRT-PROGRESS "
ROOT = Path(__file__).resolve().parent.parent


def progress_line(kind: str, done, total, extra=None) -> None:
    """Report progress as a worker does: one ``PVRT-PROGRESS {json}`` line on stderr."""
    record = {"progress": kind, "done": done, "total": total, **(extra or {})}
    print(PROGRESS_PREFIX + json.dumps(record, default=float), file=sys.stderr, flush=True)


def bake_progress(done, total, info) -> None:
    """A bake's ``progress`` callback that reports as :func:`progress_line`."""
    extra = {k: info.get(k) for k in ("part", "chunk", "chunks", "rays_per_s", "eta_s")}
    progress_line("bake", done, total, extra)


def worker_command(args: list[str], binary_path: str | None = None) -> list[str]:
    """The command line of a worker running ``pvrt ARGS``.

    With a Blender binary: ``blender -b --command pvrt ARGS`` (the extension must be enabled
    in that Blender's preferences, as it is for the user who runs the sidebar). Without one
    (the ``bpy`` module): this Python with the repository's entry point.
    """
    if binary_path:
        return [binary_path, "-b", "--command", "pvrt", *args]
    entry = ROOT / "tools" / "pvrt_main.py"
    if not entry.exists():
        raise RuntimeError("no Blender binary and no tools/pvrt_main.py to run a worker with")
    return [sys.executable, str(entry), *args]


class BackgroundJob:
    """A worker process and what it has reported so far.

    Attributes
    ----------
    progress : dict  the last ``PVRT-PROGRESS`` record (done, total, rays_per_s, eta_s, ...)
    result : dict or None  the JSON of the worker's last stdout line once it succeeded
    error : str or None  the worker's one-line error once it failed
    """

    def __init__(self, command: list[str], env: dict | None = None):
        self.command = command
        self.progress: dict = {}
        self.result: dict | None = None
        self.error: str | None = None
        self.started = time.monotonic()
        self._lines: queue.Queue = queue.Queue()
        self._stderr_tail: list[str] = []
        self._stdout_last = ""
        full_env = {**os.environ, **(env or {})}
        self.process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                        stdin=subprocess.DEVNULL, text=True, env=full_env)
        self._threads = [threading.Thread(target=self._read, args=(self.process.stderr, "err"),
                                          daemon=True),
                         threading.Thread(target=self._read, args=(self.process.stdout, "out"),
                                          daemon=True)]
        for t in self._threads:
            t.start()

    def _read(self, stream, kind):
        with stream:                   # closed at the worker's end: no pipe left open
            for line in stream:
                self._lines.put((kind, line.rstrip("\n")))

    def _drain(self):
        while True:
            try:
                kind, line = self._lines.get_nowait()
            except queue.Empty:
                return
            if kind == "out":
                if line.strip():
                    self._stdout_last = line
            elif line.startswith(PROGRESS_PREFIX):
                try:
                    self.progress = json.loads(line[len(PROGRESS_PREFIX):])
                except ValueError:
                    pass
            elif line.strip():
                self._stderr_tail = (self._stderr_tail + [line])[-5:]

    def poll(self) -> bool:
        """Read what the worker said; True while it is still running."""
        self._drain()
        if self.process.poll() is None:
            return True
        for t in self._threads:
            t.join(timeout=2.0)
        self._drain()
        if self.result is None and self.error is None:
            if self.process.returncode == 0:
                try:
                    self.result = json.loads(self._stdout_last)
                except ValueError:
                    self.error = "the worker finished without a result"
            else:
                self.error = (self._stderr_tail[-1] if self._stderr_tail else
                              f"the worker exited with code {self.process.returncode}")
        return False

    @property
    def fraction(self) -> float:
        total = self.progress.get("total") or 0
        return float(self.progress.get("done", 0)) / total if total else 0.0

    def describe(self) -> str:
        """One line for the panel: what, how far, rate and ETA."""
        p = self.progress
        if not p:
            return "starting the worker..."
        text = f"{p.get('progress', '')}: {p.get('done', 0):,} / {p.get('total', 0):,}"
        if p.get("rays_per_s"):
            text += f", {p['rays_per_s']:,.0f} rays/s"
        if p.get("eta_s") is not None:
            text += f", ETA {p['eta_s']:.0f} s"
        return text

    def cancel(self, timeout: float = 10.0):
        """Stop the worker (finished bake chunks stay in the cache)."""
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self.poll()
        if self.error is None and self.result is None:
            self.error = "cancelled"
