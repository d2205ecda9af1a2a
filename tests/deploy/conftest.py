"""Fixtures: the rendered kustomization and the map-build Job."""

from __future__ import annotations

from typing import Any

import pytest
import yaml
from deploy_files import DEPLOY, render_kustomization


@pytest.fixture(scope="session")
def rendered() -> list[dict[str, Any]]:
    return render_kustomization()


@pytest.fixture(scope="session")
def mapbuild_job() -> dict[str, Any]:
    return yaml.safe_load((DEPLOY / "mapbuild-job.yaml").read_text())
