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
  # Counted in the registry's estimate per map (82 MB for the demo map; 23-45 MiB of RSS
  # measured): about 19 maps. The pod's memory limit in statefulset.yaml is sized from it.
  SOAR_MEMORY_BUDGET_MB: "1536"
  SOAR_POOL_SIZE: "2"
  SOAR_QUEUE_SIZE: "8"
  SOAR_DEFAULT_DEADLINE_S: "10"
  SOAR_MAX_MESSAGE_MB: "4"
  # New versions written by map-build Jobs are picked up within this many seconds.
  SOAR_RELOAD_INTERVAL_S: "30"
  SOAR_LOG_FORMAT: "json"
  SOAR_SHUTDOWN_GRACE_S: "20"
  # /readyz 503 while still serving, after preStop: the router's 1 s checks see it first.
  SOAR_DRAIN_DELAY_S: "5"
  # Open LocalizeStream calls (each costs memory, not a thread); past them RESOURCE_EXHAUSTED.
  SOAR_MAX_STREAMS: "4096"
  SOAR_MAX_STREAMS_PER_CONNECTION: "1024"
  SOAR_HEAD_BATCH_WAIT_MS: "0"   # off: it cost throughput on 2 cores (docs/service.md)
  SOAR_ORT_THREADS: "1"       # one inference thread per worker: pool_size workers use pool_size cores
