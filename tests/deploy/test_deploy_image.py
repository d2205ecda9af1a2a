"""The container images as far as this machine can check them without building (no base
image can be pulled here): the Dockerfile's stages, the build context, and the service
running the way the runtime image runs it, with torch and open3d absent."""

from __future__ import annotations

import fnmatch
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DOCKERFILE = (ROOT / "Dockerfile").read_text()


def stage(name: str) -> str:
    m = re.search(rf"^FROM \S+ AS {name}\n(.*?)(?=^FROM |\Z)", DOCKERFILE, re.M | re.S)
    assert m, name
    return "\n".join(line for line in m.group(1).splitlines() if not line.lstrip().startswith("#"))


def ignored(path: str) -> bool:
    """Docker's rule, enough for these patterns: the last matching line wins, `!` re-includes."""
    out = False
    for line in (ROOT / ".dockerignore").read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        neg, pat = line.startswith("!"), line.lstrip("!")
        parts = Path(path).parts
        prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
        if any(fnmatch.fnmatch(p, pat) or fnmatch.fnmatch(p, pat.removeprefix("**/")) for p in prefixes):
            out = not neg
    return out


def test_runtime_stage_is_light_and_init_wrapped():
    runtime = stage("runtime")
    assert "torch" not in runtime and "[train" not in runtime and "open3d" not in runtime
    assert 'ENTRYPOINT ["tini", "--", "soar", "serve"]' in runtime
    assert "assets/demo_checkpoint.pt" in runtime  # the torch checkpoint is removed from the runtime image
    assert re.search(r"^USER 10001$", runtime, re.M)
    base = re.search(r"^ARG PYTHON_IMAGE=(\S+)", DOCKERFILE, re.M).group(1)
    assert re.fullmatch(r"python:\d+\.\d+\.\d+-slim-\w+", base), base


def test_build_context_keeps_out_the_heavy_paths_and_keeps_what_is_copied():
    for heavy in [".venv", ".git", "data", "runs", ".tools", "runs/town/last.pt", "model/x/ckpt.pt"]:
        assert ignored(heavy), heavy
    for src in re.findall(r"^COPY (?!--from)(.+) \S+$", DOCKERFILE, re.M):
        for path in src.split():
            assert not ignored(path), path


BLOCKED_RUN = r"""
import importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "open3d"):
            raise ImportError(f"{name} is not in the runtime image")
sys.meta_path.insert(0, Block())

from pathlib import Path
import httpx
from soar_service.settings import bundled_map_store
from support.service import running_service

scan = next((Path(sys.argv[1]) / "scans").glob("*.bin")).read_bytes()
with running_service(bundled_map_store(), preload=["demo"]) as svc:
    r = httpx.post(f"{svc.http_url}/v1/maps/demo/localize", content=scan,
                   headers={"content-type": "application/x-kitti-bin"}, timeout=60)
    assert r.status_code == 200, r.text
    assert r.json()["map_id"] == "demo"
assert not {"torch", "open3d"} & set(sys.modules)
print("served without torch")
"""


SUPPORT_ENV = {
    **os.environ,
    "PYTHONPATH": os.pathsep.join([str(ROOT / "tests"), os.environ.get("PYTHONPATH", "")]),
}


def test_service_serves_with_torch_and_open3d_blocked():
    scans = ROOT / "model" / "soar" / "assets" / "demo_scans"
    out = subprocess.run(
        [sys.executable, "-c", BLOCKED_RUN, str(scans)],
        capture_output=True,
        text=True,
        timeout=180,
        # The tests' support package (running_service) lives in tests/, on no package path.
        env={
            **os.environ,
            "PYTHONPATH": os.pathsep.join([str(ROOT / "tests"), os.environ.get("PYTHONPATH", "")]),
        },
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert "served without torch" in out.stdout
