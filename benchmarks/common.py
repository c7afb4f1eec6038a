"""What the benchmark scripts share (they run as scripts: ``python benchmarks/NAME.py``)."""

from __future__ import annotations

import json

from rich.console import Console
from rich.table import Table


def print_table(title: str, columns: list[str], rows: list[list[str]]) -> None:
    table = Table(title=title)
    for i, c in enumerate(columns):
        table.add_column(c, justify="left" if i == 0 else "right")
    for r in rows:
        table.add_row(*r)
    Console(width=max(150, Console().width)).print(table)


def emit_summary(summary: dict, path: str | None) -> None:
    """The one-line JSON summary every benchmark ends with (also written to ``path``)."""
    line = json.dumps(summary)
    if path:
        with open(path, "w") as f:
            f.write(line + "\n")
    print(line)
