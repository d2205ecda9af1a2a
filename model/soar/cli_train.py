"""Command registration (filled in by the area that owns these commands)."""

import typer


def register(app: typer.Typer) -> None:
    """Add this area's commands to the root app."""
