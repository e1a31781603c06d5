"""How a run stops on a signal: Ctrl-C (SIGINT) at once, SIGTERM (a scheduler's preemption) at the end of the
chunk under way, each raising :class:`Interrupted` once the last finished chunk's checkpoint is on disk.

A process that started with a signal ignored (the POSIX convention for background jobs: ``cmd &`` in a script
inherits SIGINT ignored) keeps ignoring it for the whole run: no handler is installed for it. Signals reach
only the main thread, so elsewhere nothing is installed either.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from pathlib import Path


class Interrupted(KeyboardInterrupt):
    """A run stopped by a signal after ``done`` of ``total`` iterations: Ctrl-C (SIGINT, ``signum`` 2) at once,
    SIGTERM (``signum`` 15, what schedulers send to preempt) at the end of the chunk it arrived in. With
    ``out``, the checkpoint of iteration ``done`` is on disk and the same call resumes from it."""

    def __init__(self, done: int, total: int, out: Path | None, signum: int = signal.SIGINT):
        super().__init__(f"interrupted at {done}/{total} iterations")
        self.done, self.total, self.out, self.signum = done, total, out, int(signum)


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()  # elsewhere Python delivers no signals


@contextlib.contextmanager
def sigint_deferred() -> Iterator[None]:
    """Hold back SIGINT for the block (it is raised when the block ends), so that a Ctrl-C never lands
    between the checkpoint and ``metrics.csv`` of one chunk. A process that started with SIGINT ignored (the
    POSIX convention for background jobs) keeps ignoring it: no handler is installed."""
    if not _main_thread() or signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        yield
        return
    caught: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught:
        raise KeyboardInterrupt


@contextlib.contextmanager
def sigterm_at_chunk_end() -> Iterator[Callable[[], int | None]]:
    """Within the block SIGTERM only records that it came; the yielded function tells (its signal number, or
    ``None``), and the run stops at the end of the chunk, after its checkpoint. The previous handler is back
    afterwards. A process that started with SIGTERM ignored keeps ignoring it."""
    got: list[int] = []
    if not _main_thread() or signal.getsignal(signal.SIGTERM) is signal.SIG_IGN:
        yield lambda: None
        return
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: got.append(signum))
    try:
        yield lambda: got[0] if got else None
    finally:
        signal.signal(signal.SIGTERM, previous)
