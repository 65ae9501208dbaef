"""What the commands share on the terminal: the stderr console, progress reporting (a rich
bar on a terminal, one plain line per item in a log), the results table."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from rich.console import Console
from rich.table import Table

EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT = 0, 1, 2
err_console = Console(stderr=True)


def say(text: str) -> None:
    """A plain line on stderr (no rich markup: cavity strings hold brackets and colons), never
    folded at the console's width: a message in a log or a pipe stays one line that grep finds
    (rich would fold it at 80 columns wherever a path happens to end)."""
    err_console.print(text, markup=False, highlight=False, soft_wrap=True)


@contextmanager
def progress_reporter(description: str) -> Iterator[Callable[[int, int, str], None]]:
    """A ``progress(done, total, label)`` callback for the engine and the session layer: a rich
    bar on stderr when it is a terminal, else one plain line per finished item (for the logs
    of headless runs, where rich draws nothing)."""
    t0 = time.perf_counter()
    if not err_console.is_terminal:
        def line(done: int, total: int, label: str) -> None:
            say(f"{description} [{done}/{total}] {label} ({time.perf_counter() - t0:.0f} s)")

        yield line
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn  # lazy: a terminal's bar only

    bar = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TextColumn("{task.fields[item]}"), TimeElapsedColumn(), console=err_console)
    task = bar.add_task(description, total=None, item="")

    def update(done: int, total: int, label: str) -> None:
        bar.update(task, completed=done, total=total, item=label)

    with bar:
        yield update


def fmt_dims(d: dict) -> str:
    parts = []
    for k, v in d.items():
        if isinstance(v, list):
            parts.append(f"{k}={'x'.join(f'{x:.1f}' for x in v)}")
        elif isinstance(v, float):
            parts.append(f"{k}={v:.1f}")
        else:
            parts.append(f"{k}={v}")
    return ", ".join(parts) or "–"


def print_results(records: list[dict], title: str) -> None:
    """The results table (one row per sample and gripper) on stdout."""
    table = Table(title=title)
    for col in ("sample", "gripper", "family", "dimensions (mm, full lengths)", "BIC", "truth"):
        table.add_column(col)
    for r in records:
        truth = r.get("truth", "")
        mark = "" if not truth else (" ✓" if r.get("metrics", {}).get("family_correct") else " ✗")
        table.add_row(r["sample"], r["gripper"], r["family"], fmt_dims(r["dimensions_mm"]),
                      "" if r["bic"] is None else f"{r['bic']:.2f}", truth + mark)
    Console().print(table)
