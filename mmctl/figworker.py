"""The run's figures drawn by helper processes that load matplotlib while the run simulates.

Importing matplotlib and drawing the first figure (fonts, tick machinery, the PNG encoder)
costs about as much as drawing the four figures themselves; a run of the paper example spends
less than that simulating. So ``mmctl run`` forks a helper as it starts (Linux only; elsewhere,
and in sweeps and the Python API, the figures are drawn in the run's own process). The helper
imports :mod:`mmctl.plots` and draws a small figure to warm up, then waits. Once the run is
complete it receives the trace's path, forks once more so that two processes draw the figures
side by side (the machine's second core is idle by then), and writes them into a hidden folder
of the run directory; the run's process moves them into place and removes the folder.

What a failure leaves:

* the helper dies or cannot start: the run's process draws the figures itself;
* a drawing error: reported as the in-process drawing would report it (``plot_error``);
* a signal to the run's process while the figures are drawn: the helpers are killed (their
  own process group, so that a Ctrl-C in the terminal reaches only the run's process);
* the run's process killed (``kill -9``): the helpers get SIGKILL too (Linux's parent-death
  signal); the hidden ``.figures.partial-*`` folder may remain (``mmctl plot`` draws the
  figures again).
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import shutil
import signal
import sys
from pathlib import Path

PARTIAL_PREFIX = ".figures.partial-"
_PR_SET_PDEATHSIG = 1
# fig1 is the heaviest (up to 7 panels); the others are split to balance the two drawers
_GROUPS = ((1, 4), (2, 3, 5))


def available() -> bool:
    """Whether figure helpers can run here (Linux: fork and the parent-death signal)."""
    return sys.platform.startswith("linux") and hasattr(os, "fork")


def _die_with_parent() -> None:
    """Ask the kernel to SIGKILL this process when its parent dies (best effort)."""
    with contextlib.suppress(Exception):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)


def _reset_signals() -> None:
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        with contextlib.suppress(OSError, ValueError):
            signal.signal(sig, signal.SIG_DFL)


def _warm_up() -> None:
    """Import the plotting module and draw a small figure (fonts, ticks, text, PNG)."""
    import io

    import numpy as np

    from mmctl import plots
    from mmctl.trace import read_trace  # noqa: F401  (h5py, to read the trace later)

    fig, (a, b) = plots._subplots(2, 1, figsize=(2.0, 2.0), sharex=True)
    t = np.linspace(0.0, 1.0, 50)
    a.plot(t, np.sin(t), label=plots.sub("x", 1))
    a.set_ylabel(plots.sub("u", "0,1"))
    a.set_title("Fig. 0: warm-up μ° α φ")
    a.legend(fontsize="small")
    b.step(t, 1.0 + t, where="post")
    plots._log_y(b)
    b.set_xlabel("t [s]")
    fig.savefig(io.BytesIO(), format="png", dpi=20, pil_kwargs={"compress_level": 1})


def _draw(trace_path: str, out: str, figures: tuple[int, ...]) -> dict:
    """Draw ``figures`` of the trace into ``out``; a reply (never raises)."""
    try:
        from mmctl.plots import save_figures
        from mmctl.trace import read_trace

        written = save_figures(read_trace(trace_path, lazy=True), out, figures=figures)
        return {"ok": True, "written": [p.name for p in written]}
    except BaseException as exc:  # reported to the run's process, which decides
        return {"ok": False, "type": type(exc).__name__, "message": str(exc),
                "errno": getattr(exc, "errno", None), "strerror": getattr(exc, "strerror", None)}


def _send(fd: int, reply: dict) -> None:
    data = (json.dumps(reply) + "\n").encode()
    while data:
        data = data[os.write(fd, data):]


def _receive(fd: int) -> dict | None:
    """One JSON line from ``fd``; None at end of file (the other side has gone)."""
    buf = b""
    while not buf.endswith(b"\n"):
        chunk = os.read(fd, 65536)
        if not chunk:
            return None
        buf += chunk
    return json.loads(buf)


def _helper(requests: int, replies: int) -> None:
    """The helper's life: warm up, say so, wait for one request, draw with a second drawer."""
    _warm_up()
    _send(replies, {"ready": True})
    req = _receive(requests)
    if req is None:  # the run ended without figures (or failed)
        return
    from mmctl.plots import FIGURES

    out, trace = req["out"], req["trace"]
    wanted = FIGURES if req["figures"] is None else tuple(req["figures"])
    groups = [tuple(k for k in g if k in wanted) for g in _GROUPS]
    groups = [g for g in groups if g]
    r, w = os.pipe()
    pid = os.fork() if len(groups) > 1 else -1
    if pid == 0:  # the second drawer
        os.close(r)
        _die_with_parent()
        try:
            _send(w, _draw(trace, out, groups[1]))
        finally:
            os._exit(0)
    os.close(w)
    replies_got = [_draw(trace, out, groups[0])]
    if pid > 0:
        other = _receive(r)
        os.waitpid(pid, 0)
        replies_got.append(other or {"ok": False, "type": "RuntimeError",
                                     "message": "the second figure drawer died"})
    os.close(r)
    failed = [x for x in replies_got if not x["ok"]]
    reply = failed[0] if failed else {"ok": True,
                                      "written": [n for x in replies_got for n in x["written"]]}
    try:
        _send(replies, reply)
    except OSError:  # the run's process has gone: leave nothing half-done behind
        shutil.rmtree(out, ignore_errors=True)


