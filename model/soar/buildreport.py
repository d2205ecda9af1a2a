"""The last words of a map build: its evaluation table and where the package went."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer


def report(path: Path, summary: dict[str, Any], timings: dict[str, float], total: float) -> None:
    if summary.get("sequences"):
        from rich.console import Console

        from soar.evaluate import results_table

        Console(stderr=True).print(results_table(summary["sequences"], title=f"map {path.parent.name}"))
    phases = ", ".join(f"{k} {v:.0f} s" for k, v in timings.items())
    typer.echo(f"wrote {path} in {total:.0f} s ({phases})")
