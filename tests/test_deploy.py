"""deploy/slurm/navistar.sbatch run for real on this machine: Slurm's srun and scontrol replaced by shims that
run each task here, two "nodes" (the head and one worker) that are both loopback."""

from __future__ import annotations

import csv
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import TINY, free_port, processes_mentioning

pytestmark = pytest.mark.cluster

REPO = Path(__file__).resolve().parents[1]
SHIMS = {
    # scontrol show hostnames LIST: the head and one worker, both this machine
    "scontrol": "#!/bin/bash\nprintf '127.0.0.1\\n127.0.0.1\\n'\n",
    # srun [--option ...] COMMAND...: run COMMAND here
    "srun": "#!/bin/bash\nwhile [[ $1 == --* ]]; do shift; done\nexec \"$@\"\n",
    "navistar": f"#!/bin/bash\nexec {sys.executable} -m navistar.cli \"$@\"\n",
}


@pytest.mark.skipif(shutil.which("openssl") is None, reason="the openssl command (TLS certificates) is missing")
def test_the_slurm_script_trains_with_remote_actors_over_tls(tmp_path):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for name, text in SHIMS.items():
        (bin_dir / name).write_text(text)
        (bin_dir / name).chmod(0o755)
    run_dir = tmp_path / "run"
    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", "SLURM_JOB_NODELIST": "node[0-1]",
           "RUN_DIR": str(run_dir), "PORT": str(free_port()), "LISTEN_HOST": "127.0.0.1", "ACTORS_PER_NODE": "1",
           "NAVISTAR": str(bin_dir / "navistar")}
    overrides = [a for o in [*TINY, "cluster.num_actors=0", "total_env_steps=1000000"] for a in ("--set", o)]
    done = subprocess.run(["bash", str(REPO / "deploy" / "slurm" / "navistar.sbatch"), "--minutes", "0.4",
                           "--no-progress", *overrides], env=env, cwd=REPO, capture_output=True, text=True,
                          timeout=240)
    out = done.stdout + done.stderr
    assert done.returncode == 0, out[-3000:]
    assert "1 worker node(s) x 1 actors" in out and "TLS, for other machines" in out, out[-3000:]
    steps = re.search(r"(\d+) updates, (\d+) env steps", out)
    assert steps and int(steps.group(1)) > 0 and int(steps.group(2)) > 0, out[-3000:]  # only the remote actor steps
    assert processes_mentioning(str(run_dir)) == []

    refused = subprocess.run(["bash", str(REPO / "deploy" / "slurm" / "navistar.sbatch"), "--run-dir", "x"],
                             env=env, capture_output=True, text=True, timeout=30)
    assert refused.returncode == 2 and "the run folder is RUN_DIR" in refused.stderr


# sbatch --array=A-B[%P] [--output=PATTERN] SCRIPT ARGS...: run every array task of SCRIPT here, two at a time,
# each with its SLURM_ARRAY_* variables and its output file as Slurm names it; exit 1 if any task failed.
SBATCH_SHIM = r"""#!/bin/bash
array= output=
while [[ $1 == --* ]]; do
  case $1 in --array=*) array=${1#--array=} ;; --output=*) output=${1#--output=} ;; esac
  shift
done
script=$1; shift
job=$$ range=${array%%\%*}
first=${range%-*} last=${range#*-}
echo "Submitted batch job $job"
pids=() status=0
for i in $(seq "$first" "$last"); do
  log=${output:-slurm-%A_%a.out}; log=${log//%A/$job}; log=${log//%a/$i}
  SLURM_ARRAY_JOB_ID=$job SLURM_ARRAY_TASK_ID=$i bash "$script" "$@" > "$log" 2>&1 &
  pids+=($!)
  if (( ${#pids[@]} == 2 )); then for p in "${pids[@]}"; do wait "$p" || status=1; done; pids=(); fi
done
for p in "${pids[@]}"; do wait "$p" || status=1; done
exit $status
"""


def test_the_slurm_array_runs_one_cell_per_task_into_one_table(tmp_path):
    """deploy/slurm/benchmark.sbatch on the login node plans the sweep and submits itself as an array; every
    task runs its cell through srun and merges; the table holds every cell, however the tasks interleaved."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for name, text in {**SHIMS, "sbatch": SBATCH_SHIM}.items():
        (bin_dir / name).write_text(text)
        (bin_dir / name).chmod(0o755)
    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", "NAVISTAR": str(bin_dir / "navistar")}
    out = tmp_path / "shared" / "table1"
    script = str(REPO / "deploy" / "slurm" / "benchmark.sbatch")
    done = subprocess.run(["bash", script, str(out), "--settings", "fov90", "fov180", "--episodes", "2",
                           "--num-envs", "2"], env=env, cwd=REPO, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "planned 2 cells" in done.stdout and "Submitted batch job" in done.stdout, done.stdout
    with open(out / "table1.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert sorted((r["method"], r["setting"]) for r in rows) == [("ORCA", "fov180"), ("ORCA", "fov90")]
    tasks = sorted((out / "slurm").iterdir())
    assert len(tasks) == 2, tasks
    for index, task in enumerate(tasks):  # %A_%a: each task's own output, naming its cell
        text = task.read_text()
        cell = ["orca-fov90", "orca-fov180"][index]
        assert f"task {index} on" in text and f"cell {index} {cell}: done" in text, text
        assert (out / "cells" / cell / "result.json").is_file() and (out / "cells" / cell / "cell.log").is_file()
    assert "Cells not in this table" not in (out / "table1.md").read_text()

    # The same array again: every cell is done already; an array task takes no options of its own.
    again = subprocess.run(["sbatch", "--array=0-1", script, str(out)], env=env, cwd=tmp_path, capture_output=True,
                           text=True, timeout=120)  # (its task outputs: slurm-%A_%a.out in the submit folder)
    assert again.returncode == 0, again.stdout + again.stderr
    assert all("is done already" in (out / "cells" / c / "cell.log").read_text() for c in ("orca-fov90", "orca-fov180"))
    refused = subprocess.run(["bash", script, str(out), "--episodes", "3"], env={**env, "SLURM_ARRAY_TASK_ID": "0"},
                             capture_output=True, text=True, timeout=30)
    assert refused.returncode == 2 and "reads the sweep's options" in refused.stderr, refused.stderr
