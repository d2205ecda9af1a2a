"""The `soar` command line: one typer app; each area registers its own commands.

Command modules stay light at import (heavy imports such as torch or open3d wait until a
command runs), so `soar --help` and the service start fast.
"""

from __future__ import annotations

import importlib

import typer

# Each module exposes `register(app: typer.Typer) -> None`.
COMMAND_MODULES = (
    "soar.data.cli",  # soar data synth | stats
    "soar.cli_eval",  # soar eval
    "soar.cli_map",  # soar localize
    "soar.mapbuild",  # soar map build
    "soar_paper.cli",  # soar paper train | build | export | eval (the paper network, optional)
    "soar_service.cli",  # soar serve
)


def build_app() -> typer.Typer:
    app = typer.Typer(
        name="soar",
        help="SOAR: LiDAR relocalization for UAVs (data, training, maps, service).",
        no_args_is_help=True,
        add_completion=False,
        pretty_exceptions_show_locals=False,
    )

    @app.command()
    def version() -> None:
        """Print the SOAR version."""
        from soar import __version__

        typer.echo(__version__)

    for name in COMMAND_MODULES:
        importlib.import_module(name).register(app)
    return app


def main() -> None:
    build_app()()


if __name__ == "__main__":
    main()
