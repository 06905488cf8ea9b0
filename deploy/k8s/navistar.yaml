# NaviSTAR on Kubernetes: one head (the Zenoh router on TLS, the replay, the learner, the reward model and its
# teacher, supervised by `navistar train`) and N actors on any nodes, each with its own credentials.
# Walk-through, and why the head is one pod: deploy/k8s/README.md. Before `kubectl apply -f` this file:
#   navistar prepare --run-dir k8s-run --set cluster.listen=tls/0.0.0.0:7447 --set cluster.num_actors=0 \
#       --set cluster.remote_actors=4 --kubernetes k8s-run/secrets.json
#   kubectl apply -f k8s-run/secrets.json    # ConfigMap navistar-config, Secrets navistar-head, navistar-actors
# The actors Job's parallelism/completions must equal cluster.remote_actors.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: navistar-run
  labels: {app.kubernetes.io/name: navistar}
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests:
      storage: 20Gi  # the replay's memory-mapped transitions, checkpoints, TensorBoard logs
---
apiVersion: v1
kind: Service
metadata:
  name: navistar-router
  labels: {app.kubernetes.io/name: navistar}
spec:
  selector: {app.kubernetes.io/name: navistar, app.kubernetes.io/component: head}
  ports:
    - name: zenoh-tls
      port: 7447
      targetPort: 7447
      protocol: TCP
---
# The head is a Job: the run ends when the learner's budget does. A crash restarts the container in place,
# which resumes from the last checkpoint on the volume.
apiVersion: batch/v1
kind: Job
metadata:
  name: navistar-head
  labels: {app.kubernetes.io/name: navistar, app.kubernetes.io/component: head}
spec:
  backoffLimit: 6
  template:
    metadata:
      labels: {app.kubernetes.io/name: navistar, app.kubernetes.io/component: head}
    spec:
      restartPolicy: OnFailure
      securityContext: {runAsNonRoot: true, runAsUser: 10001, fsGroup: 10001}
      containers:
        - name: head
          image: navistar:0.1.0
          ports:
            - containerPort: 7447
              name: zenoh-tls
          env:
            - {name: RUN_DIR, value: /run-data/navistar}
            - {name: SECRETS_IN, value: /etc/navistar/secrets}
            - {name: CONFIG_IN, value: /etc/navistar/config/config.json}
          command: [/bin/sh, -c]
          args:
            - |
              set -eu
              # The credentials the router checks and the local roles use, from the Secret (read-only, flat).
              mkdir -p "$RUN_DIR/secrets/tls"
              chmod 700 "$RUN_DIR/secrets" "$RUN_DIR/secrets/tls"
              for f in "$SECRETS_IN"/*; do
                name=$(basename "$f")
                case "$name" in
                  ca.pem|router.pem|router.key) dest="$RUN_DIR/secrets/tls/$name" ;;
                  *) dest="$RUN_DIR/secrets/$name" ;;
                esac
                cp "$f" "$dest"
                chmod 600 "$dest"
              done
              if [ -f "$RUN_DIR/checkpoints/last.pt" ]; then
                exec navistar train --resume --run-dir "$RUN_DIR" --run-id navistar --no-progress
              fi
              # No checkpoint yet: whatever an earlier try left (but the credentials) is not a run to continue.
              find "$RUN_DIR" -mindepth 1 -maxdepth 1 ! -name secrets -exec rm -rf {} +
              exec navistar train --config "$CONFIG_IN" --run-dir "$RUN_DIR" --run-id navistar --no-progress
          resources:
            requests: {cpu: "4", memory: 8Gi}
            # limits: {nvidia.com/gpu: 1}   # the learner uses a GPU when the node has one (learner.device)
          volumeMounts:
            - {name: run, mountPath: /run-data}
            - {name: secrets, mountPath: /etc/navistar/secrets, readOnly: true}
            - {name: config, mountPath: /etc/navistar/config, readOnly: true}
      volumes:
        - name: run
          persistentVolumeClaim: {claimName: navistar-run}
        - name: secrets
          secret: {secretName: navistar-head, defaultMode: 0440}
        - name: config
          configMap: {name: navistar-config}
---
# Actors: an Indexed Job gives each pod its index, hence its own identity (actor-remote-INDEX) and
# credentials file, which the router's access control ties to that actor's own keys. An actor exits 0 on
# the run's stop (the Job completes); a crashed one restarts and rejoins.
apiVersion: batch/v1
kind: Job
metadata:
  name: navistar-actors
  labels: {app.kubernetes.io/name: navistar, app.kubernetes.io/component: actor}
spec:
  completionMode: Indexed
  completions: 4
  parallelism: 4
  backoffLimit: 40
  template:
    metadata:
      labels: {app.kubernetes.io/name: navistar, app.kubernetes.io/component: actor}
    spec:
      restartPolicy: OnFailure
      securityContext: {runAsNonRoot: true, runAsUser: 10001, fsGroup: 10001}
      containers:
        - name: actor
          image: navistar:0.1.0
          env:
            - {name: ROUTER, value: "tls/navistar-router:7447"}
            - {name: SECRETS_IN, value: /etc/navistar/secrets}
            - {name: CONFIG_IN, value: /etc/navistar/config/config.json}
          command: [/bin/sh, -c]
          args:
            - |
              set -eu
              id="actor-remote-$JOB_COMPLETION_INDEX"
              exec navistar actor --connect "$ROUTER" --run-dir /tmp/navistar --config "$CONFIG_IN" \
                --run-id navistar --id "$id" --credentials "$SECRETS_IN/actor.$id.json" --connect-timeout 300
          resources:
            requests: {cpu: "1", memory: 2Gi}
          volumeMounts:
            - {name: secrets, mountPath: /etc/navistar/secrets, readOnly: true}
            - {name: config, mountPath: /etc/navistar/config, readOnly: true}
      volumes:
        - name: secrets
          secret: {secretName: navistar-actors, defaultMode: 0440}
        - name: config
          configMap: {name: navistar-config}
