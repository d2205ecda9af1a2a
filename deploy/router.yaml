# The map-id router: HAProxy running deploy/haproxy.cfg (from the soar-router ConfigMap
# that kustomization.yaml generates; a config change rolls the pods). Stateless: any number
# of router pods hash the same way, because the ring depends only on the slot ids.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: soar-router
  labels: {app: soar-router}
spec:
  replicas: 2
  selector:
    matchLabels: {app: soar-router}
  strategy:
    rollingUpdate: {maxUnavailable: 0, maxSurge: 1}
  template:
    metadata:
      labels: {app: soar-router}
    spec:
      terminationGracePeriodSeconds: 35  # preStop: 5 s + hard-stop-after (25 s) + 5 s to exit
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels: {app: soar-router}
      containers:
        - name: haproxy
          image: haproxy:2.6.12
          imagePullPolicy: IfNotPresent
          # -W: master-worker, so SIGUSR2 reloads, SIGUSR1 stops softly (preStop) and SIGTERM
          # hard; -db: stay in the foreground and log to stdout.
          command: ["haproxy", "-W", "-db", "-f", "/etc/soar-router/haproxy.cfg"]
          env:
            - name: POD_NAMESPACE
              valueFrom:
                fieldRef: {fieldPath: metadata.namespace}
            - {name: SOAR_ROUTER_HTTP_BIND, value: ":8080"}
            - {name: SOAR_ROUTER_GRPC_BIND, value: ":50051"}
            - {name: SOAR_ROUTER_HEALTH_BIND, value: ":8404"}
            - {name: SOAR_ROUTER_STATS_SOCKET, value: /tmp/haproxy.sock}
            - {name: SOAR_ROUTER_PIDFILE, value: /tmp/haproxy.pid}
            # Slot n = StatefulSet pod soar-(n-1); six slots = the HPA's maxReplicas.
            - {name: SOAR_R1_HTTP, value: "soar-0.soar.$(POD_NAMESPACE).svc.cluster.local:8080"}
            - {name: SOAR_R1_GRPC, value: "soar-0.soar.$(POD_NAMESPACE).svc.cluster.local:50051"}
            - {name: SOAR_R2_HTTP, value: "soar-1.soar.$(POD_NAMESPACE).svc.cluster.local:8080"}
            - {name: SOAR_R2_GRPC, value: "soar-1.soar.$(POD_NAMESPACE).svc.cluster.local:50051"}
            - {name: SOAR_R3_HTTP, value: "soar-2.soar.$(POD_NAMESPACE).svc.cluster.local:8080"}
            - {name: SOAR_R3_GRPC, value: "soar-2.soar.$(POD_NAMESPACE).svc.cluster.local:50051"}
            - {name: SOAR_R4_HTTP, value: "soar-3.soar.$(POD_NAMESPACE).svc.cluster.local:8080"}
            - {name: SOAR_R4_GRPC, value: "soar-3.soar.$(POD_NAMESPACE).svc.cluster.local:50051"}
            - {name: SOAR_R5_HTTP, value: "soar-4.soar.$(POD_NAMESPACE).svc.cluster.local:8080"}
            - {name: SOAR_R5_GRPC, value: "soar-4.soar.$(POD_NAMESPACE).svc.cluster.local:50051"}
            - {name: SOAR_R6_HTTP, value: "soar-5.soar.$(POD_NAMESPACE).svc.cluster.local:8080"}
            - {name: SOAR_R6_GRPC, value: "soar-5.soar.$(POD_NAMESPACE).svc.cluster.local:50051"}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: http, containerPort: 8080}
            - {name: health, containerPort: 8404}
          # Ready while at least one replica is in the ring; alive while it accepts connections
          # (no replica up is no reason to restart the router).
          readinessProbe:
            httpGet: {path: /healthz, port: health}
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            tcpSocket: {port: http}
            periodSeconds: 10
            failureThreshold: 3
          lifecycle:
            # Leave the Service's endpoints, then stop softly (SIGUSR1: calls in flight finish,
            # bounded by hard-stop-after) and wait for HAProxy to exit, so that the kubelet's
            # SIGTERM, a hard stop, finds nothing left to cut.
            preStop:
              exec:
                command: ["/bin/sh", "-c", 'sleep 5; pid=$(cat "$SOAR_ROUTER_PIDFILE"); kill -USR1 "$pid"; while kill -0 "$pid" 2>/dev/null; do sleep 0.5; done']
          # maxconn 1024 x 2 buffers x 256 KiB = 512 MiB at most, plus the process.
          resources:
            requests: {cpu: 250m, memory: 128Mi}
            limits: {memory: 640Mi}
          volumeMounts:
            - {name: config, mountPath: /etc/soar-router, readOnly: true}
            - {name: tmp, mountPath: /tmp}
          securityContext:
            runAsNonRoot: true
            readOnlyRootFilesystem: true
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
            seccompProfile: {type: RuntimeDefault}
      volumes:
        - name: config
          configMap: {name: soar-router}
        - name: tmp
          emptyDir: {sizeLimit: 16Mi}
