"""One progress reporter for the offline stages and the commands.

Stages never print: they call ``report.step(text)`` around a long step (a spinner and the
elapsed time on a console) and ``report.note(text)`` for a progress line.  Commands pass a
:class:`ConsoleReporter`; library calls and tests get :data:`QUIET`.
"""

from __future__ import annotations

from contextlib import AbstractContextManager, contextmanager, nullcontext

from rich.console import Console
from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn


class Reporter:
    """Silent reporter (the interface): ``step`` is a context manager, ``note`` a line."""

    def step(self, text: str) -> AbstractContextManager:
        return nullcontext()

    def note(self, text: str) -> None:
        return None


class ConsoleReporter(Reporter):
    """Rich progress on a console: one spinner line with elapsed time per step."""

    def __init__(self, console: Console):
        self.console = console

    @contextmanager
    def step(self, text: str):
        with Progress(SpinnerColumn(), TextColumn("[bold]{task.description}"), BarColumn(bar_width=None),
                      TimeElapsedColumn(), console=self.console, transient=False) as prog:
            task = prog.add_task(text, total=None)
            yield prog
            prog.update(task, total=1, completed=1)

    def note(self, text: str) -> None:
        self.console.print(text, highlight=False)


QUIET = Reporter()


def reporter_for(console: Console | None) -> Reporter:
    """A console reporter, or QUIET for None."""
    return QUIET if console is None else ConsoleReporter(console)
