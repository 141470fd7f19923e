"""The human tables of the commands (rich), built one way: named columns, text cells, the columns
that hold names left-aligned and the numbers right-aligned."""
from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

from radarlabel.lazy import lazy_import

rich_console = lazy_import("rich.console")
rich_table = lazy_import("rich.table")


def table(title: str, columns: Sequence[str], rows: Iterable[Sequence[str]], left: Iterable[str]) -> Any:
    """A rich Table of `rows`; the columns named in `left` are left-aligned, the others right-aligned."""
    left = set(left)
    t = rich_table.Table(title=title)
    for col in columns:
        t.add_column(col, justify="left" if col in left else "right")
    for row in rows:
        t.add_row(*row)
    return t


def print_tables(*tables: Any) -> None:
    """Print the tables to stdout, one after the other."""
    console = rich_console.Console()
    for t in tables:
        console.print(t)
