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


def test_the_served_route_never_imports_the_paper_network() -> None:
    """Loading the demo map and localizing a scan through it, as the service does: no soar_paper."""
    code = (
        "import sys\n"
        "import soar_service.server, soar_service.rest_app\n"
        "from soar.assets import demo_map_dir\n"
        "from soar.mappkg import open_map\n"
        "from soar.warmup import synthetic_scan\n"
        "open_map(demo_map_dir()).localize(synthetic_scan(4000, seed=0))\n"
        "bad = sorted(m for m in sys.modules if m.startswith('soar_paper') or m in ('torch', 'open3d'))\n"
        "assert not bad, f'imported {bad}'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
