apiVersion: apps/v1
kind: Deployment
metadata:
  name: soar
  labels: {app: soar}
spec:
  replicas: 3
  selector:
    matchLabels: {app: soar}
  strategy:
    rollingUpdate: {maxUnavailable: 0, maxSurge: 1}
  template:
    metadata:
      labels: {app: soar}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # Longer than SOAR_SHUTDOWN_GRACE_S: SIGTERM drains requests in flight before exit.
      terminationGracePeriodSeconds: 30
      containers:
        - name: soar
          image: soar:latest
          imagePullPolicy: IfNotPresent
          envFrom:
            - configMapRef: {name: soar-config}
          env:
            - name: SOAR_ADMIN_TOKEN
              valueFrom:
                secretKeyRef: {name: soar-admin, key: token, optional: true}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: http, containerPort: 8080}
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            failureThreshold: 3
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
            failureThreshold: 2
          startupProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 2
            failureThreshold: 90  # preloading large maps may take a while
          resources:
            requests: {cpu: "2", memory: 4Gi}
            limits: {memory: 6Gi}
          volumeMounts:
            - {name: maps, mountPath: /maps, readOnly: true}
          securityContext:
            runAsNonRoot: true
            readOnlyRootFilesystem: true
            allowPrivilegeEscalation: false
      volumes:
        - name: maps
          persistentVolumeClaim: {claimName: soar-maps, readOnly: true}
