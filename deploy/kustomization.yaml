# The serving stack: `kubectl apply -k deploy/`. Map builds are separate Jobs, created on
# demand: `kubectl create -f deploy/mapbuild-job.yaml` (docs/deploy.md).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - configmap.yaml
  - pvc.yaml
  - statefulset.yaml
  - service.yaml
  - service-external.yaml
  - router.yaml
  - pdb.yaml
  - hpa.yaml
configMapGenerator:
  - name: soar-router
    files: [haproxy.cfg]
# Pinned versions, the one place that names them: a release sets the registry (newName)
# and the tag, or the digest (`digest: sha256:...`, which wins over the tag), here only.
images:
  - name: soar
    newName: soar
    newTag: 0.1.0
  - name: haproxy
    newName: docker.io/library/haproxy
    newTag: 2.6.12
