# Map builds as Kubernetes Jobs: the cluster's scheduler runs many scenes at once on
# whatever nodes have room; there is no queue of our own. One Indexed Job, one pod per
# scene: pod i builds the i-th scene of SCENES with `soar map build`, which writes a new
# version directory into the shared store atomically (built in a hidden directory, then
# renamed into place). Every replica sees it at its next store poll
# (SOAR_RELOAD_INTERVAL_S, 30 s), validates it and swaps to it; a bad build is skipped and
# the old version keeps serving.
#
#   kubectl create -f deploy/mapbuild-job.yaml     (generateName: a new Job every time)
#
# Set SCENES (directories under the soar-scenes volume; each name is also the map id) and
# keep completions and parallelism equal to their count.
apiVersion: batch/v1
kind: Job
metadata:
  generateName: soar-mapbuild-
  labels: {app: soar-mapbuild}
spec:
  completionMode: Indexed
  completions: 2
  parallelism: 2
  backoffLimitPerIndex: 1     # a scene that fails twice fails alone; the others go on
  maxFailedIndexes: 2
  activeDeadlineSeconds: 7200
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels: {app: soar-mapbuild}
    spec:
      restartPolicy: Never
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: build
          image: soar-mapbuild:0.1.0
          imagePullPolicy: IfNotPresent
          env:
            - {name: SCENES, value: "town campus"}
            - {name: MINUTES, value: "4"}
            # One torch thread per requested core.
            - {name: OMP_NUM_THREADS, value: "2"}
          # tini as PID 1, as in the image's own entrypoint (which this command replaces).
          command: ["tini", "--", "/bin/sh", "-c"]
          args:
            - |
              set -eu
              # JOB_COMPLETION_INDEX is set by Kubernetes for Indexed Jobs.
              set -- $SCENES
              shift "$JOB_COMPLETION_INDEX"
              scene="$1"
              exec soar map build --scene "/scenes/$scene" --out "/maps/$scene" \
                --minutes "$MINUTES" --work "/build/$scene"
          # Not measured on a cluster: a cell-route build of one synthetic scene takes 277-300 s
          # on 2 cores (bench/results/mapping.json); memory is a generous guess.
          resources:
            requests: {cpu: "2", memory: 4Gi}
            limits: {memory: 8Gi}
          volumeMounts:
            - {name: maps, mountPath: /maps}
            - {name: scenes, mountPath: /scenes, readOnly: true}
            - {name: work, mountPath: /build}
            - {name: tmp, mountPath: /tmp}
          securityContext:
            runAsNonRoot: true
            readOnlyRootFilesystem: true
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
            seccompProfile: {type: RuntimeDefault}
      volumes:
        - name: maps
          persistentVolumeClaim: {claimName: soar-maps}
        - name: scenes
          persistentVolumeClaim: {claimName: soar-scenes, readOnly: true}
        - name: work        # checkpoints and reports of this build; the map itself goes to /maps
          emptyDir: {sizeLimit: 10Gi}
        - name: tmp
          emptyDir: {sizeLimit: 1Gi}
