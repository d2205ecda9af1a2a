# Scale the replicas on CPU: localization is CPU-bound (SOAR_POOL_SIZE workers, one ORT
# thread each, against a request of 2 cores). At most 6: the router has six slots.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: soar
  labels: {app: soar}
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: StatefulSet
    name: soar
  minReplicas: 3
  maxReplicas: 6
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
  behavior:
    # Each change moves about 1/N of the map ids, which then load on their new replica:
    # scale up one pod at a time and down slowly, so load spikes do not churn the ring.
    scaleUp:
      stabilizationWindowSeconds: 60
      policies:
        - {type: Pods, value: 1, periodSeconds: 120}
    scaleDown:
      stabilizationWindowSeconds: 600
      policies:
        - {type: Pods, value: 1, periodSeconds: 300}
