"""The serving path and the drone client must never pull in torch."""

import subprocess
import sys

import pytest

LIGHT_MODULES = ["soar.geometry", "soar.pose", "soar_service", "soar_client", "soar_client.codec"]


@pytest.mark.parametrize("module", LIGHT_MODULES)
def test_imports_without_torch(module: str) -> None:
    code = (
        "import importlib, sys\n"
        f"importlib.import_module({module!r})\n"
        "bad = [m for m in ('torch', 'open3d') if m in sys.modules]\n"
        "assert not bad, f'imported {bad}'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
