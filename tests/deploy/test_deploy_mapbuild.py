"""Map builds as Jobs: the Job's command is one `soar map build` accepts, it writes into the
store the replicas read, and a version written the way a build writes it is picked up by a
running replica's hot reload, for a new map id and for a newer version of a known one."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import httpx
from deploy_files import DEPLOY, one
from support.service import running_service

from soar.mappkg import write_map_package

DEMO = Path(__file__).resolve().parents[2] / "model" / "soar" / "assets" / "maps" / "demo"


def test_job_command_uses_real_options(mapbuild_job):
    script = mapbuild_job["spec"]["template"]["spec"]["containers"][0]["args"][0]
    flags = set(re.findall(r"(--[a-z][a-z-]+)", script))
    soar = Path(sys.executable).with_name("soar")
    help_text = subprocess.run(
        [str(soar), "map", "build", "--help"], capture_output=True, text=True, check=True, timeout=120
    ).stdout
    assert flags and all(f in help_text for f in flags), (flags, help_text)


def test_job_writes_the_store_the_replicas_read(rendered, mapbuild_job):
    spec = mapbuild_job["spec"]
    assert spec["completionMode"] == "Indexed" and spec["completions"] == spec["parallelism"]
    job_vols = {v["name"]: v for v in spec["template"]["spec"]["volumes"]}
    sts = one(rendered, "StatefulSet", "soar")["spec"]["template"]["spec"]
    sts_vols = {v["name"]: v for v in sts["volumes"]}
    claim = sts_vols["maps"]["persistentVolumeClaim"]["claimName"]
    assert job_vols["maps"]["persistentVolumeClaim"] == {"claimName": claim}  # writable
    mounts = {m["name"]: m for m in spec["template"]["spec"]["containers"][0]["volumeMounts"]}
    assert not mounts["maps"].get("readOnly") and mounts["scenes"]["readOnly"]
    store = one(rendered, "ConfigMap", "soar-config")["data"]["SOAR_MAP_STORE"]
    assert mounts["maps"]["mountPath"] == store
    for v in job_vols.values():
        if "persistentVolumeClaim" in v:
            one(rendered, "PersistentVolumeClaim", v["persistentVolumeClaim"]["claimName"])
    assert (DEPLOY / "mapbuild-job.yaml").exists()


def publish(store: Path, map_id: str, version: str) -> None:
    """What the end of `soar map build` does: a new version, renamed into place."""
    src = sorted(p for p in DEMO.iterdir() if p.is_dir())[-1]
    manifest = json.loads((src / "manifest.json").read_text())
    manifest["map_id"] = map_id
    extra = {name: src / name for name in manifest.get("files", {})}  # a cell map's surface.npz
    write_map_package(store, manifest, src / "model.onnx", version=version, extra_files=extra)


def wait_for(url: str, want: str, timeout: float = 15.0) -> dict:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        r = httpx.get(url, timeout=5)
        if r.status_code == 200 and r.json().get("version") == want:
            return r.json()
        time.sleep(0.2)
    raise AssertionError(f"{url}: version {want} not seen in {timeout} s")


def test_a_running_replica_picks_up_built_versions(tmp_path):
    store = tmp_path / "maps"
    store.mkdir()
    with running_service(store, reload_interval_s=0.5) as svc:
        url = f"{svc.http_url}/v1/maps/town"
        assert httpx.get(url, timeout=5).status_code == 404
        publish(store, "town", "20270101T000000Z")
        wait_for(url, "20270101T000000Z")
        # Load it, then build a newer version: the loaded map swaps to it.
        assert httpx.post(f"{svc.http_url}/v1/admin/maps/town/load", timeout=30).status_code in (
            200,
            401,
            403,
        )
        publish(store, "town", "20270102T000000Z")
        wait_for(url, "20270102T000000Z")


def test_job_builds_one_tile_per_pod_into_one_staging_area(mapbuild_job):
    spec = mapbuild_job["spec"]
    container = spec["template"]["spec"]["containers"][0]
    script = container["args"][0]
    assert '--tile-index "$JOB_COMPLETION_INDEX"' in script and "--tile-size" in script
    # Every pod of one Job stages under the Job's name, inside the store (hidden: no map id).
    env = {e["name"]: e for e in container["env"]}
    assert env["BUILD_ID"]["valueFrom"]["fieldRef"]["fieldPath"] == (
        "metadata.labels['batch.kubernetes.io/job-name']"
    )
    assert '--staging "/maps/.staging/$BUILD_ID"' in script
    assert spec["completions"] == spec["parallelism"] == spec["maxFailedIndexes"]
