"""deploy/slurm/navistar.sbatch run for real on this machine: Slurm's srun and scontrol replaced by shims that
run each task here, two "nodes" (the head and one worker) that are both loopback."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import free_port
from tests.test_cluster import TINY, processes_mentioning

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
