"""Readers of the deployment files shared by the tests (a module of its own, not conftest,
so that `import` finds it whatever other conftest files exist)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path
from typing import Any

import yaml

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def render_kustomization() -> list[dict[str, Any]]:
    """`kubectl kustomize deploy/` when kubectl is installed; otherwise the resources the
    kustomization lists plus its generated ConfigMap, which is all this one uses."""
    if shutil.which("kubectl"):
        out = subprocess.run(
            ["kubectl", "kustomize", str(DEPLOY)], check=True, capture_output=True, text=True
        ).stdout
        return [d for d in yaml.safe_load_all(out) if d]
    kust = yaml.safe_load((DEPLOY / "kustomization.yaml").read_text())
    docs = [d for f in kust["resources"] for d in yaml.safe_load_all((DEPLOY / f).read_text()) if d]
    for gen in kust.get("configMapGenerator", []):
        data = {Path(f).name: (DEPLOY / f).read_text() for f in gen["files"]}
        docs.append(
            {"apiVersion": "v1", "kind": "ConfigMap", "metadata": {"name": gen["name"]}, "data": data}
        )
    return docs


def one(docs: list[dict[str, Any]], kind: str, name: str) -> dict[str, Any]:
    found = [d for d in docs if d["kind"] == kind and d["metadata"]["name"] == name]
    assert len(found) == 1, f"{kind}/{name}: {len(found)} found"
    return found[0]
