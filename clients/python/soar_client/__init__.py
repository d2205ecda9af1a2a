"""Light SOAR client for drones: scan codec, gRPC client and CLI."""
