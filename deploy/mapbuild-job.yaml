# Map builds as Kubernetes Jobs: one Indexed Job per map, one pod per tile. Pod i builds
# tile i of the plan (`soar map tiles` prints it: the same flights always give the same plan,
# so every pod computes it alone and they agree) and stages it under the store's hidden
# `.staging/<job name>/`; the pod that finds every tile staged assembles the map: one new
# version of MAP_ID, written atomically (built hidden, then renamed into place), whose
# manifest lists each tile with its bounds and checksums. Every replica sees it at its next
# store poll (SOAR_RELOAD_INTERVAL_S, 30 s), validates it and swaps to it; a bad build is
# skipped and the old version keeps serving. Each tile's head trains a fixed number of steps
# from the seed, so a tile is the same whichever pod or node built it.
#
#   soar map tiles --scene data/synth/town --tile-size 500     # "tiles": N
#   kubectl create -f deploy/mapbuild-job.yaml                 # generateName: a new Job every time
#
# Set SCENE (a directory under the soar-scenes volume), MAP_ID and TILE_SIZE, and keep
# completions and parallelism equal to the plan's tile count (a scene smaller than one tile
# is one tile: completions 1).
apiVersion: batch/v1
kind: Job
metadata:
  generateName: soar-mapbuild-
  labels: {app: soar-mapbuild}
spec:
  completionMode: Indexed
  completions: 4
  parallelism: 4
  backoffLimitPerIndex: 1     # a tile that fails twice fails alone: the map is then not assembled
  maxFailedIndexes: 4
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
            - {name: SCENE, value: town}
            - {name: MAP_ID, value: town}
            - {name: TILE_SIZE, value: "500"}
            - {name: TILE_OVERLAP, value: "100"}
            # Training steps per tile (the default); the time cap only stops a runaway build,
            # and a tile it cuts short says so in the manifest.
            - {name: STEPS, value: "6000"}
            - {name: MAX_MINUTES, value: "60"}
            # One torch thread per requested core (the head trains on a fixed 2 threads).
            - {name: OMP_NUM_THREADS, value: "2"}
            # The Job's own name: the tiles of one Job stage together.
            - name: BUILD_ID
              valueFrom:
                fieldRef: {fieldPath: "metadata.labels['batch.kubernetes.io/job-name']"}
          # tini as PID 1, as in the image's own entrypoint (which this command replaces).
          command: ["tini", "--", "/bin/sh", "-c"]
          args:
            - |
              set -eu
              # JOB_COMPLETION_INDEX is set by Kubernetes for Indexed Jobs.
              exec soar map build --scene "/scenes/$SCENE" --out "/maps/$MAP_ID" \
                --tile-size "$TILE_SIZE" --tile-overlap "$TILE_OVERLAP" \
                --tile-index "$JOB_COMPLETION_INDEX" --staging "/maps/.staging/$BUILD_ID" \
                --steps "$STEPS" --minutes "$MAX_MINUTES" --work "/build/$MAP_ID"
          # Not measured on a cluster: a tile's build is a cell-route build of its flights
          # (docs/scale.md has the figures on 2 cores); memory is a generous guess.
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
