# The shared map store: versioned map packages, written atomically by `soar export`
# (a hidden directory renamed into place), read by every replica.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: soar-maps
  labels: {app: soar}
spec:
  accessModes: [ReadOnlyMany, ReadWriteMany]
  resources:
    requests:
      storage: 20Gi
