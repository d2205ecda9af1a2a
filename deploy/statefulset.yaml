# The SOAR replicas. A StatefulSet rather than a Deployment: every pod keeps a stable name
# (soar-0, soar-1, ...) that the router lists as a fixed slot of its hash ring, so a
# restarted or rescheduled pod gets its own map ids back instead of reshuffling everyone's.
# The pods hold no state of their own; maps come read-only from the shared store.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: soar
  labels: {app: soar}
spec:
  serviceName: soar            # the headless Service that gives each pod its DNS name
  # No `replicas`: the HPA (hpa.yaml, 3 to 6) owns the count. With a value here every
  # `kubectl apply` would reset it and the HPA would scale again (the ring moving twice).
  # The first apply creates one pod and the HPA raises it to minReplicas within a minute.
  podManagementPolicy: Parallel  # pods are interchangeable: start and stop them all at once
  selector:
    matchLabels: {app: soar}
  template:
    metadata:
      labels: {app: soar}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # preStop (10 s) + SOAR_DRAIN_DELAY_S (5 s) + SOAR_SHUTDOWN_GRACE_S (20 s) + 10 s for
      # the process to stop its pools and exit: SIGKILL never cuts a drain short.
      terminationGracePeriodSeconds: 45
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      topologySpreadConstraints:
        # One node or zone going away takes as few replicas (and their warm maps) as possible.
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: DoNotSchedule
          labelSelector:
            matchLabels: {app: soar}
        - maxSkew: 1
          topologyKey: topology.kubernetes.io/zone
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels: {app: soar}
      containers:
        - name: soar
          image: soar:0.1.0
          imagePullPolicy: IfNotPresent
          envFrom:
            - configMapRef: {name: soar-config}
          env:
            - name: SOAR_ADMIN_TOKEN
              valueFrom:
                secretKeyRef: {name: soar-admin, key: token, optional: true}
            # Decoded surface layers, memory-mapped (soar.geometry.surface_cache): written once
            # per map version and pod, paged in as queries touch them, reclaimable under pressure.
            - {name: SOAR_CACHE_DIR, value: /var/cache/soar}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: http, containerPort: 8080}
          # grpc.health.v1 on "": SERVING once the preloaded maps are loaded and warmed.
          startupProbe:
            grpc: {port: 50051}
            periodSeconds: 2
            failureThreshold: 90   # preloading large maps may take a while
          # A gRPC server that stopped answering restarts the pod.
          livenessProbe:
            grpc: {port: 50051}
            periodSeconds: 10
            timeoutSeconds: 2
            failureThreshold: 3
          # /readyz (HTTP) is 503 while loading and while draining; the router checks it too.
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          lifecycle:
            # Keep serving while the pod leaves the endpoints and the router's DNS answer
            # (its resolver holds names for 10 s); SIGTERM and the drain come after.
            preStop:
              exec:
                command: ["sleep", "10"]
          # Measured with deploy/measure_memory.py --maps 4 (docs/deploy.md), on the grpc.aio
          # server: 123 MiB for the process, 45 MiB for the first demo map and 23 MiB for each
          # next one (the registry estimates 82 MB each), 10 MiB per request in flight for a
          # scan at the 60,000-voxel limit (peak 256 MiB with two of them on top of 4 maps).
          # 123 + 1536 MB budget x 45/82 (about 19 maps) + 2 workers x 64 (six times the
          # measured request, for scans unlike the probe's) = 1,094 MiB, +40 %: 1536Mi.
          # Memory request = limit: the pod is never the first one evicted under pressure.
          # No CPU limit: throttling would only add latency; SOAR_POOL_SIZE bounds the work.
          resources:
            requests: {cpu: "2", memory: 1536Mi}
            limits: {memory: 1536Mi}
          volumeMounts:
            - {name: maps, mountPath: /maps, readOnly: true}
            # The one writable corner of the store: reload markers, so that an admin reload
            # through the router reaches every replica (docs/service.md, hot reload).
            - {name: reload-markers, mountPath: /maps/.reload, subPath: .reload}
            - {name: tmp, mountPath: /tmp}
            - {name: cache, mountPath: /var/cache/soar}
          securityContext:
            runAsNonRoot: true
            readOnlyRootFilesystem: true
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
            seccompProfile: {type: RuntimeDefault}
      volumes:
        - name: maps
          persistentVolumeClaim: {claimName: soar-maps, readOnly: true}
        - name: reload-markers
          persistentVolumeClaim: {claimName: soar-maps}
        - name: tmp
          emptyDir: {sizeLimit: 256Mi}
        # About 72 bytes a surface voxel: 2Gi holds the layers of some 30M voxels.
        - name: cache
          emptyDir: {sizeLimit: 2Gi}
