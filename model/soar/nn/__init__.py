"""The SOAR network in torch."""
