# Service settings as SOAR_* environment variables (see docs/service.md).
apiVersion: v1
kind: ConfigMap
metadata:
  name: soar-config
  labels: {app: soar}
data:
  SOAR_HOST: "0.0.0.0"
  SOAR_GRPC_PORT: "50051"
  SOAR_HTTP_PORT: "8080"
  SOAR_MAP_STORE: "/maps"
  SOAR_PRELOAD: ""            # e.g. "demo,campus"; lazy loading serves the rest on first use
  SOAR_MEMORY_BUDGET_MB: "3072"
  SOAR_POOL_SIZE: "2"
  SOAR_QUEUE_SIZE: "8"
  SOAR_DEFAULT_DEADLINE_S: "10"
  SOAR_MAX_MESSAGE_MB: "4"
  SOAR_RELOAD_INTERVAL_S: "30"
  SOAR_LOG_FORMAT: "json"
  SOAR_SHUTDOWN_GRACE_S: "20"
  SOAR_ORT_THREADS: "1"       # one inference thread per worker: pool_size workers use pool_size cores
