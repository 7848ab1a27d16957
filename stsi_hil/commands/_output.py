"""What every command prints besides its result: progress bars and ``wrote PATH`` lines.

Both go to stderr, so that stdout holds only the result (a table, or the JSON object of
``--json``) whatever else is shown. A progress bar is drawn only when stderr is a
terminal and ``--quiet`` is not given (``STSI_PROGRESS=1`` draws it anyway, e.g. to see it
under a pager or a test; ``STSI_PROGRESS=0`` never); it disappears when the work ends.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

__all__ = ["wrote", "progress", "progress_enabled", "Bar"]


def wrote(*paths) -> None:
    """``wrote PATH``, one line each, on stderr: every file a command writes is named."""
    for p in paths:
        if p is not None:
            print(f"wrote {p}", file=sys.stderr, flush=True)


def progress_enabled(args) -> bool:
    """Whether to draw progress bars: not with ``--quiet``; ``STSI_PROGRESS`` 1/0 forces
    on/off; else only when stderr is a terminal."""
    if getattr(args, "quiet", False):
        return False
    forced = os.environ.get("STSI_PROGRESS", "").strip()
    if forced in ("0", "1"):
        return forced == "1"
    return sys.stderr.isatty()


class Bar:
    """One task of a progress display; a no-op when progress is off."""

    def __init__(self, progress=None, task=None):
        self._progress, self._task = progress, task

    def update(self, *, completed: float | None = None, total: float | None = None, **kw):
        """Set how far the work is (``completed`` of ``total``) or its description."""
        if self._progress is not None:
            self._progress.update(self._task, completed=completed, total=total, **kw)

    def advance(self, n: float = 1.0) -> None:
        """One more step done."""
        if self._progress is not None:
            self._progress.advance(self._task, n)

    def say(self, text: str) -> None:
        """Show ``text`` as what is being done now."""
        if self._progress is not None:
            self._progress.update(self._task, description=" ".join(str(text).split())[:60])


@contextlib.contextmanager
def progress(
    args,
    description: str,
    *,
    total: float | None = None,
    poll: Callable[[Bar], None] | None = None,
) -> Iterator[Bar]:
    """A progress bar on stderr for work that can take more than two seconds.

    Parameters
    ----------
    args : argparse.Namespace
        The command's arguments (``--quiet``).
    description : str
        What is being done.
    total : float, optional
        Steps in all (None: an activity bar with the elapsed time).
    poll : callable, optional
        Called with the :class:`Bar` four times a second from a thread of its own, to
        read how far work done elsewhere is (a run's cycle count) without the working
        thread calling anything.
    """
    if not progress_enabled(args):
        yield Bar()
        return
    # rich.progress only when a bar is drawn: it is not needed for --json in a pipe
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        Progress,
        SpinnerColumn,
        TaskProgressColumn,
        TextColumn,
        TimeElapsedColumn,
    )

    columns = [SpinnerColumn(), TextColumn("{task.description}"), BarColumn()]
    columns += [TaskProgressColumn(), TimeElapsedColumn()]
    console = Console(stderr=True, force_terminal=os.environ.get("STSI_PROGRESS") == "1")
    with Progress(*columns, console=console, transient=True, refresh_per_second=4) as p:
        bar = Bar(p, p.add_task(description, total=total))
        stop = threading.Event()
        thread = None
        if poll is not None:

            def watch():
                while not stop.wait(0.25):
                    with contextlib.suppress(Exception):  # a display, never a failure
                        poll(bar)

            thread = threading.Thread(target=watch, name="stsi-progress", daemon=True)
            thread.start()
        try:
            yield bar
        finally:
            stop.set()
            if thread is not None:
                thread.join(1.0)


def add_quiet(parser) -> None:
    """``--quiet``: no progress bars."""
    parser.add_argument("--quiet", action="store_true", help="no progress bars on stderr")


def existing(path: str | Path | None) -> Path | None:
    """``path`` as a Path when it names a file that exists (for ``wrote``)."""
    if path is None:
        return None
    p = Path(path)
    return p if p.exists() else None
