"""How the ``handover`` CLI writes: results on stdout, everything else on stderr, never cut.

Why the consoles are made per command. Rich sizes a console once, from the terminal it finds
on stdin, stdout or stderr, and falls back to 80 columns when there is none: a table piped to
a file, ``less`` or ``grep`` then lost its columns' ends (``plann…``, ``succe…``). A console from
:func:`stdout` or :func:`stderr` checks its own stream when it is made, and when that stream is not a
terminal it renders at :data:`PIPED_WIDTH`, so a table keeps its natural width and every cell
whole (no colour either: Rich leaves it out when the stream is no terminal). ``COLUMNS``, when
set, still wins: it is how a caller asks for a width. Machine-readable output stays ``--json``.

Why the help shows no ``<bool>``. Typer's Rich help puts a type placeholder beside every option,
flags included, so ``--json <bool>`` read as though it took a value, and ``--json true`` is then
refused. :func:`flags_without_placeholder` makes a flag's type column empty (a flag that was
given a ``metavar`` keeps it); options that take a value keep theirs.
"""

from __future__ import annotations

import os
from collections.abc import Callable

from rich.console import Console

PIPED_WIDTH = 10_000
"""Columns of a console whose stream is not a terminal: wider than any table the CLI prints,
and tables take their natural width, not the console's."""


def _console(stderr: bool) -> Console:
    console = Console(stderr=stderr)
    if not console.is_terminal and not os.environ.get("COLUMNS", "").isdigit():
        console.width = PIPED_WIDTH
    return console


def stdout() -> Console:
    """The console for a command's result (tables, the lines a caller may want to keep): stdout."""
    return _console(stderr=False)


def stderr() -> Console:
    """The console for progress, notes and errors: stderr, so a piped result stays clean."""
    return _console(stderr=True)


def lines(console: Console) -> Callable[[str], None]:
    """A ``progress`` callback that prints each line as it is: no markup, so a ``[...]`` in a
    service's note or an error message is shown, not taken for a style."""
    return lambda line: console.print(line, markup=False, highlight=False)


def flags_without_placeholder() -> None:
    """Show flags (``--json``, ``--loop``, ``--help``) without a value placeholder in the Rich help.

    Patches :class:`typer.core.TyperOption` once per process; idempotent."""
    from typer.core import TyperOption

    shown = TyperOption.display_type_rich
    if getattr(shown, "_handover_flags", False):
        return

    def display_type_rich(self, ctx):
        if self.is_flag and self.metavar is None:
            return None
        return shown(self, ctx)

    display_type_rich._handover_flags = True
    TyperOption.display_type_rich = display_type_rich
