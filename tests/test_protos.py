"""The wire contract: protos lint clean with buf, and the generated code is not stale."""

from __future__ import annotations

import filecmp
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BUF = ROOT / ".tools" / "node_modules" / ".bin" / "buf"
GENERATED = ROOT / "clients" / "python" / "soar_client" / "proto"

needs_buf = pytest.mark.skipif(
    not BUF.exists(), reason="buf not installed (scripts/install.sh puts it in .tools/)"
)


def _buf_lint(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(BUF), "lint", str(path)], capture_output=True, text=True, timeout=120, cwd=ROOT
    )


@needs_buf
def test_buf_lint_clean() -> None:
    res = _buf_lint(ROOT / "protos")
    assert res.returncode == 0, res.stdout + res.stderr


@needs_buf
def test_buf_lint_catches_a_violation(tmp_path: Path) -> None:
    """The lint really runs our rules: a badly named message in a copy fails it."""
    copy = tmp_path / "protos"
    shutil.copytree(ROOT / "protos", copy)
    proto = copy / "soar" / "v1" / "localization.proto"
    proto.write_text(proto.read_text() + "\nmessage bad_name {\n  string x = 1;\n}\n")
    res = _buf_lint(copy)
    assert res.returncode != 0 and "bad_name" in res.stdout + res.stderr


def _generate(out: Path) -> None:
    env = dict(os.environ, PYTHON=sys.executable)
    subprocess.run(
        ["bash", str(ROOT / "scripts" / "gen_protos.sh"), str(out)], check=True, env=env, timeout=120
    )


def test_generated_code_is_fresh(tmp_path: Path) -> None:
    _generate(tmp_path)
    names = sorted(p.name for p in tmp_path.iterdir())
    committed = sorted(p.name for p in GENERATED.iterdir() if p.is_file())
    assert names == committed, "file list differs: run scripts/gen_protos.sh"
    _, mismatch, errors = filecmp.cmpfiles(tmp_path, GENERATED, names, shallow=False)
    assert not mismatch and not errors, f"stale generated code {mismatch + errors}: run scripts/gen_protos.sh"


def test_staleness_check_notices_a_changed_proto(tmp_path: Path) -> None:
    """Generating from an edited proto gives different code: the freshness test can fail."""
    root = tmp_path / "repo"
    shutil.copytree(ROOT / "protos", root / "protos")
    shutil.copytree(ROOT / "scripts", root / "scripts")
    proto = root / "protos" / "soar" / "v1" / "localization.proto"
    proto.write_text(proto.read_text().replace("bytes payload = 1;", "bytes payload = 1;\n  uint32 crc = 9;"))
    out = tmp_path / "out"
    env = dict(os.environ, PYTHON=sys.executable)
    subprocess.run(
        ["bash", str(root / "scripts" / "gen_protos.sh"), str(out)], check=True, env=env, timeout=120
    )
    assert not filecmp.cmp(out / "localization_pb2.py", GENERATED / "localization_pb2.py", shallow=False)


def test_generated_imports_are_rewritten() -> None:
    for f in GENERATED.glob("*.py"):
        assert "from soar.v1 import" not in f.read_text(), f.name
