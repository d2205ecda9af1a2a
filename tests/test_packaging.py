"""The root distribution installs as declared: every first-party package the model and the
service import is in it, and it requires everything the client it ships requires.
scripts/check_service_install.sh checks the same with a real `pip install .` (CI runs it)."""

from __future__ import annotations

import ast
import re
import tomllib
from pathlib import Path

from setuptools import find_namespace_packages, find_packages

ROOT = Path(__file__).resolve().parents[1]
FIRST_PARTY = {"soar", "soar_service", "soar_client"}


def _project(path: Path) -> dict:
    return tomllib.loads(path.read_text())


def _names(deps: list[str]) -> set[str]:
    return {re.split(r"[<>=!~\[; ]", d, maxsplit=1)[0].lower().replace("_", "-") for d in deps}


def _shipped() -> set[str]:
    find = _project(ROOT / "pyproject.toml")["tool"]["setuptools"]["packages"]["find"]
    finder = find_namespace_packages if find.get("namespaces", True) else find_packages  # as setuptools
    found = set()
    for where in find["where"]:
        found |= set(finder(ROOT / where, include=find["include"]))
    return found


def test_every_first_party_import_is_shipped() -> None:
    shipped = _shipped()
    missing = set()
    for src in [*(ROOT / "model").rglob("*.py"), *(ROOT / "service").rglob("*.py")]:
        if "build" in src.parts:
            continue
        for node in ast.walk(ast.parse(src.read_text())):
            mods = []
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                mods = [node.module]
            for mod in mods:
                top = mod.split(".")[0]
                # the package of the module (a submodule's parent when it is a plain module)
                pkg = mod if mod in shipped else mod.rsplit(".", 1)[0]
                if top in FIRST_PARTY and pkg not in shipped:
                    missing.add(f"{src.relative_to(ROOT)}: {mod}")
    assert not missing, sorted(missing)


def test_the_root_requires_what_the_shipped_client_requires() -> None:
    root = _names(_project(ROOT / "pyproject.toml")["project"]["dependencies"])
    client = _names(_project(ROOT / "clients/python/pyproject.toml")["project"]["dependencies"])
    assert client <= root, client - root
