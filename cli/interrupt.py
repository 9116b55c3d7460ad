"""Honest interrupts: SIGINT / SIGTERM end a command with a non-zero status and one line.

Why this module exists: typer (``typer.core._main``) turns a ``KeyboardInterrupt`` into
``Exit(130)``, and with ``standalone_mode=False`` (which :func:`ecsv_recon_cli.main.main`
uses to print its own one-line errors) it *returns* that 130 instead of exiting, so a
Ctrl-C used to end ``ecsv-recon fuse`` with status 0 and no message. SIGTERM was not
handled at all (the process died without a word).

:func:`install` replaces the SIGINT and SIGTERM handlers with one that remembers the signal
and raises :class:`Interrupted` (a ``KeyboardInterrupt``, so every ``finally`` of the
library runs: temporary files are removed, the TTT prefetch thread is shut down, the
ORB-SLAM3 child is killed). The progress reporters of the CLI call :func:`note_start`,
:func:`note_advance` and :func:`note_end`, so :func:`message` can say which stage stopped
where. The exit status is ``128 + signal`` (130 for SIGINT, 143 for SIGTERM).
"""

from __future__ import annotations

import os
import signal
import threading

#: what rerunning an interrupted command does, by command name (default: resumes)
RERUN = {
    "fuse": "rerun the same command to resume (finished stages are reused, TTT continues from its last "
            "epoch checkpoint)",
    "depth": "rerun the same command to resume (finished stages are reused, TTT continues from its last "
             "epoch checkpoint)",
    "train-backbone": "rerun the same command to resume from the last checkpoint (OUT.pt.ckpt, every 100 steps)",
    "poses": "no pose file was written; rerun the same command to estimate the poses again",
    "compare-poses": "rerun the same command to run the comparison again",
    "batch": "rerun the same command: finished clips and stages are reused",
}


class Interrupted(KeyboardInterrupt):
    """Raised in the main thread by SIGINT or SIGTERM; ``signum`` says which."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class _State:
    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.signum: int | None = None
        self.repeats = 0  # signals after the first
        self.stage: str | None = None
        self.total: int | None = None
        self.done = 0
        self.epoch: float | None = None
        self.finished = False
        self.raised_again = False


_state = _State()


def _handler(signum, frame) -> None:  # noqa: ARG001 - signal handler signature
    """The first signal raises :class:`Interrupted`. A second one, while that unwinds, is
    ignored: raised inside a ``finally`` it would cut the clean-up short (the TTT threads
    still inside torch when the interpreter exits abort it, status 134). A third one exits
    at once, without the clean-up."""
    if _state.signum is None:
        _state.signum = signum
        raise Interrupted(signum)
    _state.repeats += 1
    if _state.repeats == 1:
        os.write(2, b"\necsv-recon: cleaning up; interrupt again to exit without clean-up\n")
    else:
        os.write(2, b"ecsv-recon: interrupted again; exiting without clean-up\n")
        os._exit(exit_code(_state.signum))


_previous: dict[int, object] = {}


def install() -> None:
    """Route SIGINT and SIGTERM to :class:`Interrupted` (main thread only; else a no-op)."""
    _state.reset()
    if threading.current_thread() is not threading.main_thread():
        return
    for sig in (signal.SIGINT, signal.SIGTERM):
        _previous[sig] = signal.signal(sig, _handler)


def uninstall() -> None:
    """Put back the handlers :func:`install` replaced (for in-process callers such as tests)."""
    if threading.current_thread() is not threading.main_thread():
        return
    while _previous:
        sig, old = _previous.popitem()
        signal.signal(sig, old if old is not None else signal.SIG_DFL)


def _raise_if_swallowed() -> None:
    """Raise the signal's :class:`Interrupted` again if the run goes on after it. The handler
    raises wherever the main thread is, and inside a weakref callback or a ``__del__`` Python
    ignores the exception ("Exception ignored in ...": an audit saw a Ctrl-C in the export
    stage lost that way); a progress call comes only from code that runs on, never from the
    clean-up of an exception on its way out, so it is a safe place to raise it once more."""
    if _state.signum is not None and not _state.raised_again and threading.current_thread() is threading.main_thread():
        _state.raised_again = True
        raise Interrupted(_state.signum)


def note_start(stage: str, total: int | None = None) -> None:
    _raise_if_swallowed()
    _state.stage, _state.total, _state.done, _state.epoch, _state.finished = stage, total, 0, None, False


def note_advance(n: int = 1, **metrics: float) -> None:
    _raise_if_swallowed()
    _state.done += n
    if "epoch" in metrics:
        _state.epoch = metrics["epoch"]


def note_end() -> None:
    _state.finished = True


def received() -> int | None:
    """The signal that interrupted this command, or None."""
    return _state.signum


def exit_code(signum: int | None) -> int:
    return 128 + (signum or signal.SIGINT)


def where() -> str:
    """'in stage X at 3/10 (epoch 2)', 'after stage X finished' or 'before the first stage'."""
    s = _state
    if s.stage is None:
        return "before the first stage started"
    if s.finished:
        return f"after stage '{s.stage}' finished"
    at = f" at {s.done}/{s.total}" if s.total else f" after {s.done} item(s)" if s.done else " at its start"
    epoch = f" (epoch {int(s.epoch)})" if s.epoch is not None else ""
    return f"in stage '{s.stage}'{at}{epoch}"


def message(command: str | None, signum: int | None) -> str:
    """The one line printed for an interrupted command (without the 'ecsv-recon:' prefix)."""
    name = signal.Signals(signum).name if signum else "SIGINT"
    rerun = RERUN.get(command or "", "rerun the same command to resume")
    return f"interrupted by {name} {where()}; completed outputs are kept, {rerun}"
