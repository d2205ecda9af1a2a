"""The Kubernetes manifests: valid against the API schemas, and holding what review asks of
them (restricted pods, probes on both protocols, drain on stop, pinned images, sizes)."""

from __future__ import annotations

from typing import Any

import kubernetes_validate
import pytest
from deploy_files import DEPLOY, one

# The oldest Kubernetes minor still maintained when these were written, and the newest known.
VERSIONS = ["1.30.0", "1.37.0"]


def pod_templates(docs: list[dict[str, Any]]) -> list[tuple[str, dict[str, Any]]]:
    return [
        (
            f"{d['kind']}/{d['metadata'].get('name') or d['metadata'].get('generateName')}",
            d["spec"]["template"],
        )
        for d in docs
        if d["kind"] in ("Deployment", "StatefulSet", "Job")
    ]


def test_kustomization_renders_the_serving_stack(rendered):
    kinds = sorted(f"{d['kind']}/{d['metadata']['name']}" for d in rendered)
    for want in [
        "StatefulSet/soar",
        "Deployment/soar-router",
        "Service/soar",
        "Service/soar-router",
        "PodDisruptionBudget/soar",
        "PodDisruptionBudget/soar-router",
        "HorizontalPodAutoscaler/soar",
        "ConfigMap/soar-config",
        "PersistentVolumeClaim/soar-maps",
    ]:
        assert want in kinds, kinds
    # The generated router ConfigMap holds the file the smoke test runs, byte for byte.
    router_cm = [
        d for d in rendered if d["kind"] == "ConfigMap" and d["metadata"]["name"].startswith("soar-router")
    ]
    assert router_cm[0]["data"]["haproxy.cfg"] == (DEPLOY / "haproxy.cfg").read_text()


@pytest.mark.parametrize("version", VERSIONS)
def test_every_manifest_validates(rendered, mapbuild_job, version):
    for doc in [*rendered, mapbuild_job]:
        kubernetes_validate.validate(doc, version, strict=True)


def test_pods_pass_the_restricted_profile(rendered, mapbuild_job):
    for name, tpl in pod_templates([*rendered, mapbuild_job]):
        pod = tpl["spec"]["securityContext"]
        assert pod["runAsNonRoot"] is True and pod["runAsUser"] != 0, name
        assert pod["seccompProfile"]["type"] == "RuntimeDefault", name
        assert tpl["spec"]["automountServiceAccountToken"] is False, name
        for c in tpl["spec"]["containers"]:
            sc = c["securityContext"]
            assert sc["allowPrivilegeEscalation"] is False, name
            assert sc["capabilities"]["drop"] == ["ALL"] and not sc["capabilities"].get("add"), name
            assert sc["readOnlyRootFilesystem"] is True, name
            assert "privileged" not in sc and "hostNetwork" not in tpl["spec"], name


def test_images_are_pinned_and_sized(rendered, mapbuild_job):
    for name, tpl in pod_templates([*rendered, mapbuild_job]):
        for c in tpl["spec"]["containers"]:
            repo, _, tag = c["image"].rpartition(":")
            assert repo and tag and tag != "latest" and "/" not in tag, f"{name}: {c['image']}"
            res = c["resources"]
            assert {"cpu", "memory"} <= set(res["requests"]) and "memory" in res["limits"], name


def test_replicas_probe_grpc_and_http_and_drain(rendered):
    sts = one(rendered, "StatefulSet", "soar")
    spec = sts["spec"]["template"]["spec"]
    c = spec["containers"][0]
    assert c["livenessProbe"]["grpc"]["port"] == 50051
    assert c["startupProbe"]["grpc"]["port"] == 50051
    assert c["readinessProbe"]["httpGet"]["path"] == "/readyz"
    sleep = int(c["lifecycle"]["preStop"]["exec"]["command"][-1])
    cfg = one(rendered, "ConfigMap", "soar-config")["data"]
    grace = float(cfg["SOAR_SHUTDOWN_GRACE_S"]) + float(cfg["SOAR_DRAIN_DELAY_S"])
    assert spec["terminationGracePeriodSeconds"] >= sleep + grace + 5  # and a margin to exit
    # The HPA owns the replica count: a count here would reset it on every apply.
    assert "replicas" not in sts["spec"]
    keys = {t["topologyKey"] for t in spec["topologySpreadConstraints"]}
    assert keys == {"kubernetes.io/hostname", "topology.kubernetes.io/zone"}


def test_replica_memory_covers_its_budget(rendered):
    """The memory limit holds the process, the map budget and every worker's request at
    once, with the numbers deploy/measure_memory.py measured (docs/deploy.md)."""
    base_mib, rss_per_estimated_mb, request_mib = 123, 45 / 82, 64
    cfg = one(rendered, "ConfigMap", "soar-config")["data"]
    c = one(rendered, "StatefulSet", "soar")["spec"]["template"]["spec"]["containers"][0]
    limit = c["resources"]["limits"]["memory"]
    assert limit.endswith("Mi") and c["resources"]["requests"]["memory"] == limit
    need = base_mib + float(cfg["SOAR_MEMORY_BUDGET_MB"]) * rss_per_estimated_mb
    need += int(cfg["SOAR_POOL_SIZE"]) * request_mib
    assert int(limit[:-2]) >= need


def test_selectors_find_their_pods(rendered):
    labels = {
        d["metadata"]["name"]: d["spec"]["template"]["metadata"]["labels"]
        for d in rendered
        if "template" in d.get("spec", {})
    }

    def matches(selector: dict[str, str]) -> bool:
        return any(selector.items() <= lab.items() for lab in labels.values())

    for d in rendered:
        if d["kind"] == "Service":
            assert matches(d["spec"]["selector"]), d["metadata"]["name"]
        if d["kind"] == "PodDisruptionBudget":
            assert matches(d["spec"]["selector"]["matchLabels"]), d["metadata"]["name"]
    hpa = one(rendered, "HorizontalPodAutoscaler", "soar")
    target = hpa["spec"]["scaleTargetRef"]
    sts = one(rendered, target["kind"], target["name"])
    headless = one(rendered, "Service", sts["spec"]["serviceName"])
    assert headless["spec"]["clusterIP"] == "None"
    assert hpa["spec"]["metrics"][0]["resource"]["name"] == "cpu"


def test_entries_from_outside(rendered):
    ext = one(rendered, "Service", "soar-external")
    assert ext["spec"]["type"] == "LoadBalancer" and ext["spec"]["selector"] == {"app": "soar-router"}
    import yaml

    docs = [d for d in yaml.safe_load_all((DEPLOY / "gateway-example.yaml").read_text()) if d]
    kinds = {d["kind"]: d for d in docs}
    assert {"Gateway", "GRPCRoute", "HTTPRoute"} <= set(kinds)
    backends = [b for r in kinds["GRPCRoute"]["spec"]["rules"] for b in r["backendRefs"]]
    assert backends == [{"name": "soar-router", "port": 50051}]
