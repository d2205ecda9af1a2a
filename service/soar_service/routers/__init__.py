"""The REST API by resource: maps, localize, admin, health; ``rest_app.create_app`` mounts them."""

from soar_service.routers import admin, health, localize, maps

__all__ = ["admin", "health", "localize", "maps"]
