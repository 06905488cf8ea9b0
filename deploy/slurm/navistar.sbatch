#!/bin/bash
# NaviSTAR on a Slurm allocation: the first node runs `navistar train` (the router, on TLS, with the replay,
# the learner and, with the learned reward, the reward model and its teacher); every other node runs
# ACTORS_PER_NODE remote actors that join it with their credentials from the run folder.
#
#   sbatch --nodes=3 deploy/slurm/navistar.sbatch --preset quick --set reward.kind=learned
#
# Everything after the script name goes to `navistar train` (it must not set --run-dir). RUN_DIR must be on
# a filesystem every node sees (the actors read config.json and their credentials file there; the
# credentials files are mode 0600: readable by the job's user only). Environment:
#   RUN_DIR          the run folder (default: $SLURM_SUBMIT_DIR/runs/slurm-$SLURM_JOB_ID)
#   PORT             the router's TLS port on the first node (default 7447)
#   LISTEN_HOST      the address it listens on (default 0.0.0.0: every interface of the first node)
#   ACTORS_PER_NODE  actor processes per other node (default: its CPUs, from SLURM_CPUS_ON_NODE)
#   NAVISTAR         the navistar command (default: navistar on PATH, e.g. the project's .venv/bin/navistar)
#SBATCH --job-name=navistar
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --time=04:00:00
set -euo pipefail

NAVISTAR=${NAVISTAR:-navistar}
RUN_DIR=${RUN_DIR:-${SLURM_SUBMIT_DIR:-$PWD}/runs/slurm-${SLURM_JOB_ID:-local}}
PORT=${PORT:-7447}
LISTEN_HOST=${LISTEN_HOST:-0.0.0.0}
ACTORS_PER_NODE=${ACTORS_PER_NODE:-${SLURM_CPUS_ON_NODE:-4}}
for arg in "$@"; do
  if [[ $arg == --run-dir* ]]; then
    echo "navistar.sbatch: error: the run folder is RUN_DIR (environment), not --run-dir" >&2
    exit 2
  fi
done
mapfile -t NODES < <(scontrol show hostnames "$SLURM_JOB_NODELIST")
HEAD=${NODES[0]}
WORKERS=("${NODES[@]:1}")
REMOTE=$(( ${#WORKERS[@]} * ACTORS_PER_NODE ))
echo "navistar.sbatch: head $HEAD (router tls/$HEAD:$PORT), ${#WORKERS[@]} worker node(s) x $ACTORS_PER_NODE actors; run $RUN_DIR"

# The head: train; beyond loopback its router speaks TLS only and makes the run's credentials (one per
# remote actor) and its certificate authority in RUN_DIR/secrets/.
srun --nodes=1 --ntasks=1 --nodelist="$HEAD" \
  "$NAVISTAR" train --run-dir "$RUN_DIR" --set "cluster.listen=tls/$LISTEN_HOST:$PORT" \
  --set "cluster.remote_actors=$REMOTE" "$@" &
TRAIN=$!

last=$(( REMOTE > 0 ? REMOTE - 1 : 0 ))
for _ in $(seq 600); do  # the credentials appear when the router is about to start (up to 10 min)
  [[ -f "$RUN_DIR/secrets/actor.actor-remote-$last.json" && -f "$RUN_DIR/config.json" ]] && break
  kill -0 "$TRAIN" 2>/dev/null || { wait "$TRAIN"; exit $?; }
  sleep 1
done

# The workers: each actor retries until the router answers (--connect-timeout) and stops with the run.
k=0
for node in "${WORKERS[@]}"; do
  for _ in $(seq "$ACTORS_PER_NODE"); do
    id="actor-remote-$k"
    srun --nodes=1 --ntasks=1 --nodelist="$node" --overlap \
      "$NAVISTAR" actor --connect "tls/$HEAD:$PORT" --run-dir "$RUN_DIR" --id "$id" \
      --credentials "$RUN_DIR/secrets/actor.$id.json" --connect-timeout 120 &
    k=$(( k + 1 ))
  done
done

set +e
wait "$TRAIN"
code=$?
wait  # the actors end on the supervisor's stop
echo "navistar.sbatch: navistar train exited with $code"
exit $code
