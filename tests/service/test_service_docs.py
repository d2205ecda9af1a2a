"""The README's curl examples work when pasted: every fenced bash block of its "REST with curl"
section runs, in order, against a live server holding a map named `demo`."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from support import maps as testing
from support.service import running_service

DOC = Path(__file__).resolve().parents[2] / "README.md"
SECTION = "## REST with curl"
BLOCK = re.compile(r"^```bash\n(.*?)^```", re.S | re.M)


def bash_blocks(path: Path) -> list[str]:
    """The bash blocks of the curl section only (the README has set-up commands too)."""
    text = path.read_text()
    start = text.index(SECTION)
    end = text.find("\n## ", start + len(SECTION))
    return BLOCK.findall(text[start : end if end > 0 else None])


def test_docs_have_curl_examples() -> None:
    blocks = bash_blocks(DOC)
    assert sum("curl" in b for b in blocks) >= 5


@pytest.mark.skipif(shutil.which("curl") is None, reason="curl is not installed")
def test_curl_examples_run_against_a_live_server(tmp_path: Path) -> None:
    store = tmp_path / "store"
    testing.make_tiny_map(store, "demo")
    work = tmp_path / "work"
    work.mkdir()
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    with running_service(store, admin_token="change-me", preload=["demo"]) as svc:
        assert svc.registry.wait_ready(60)
        outputs = []
        for block in bash_blocks(DOC):
            script = block.replace("http://localhost:8080", svc.http_url)
            proc = subprocess.run(
                ["bash", "-euo", "pipefail", "-c", script],
                cwd=work,
                env=env,
                capture_output=True,
                text=True,
                timeout=60,
            )
            assert proc.returncode == 0, (
                f"block failed:\n{block}\nstdout: {proc.stdout}\nstderr: {proc.stderr}"
            )
            outputs.append(proc.stdout)
    text = "\n".join(outputs)
    assert '"map_id":"demo"' in text and '"request_id":"my-request-1"' in text
    assert '"code":"NOT_FOUND"' in text and "\n404\n" in text
    assert "soar_requests_total" in text and '"swapped":false' in text