_PRESTARTED: FigureHelper | None = None
READY_TIMEOUT = 30.0  # s: a helper not warmed up by then is given up (the figures drawn here)


def _single_threaded() -> bool:
    """Whether this process runs one thread (forking is then safe); Linux's view of it."""
    import threading

    if threading.active_count() != 1:
        return False
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Threads:"):
                    return int(line.split()[1]) == 1
    except (OSError, ValueError):
        return False
    return False


def prestart() -> None:
    """Fork the figure helper now, if this is Linux and the process is single-threaded (before
    numpy's BLAS starts its threads); the next :func:`take` returns it. ``MMCTL_FIGURE_HELPER=0``
    turns the helper off (the figures are then drawn in the run's process)."""
    global _PRESTARTED
    if os.environ.get("MMCTL_FIGURE_HELPER", "1") == "0":
        return
    if _PRESTARTED is None and available() and _single_threaded():
        _PRESTARTED = FigureHelper.start()


def take() -> FigureHelper | None:
    """The helper :func:`prestart` forked (None if none): the caller now owns it."""
    global _PRESTARTED
    helper, _PRESTARTED = _PRESTARTED, None
    return helper


def discard() -> None:
    """Stop a prestarted helper nobody took."""
    helper = take()
    if helper is not None:
        helper.close()


class HelperGoneError(RuntimeError):
    """The helper ended without a reply (the caller draws the figures itself)."""


class FigureHelper:
    """A forked helper that warms matplotlib up now and draws the figures later."""

    def __init__(self, pid: int, requests: int, replies: int) -> None:
        self.pid, self._requests, self._replies = pid, requests, replies

    @classmethod
    def start(cls) -> FigureHelper | None:
        """Fork the helper (None where that is not possible)."""
        if not available():
            return None
        try:
            r1, w1 = os.pipe()
            r2, w2 = os.pipe()
            sys.stdout.flush()
            sys.stderr.flush()
            pid = os.fork()
        except OSError:
            return None
        if pid == 0:
            code = 0
            try:
                os.setpgid(0, 0)  # a Ctrl-C in the terminal is for the run's process only
                _die_with_parent()
                _reset_signals()
                os.close(w1)
                os.close(r2)
                with open(os.devnull, "w") as null:  # nothing of the helper reaches the terminal
                    os.dup2(null.fileno(), 1)
                    os.dup2(null.fileno(), 2)
                _helper(r1, w2)
            except BaseException:
                code = 1
            finally:
                os._exit(code)
        os.close(r1)
        os.close(w2)
        return cls(pid, w1, r2)

    def draw(self, trace: Path, out: Path, figures: tuple[int, ...] | None = None) -> list[Path]:
        """Have the helpers draw ``figures`` (default: those of a run, ``plots.FIGURES``) of
        ``trace`` and move them into ``out``.

        Raises the drawing's error as an exception of the same kind where it can be rebuilt
        (OSError with its errno, else RuntimeError), :class:`HelperGoneError` when the helper
        ended without an answer."""
        tmp = out / f"{PARTIAL_PREFIX}{self.pid}"
        try:
            if not self._ready():
                raise HelperGoneError("the figure helper did not warm up in time")
            tmp.mkdir()
            try:
                _send(self._requests, {"trace": str(trace), "out": str(tmp),
                                       "figures": None if figures is None else list(figures)})
            except OSError:
                raise HelperGoneError("the figure helper has gone") from None
            reply = _receive(self._replies)
            if reply is None:
                raise HelperGoneError("the figure helper ended without drawing the figures")
            if not reply["ok"]:
                if reply.get("errno") is not None:
                    raise OSError(reply["errno"], reply.get("strerror") or reply["message"])
                raise RuntimeError(f"{reply['type']}: {reply['message']}")
            written = []
            for name in sorted(reply["written"]):
                os.replace(tmp / name, out / name)
                written.append(out / name)
            return written
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
            self.close()

    def _ready(self) -> bool:
        """Wait (up to READY_TIMEOUT) for the helper's ready message."""
        import select

        ready, _, _ = select.select([self._replies], [], [], READY_TIMEOUT)
        if not ready:
            return False
        reply = _receive(self._replies)
        return bool(reply and reply.get("ready"))

    def close(self) -> None:
        """Stop the helpers (if still running) and reap the helper."""
        for fd in (self._requests, self._replies):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._requests = self._replies = -1
        if self.pid > 0:
            with contextlib.suppress(OSError):
                os.killpg(self.pid, signal.SIGKILL)
            with contextlib.suppress(ChildProcessError, OSError):
                os.waitpid(self.pid, 0)
            self.pid = -1
