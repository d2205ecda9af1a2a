"""The SOAR localization service: gRPC and REST over a registry of map packages."""
