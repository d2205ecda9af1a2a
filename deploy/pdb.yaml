# Voluntary disruptions (node drains, upgrades) take one replica at a time: its map ids
# move to the others and come back when it returns.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: soar
  labels: {app: soar}
spec:
  maxUnavailable: 1
  selector:
    matchLabels: {app: soar}
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: soar-router
  labels: {app: soar-router}
spec:
  minAvailable: 1
  selector:
    matchLabels: {app: soar-router}
