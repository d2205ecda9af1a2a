# The shared map store: versioned map packages, written atomically (a hidden directory
# renamed into place) by map-build Jobs (mapbuild-job.yaml), read by every replica.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: soar-maps
  labels: {app: soar}
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests:
      storage: 20Gi
---
# Recorded flights, one directory per scene (the layout `soar data synth` writes), read by
# map-build Jobs.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: soar-scenes
  labels: {app: soar-mapbuild}
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests:
      storage: 100Gi
