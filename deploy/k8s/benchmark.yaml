# Table I (`navistar benchmark`) as a Kubernetes Indexed Job: the pod of completion index i runs cell i of
# the sweep (ORCA in a setting, or one method trained in one setting with one seed, then evaluated) into
# its folder on a shared volume, and merges every finished cell into the one table there
# (OUT/table1.{csv,md,png}). Walk-through: deploy/k8s/README.md, "Table I as an Indexed Job". Before
# `kubectl apply -f` this file:
#   navistar benchmark --out sweep --plan --train navistar sarl --seeds 0 1 --kubernetes sweep/objects.json
#   kubectl apply -f sweep/objects.json    # ConfigMap navistar-sweep: the sweep's spec, sweep.json
# and set the Job's completions to the number of cells --plan printed.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: navistar-sweep
  labels: {app.kubernetes.io/name: navistar}
spec:
  accessModes: [ReadWriteMany]  # every cell's pod writes its own folder, on whichever node it runs
  resources:
    requests:
      storage: 50Gi  # each trained cell's run folder: replay, checkpoints, TensorBoard logs
---
# One pod per cell. A cell with a result is skipped, so the same Job applied again (after deleting the old
# one) reruns exactly the cells that failed, were killed or never ran. backoffLimitPerIndex: a failing cell
# is retried twice, then that index is marked failed while the other cells go on.
apiVersion: batch/v1
kind: Job
metadata:
  name: navistar-benchmark
  labels: {app.kubernetes.io/name: navistar, app.kubernetes.io/component: benchmark}
spec:
  completionMode: Indexed
  completions: 4
  parallelism: 4
  backoffLimitPerIndex: 2
  template:
    metadata:
      labels: {app.kubernetes.io/name: navistar, app.kubernetes.io/component: benchmark}
    spec:
      restartPolicy: Never
      securityContext: {runAsNonRoot: true, runAsUser: 10001, fsGroup: 10001}
      containers:
        - name: cell
          image: navistar:0.1.0
          env:
            - {name: OUT, value: /sweep/table1}
            - {name: SPEC_IN, value: /etc/navistar/sweep/sweep.json}
          command: [/bin/sh, -c]
          args:
            - |
              set -eu
              # The spec from the ConfigMap; the volume's OUT/sweep.json is written from it by the first pod.
              exec navistar benchmark --out "$OUT" --spec "$SPEC_IN" --cell-index "$JOB_COMPLETION_INDEX" \
                --no-progress
          resources:
            requests: {cpu: "4", memory: 8Gi}  # a cell: a local cluster (learner, replay, actors)
          volumeMounts:
            - {name: sweep, mountPath: /sweep}
            - {name: spec, mountPath: /etc/navistar/sweep, readOnly: true}
      volumes:
        - name: sweep
          persistentVolumeClaim: {claimName: navistar-sweep}
        - name: spec
          configMap: {name: navistar-sweep}
