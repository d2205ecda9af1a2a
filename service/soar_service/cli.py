"""`soar serve`: gRPC and REST in one process (flags override `SOAR_*` settings)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

if TYPE_CHECKING:
    from soar_service.settings import Settings


def register(app: typer.Typer) -> None:
    """Add `soar serve` to the root app."""
    app.command()(serve)


def serve(
    host: Annotated[str | None, typer.Option(help="Bind address [SOAR_HOST]")] = None,
    grpc_port: Annotated[int | None, typer.Option(help="gRPC port [SOAR_GRPC_PORT, 50051]")] = None,
    http_port: Annotated[int | None, typer.Option(help="HTTP port [SOAR_HTTP_PORT, 8080]")] = None,
    map_store: Annotated[
        Path | None, typer.Option(help="Map store directory [SOAR_MAP_STORE; default: the bundled maps]")
    ] = None,
    pin: Annotated[list[str] | None, typer.Option(help="Serve MAP_ID=VERSION (repeatable)")] = None,
    preload: Annotated[list[str] | None, typer.Option(help="Map to load before ready (repeatable)")] = None,
    memory_budget_mb: Annotated[float | None, typer.Option(help="Memory budget for loaded maps")] = None,
    pool_size: Annotated[int | None, typer.Option(help="Worker threads for inference")] = None,
    queue_size: Annotated[int | None, typer.Option(help="Requests that may wait for a worker")] = None,
    admin_token: Annotated[str | None, typer.Option(help="Bearer token for admin calls")] = None,
    log_format: Annotated[str | None, typer.Option(help="json | text")] = None,
    grpc_only: Annotated[bool, typer.Option("--grpc-only", help="Serve gRPC alone")] = False,
    http_only: Annotated[bool, typer.Option("--http-only", help="Serve REST alone")] = False,
    print_config: Annotated[bool, typer.Option("--print-config", help="Print the effective config")] = False,
) -> None:
    """Serve localization over gRPC and REST; with no configuration, the bundled demo map."""
    if grpc_only and http_only:
        raise typer.BadParameter("--grpc-only and --http-only exclude each other")
    flags: dict[str, Any] = {
        "host": host,
        "grpc_port": grpc_port,
        "http_port": http_port,
        "map_store": map_store,
        "preload": preload or None,
        "memory_budget_mb": memory_budget_mb,
        "pool_size": pool_size,
        "queue_size": queue_size,
        "admin_token": admin_token,
        "log_format": log_format,
    }
    settings = _settings(flags, pin, grpc_only=grpc_only, http_only=http_only)
    if print_config:
        _print_config(settings)
        return
    _run(settings)


def _settings(flags: dict[str, Any], pin: list[str] | None, *, grpc_only: bool, http_only: bool) -> Settings:
    """The `SOAR_*` settings with the flags given on top; a bad value exits with status 2."""
    from pydantic import ValidationError

    from soar_service.settings import Settings, parse_pins

    try:
        if pin:
            flags["pinned"] = parse_pins(pin)
        if grpc_only:
            flags["enable_http"] = False
        if http_only:
            flags["enable_grpc"] = False
        return Settings(**{k: v for k, v in flags.items() if v is not None})
    except (ValidationError, ValueError) as exc:
        typer.echo(f"invalid configuration: {exc}", err=True)
        raise typer.Exit(2) from exc


def _print_config(settings: Settings) -> None:
    """The effective settings as JSON, the store resolved and the admin token masked."""
    dump = settings.model_dump(mode="json")
    dump["map_store"] = str(settings.store)
    dump["admin_token"] = "***" if settings.admin_token else ""
    typer.echo(json.dumps(dump, indent=2))


def _run(settings: Settings) -> None:
    """Log as configured and serve until stopped; a port that cannot be bound exits with 1."""
    from soar_service.logs import setup_logging

    setup_logging(settings.log_format, settings.log_level)
    # Imported once logging is set up, so whatever the service logs as it loads is formatted.
    from soar_service.server import serve as run

    try:
        run(settings)
    except OSError as exc:
        typer.echo(f"cannot start the service: {exc}", err=True)
        raise typer.Exit(1) from exc
