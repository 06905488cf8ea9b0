"""deploy/k8s/: the manifests validate against Kubernetes' own schemas, the run's ConfigMap and Secrets hold
exactly its files, and the containers' scripts, run here as a pod would run them (the mounted Secret and
ConfigMap as flat read-only folders), train a run whose actors join over TLS."""

from __future__ import annotations

import base64
import copy
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from deploy.kubernetes import run_objects
from navistar.cli import build_parser
from tests.conftest import TINY, free_port, processes_mentioning

kubernetes_validate = pytest.importorskip("kubernetes_validate")  # a dev dependency (pyproject.toml)

REPO = Path(__file__).resolve().parents[1]
MANIFESTS = REPO / "deploy" / "k8s" / "navistar.yaml"
K8S_VERSION = "1.30"


def documents() -> dict[str, dict]:
    return {f"{d['kind']}/{d['metadata']['name']}": d for d in yaml.safe_load_all(MANIFESTS.read_text())}


def script(doc: dict) -> str:
    (container,) = doc["spec"]["template"]["spec"]["containers"]
    assert container["command"] == ["/bin/sh", "-c"]
    return container["args"][0]


def env_of(doc: dict) -> dict[str, str]:
    (container,) = doc["spec"]["template"]["spec"]["containers"]
    return {e["name"]: e["value"] for e in container["env"]}


def prepare(run_dir: Path, *overrides: str, kubernetes: Path | None = None) -> subprocess.CompletedProcess:
    argv = [sys.executable, "-m", "navistar.cli", "prepare", "--run-dir", str(run_dir),
            *[a for o in overrides for a in ("--set", o)], *(["--kubernetes", str(kubernetes)] if kubernetes else [])]
    return subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=120)


def mount(objects: dict, name: str, folder: Path, key: str = "data") -> Path:
    """Lay out a Secret or ConfigMap as its volume would: one read-only file per key."""
    (item,) = [i for i in objects["items"] if i["metadata"]["name"] == name]
    folder.mkdir(parents=True)
    for file_name, value in item[key].items():
        path = folder / file_name
        path.write_bytes(base64.b64decode(value) if item["kind"] == "Secret" else value.encode())
        path.chmod(0o440)
    return folder


def test_manifests_validate_against_the_kubernetes_schema():
    docs = documents()
    assert set(docs) == {"PersistentVolumeClaim/navistar-run", "Service/navistar-router", "Job/navistar-head",
                         "Job/navistar-actors"}
    for doc in docs.values():
        kubernetes_validate.validate(doc, K8S_VERSION, strict=True)
    head, actors = docs["Job/navistar-head"], docs["Job/navistar-actors"]
    assert docs["Service/navistar-router"]["spec"]["selector"].items() <= head["spec"]["template"]["metadata"][
        "labels"].items()
    assert actors["spec"]["completionMode"] == "Indexed"  # each pod its own index, hence its own credentials
    port = docs["Service/navistar-router"]["spec"]["ports"][0]["port"]
    assert env_of(actors)["ROUTER"] == f"tls/navistar-router:{port}"
    broken = copy.deepcopy(actors)
    broken["spec"]["completionMod"] = "Indexed"  # a typo the schema must catch
    with pytest.raises(kubernetes_validate.ValidationError, match="completionMod"):
        kubernetes_validate.validate(broken, K8S_VERSION, strict=True)


def test_the_containers_command_lines_are_navistar_s():
    parser = build_parser()
    for name in ("Job/navistar-head", "Job/navistar-actors"):
        doc = documents()[name]
        values = {**env_of(doc), "JOB_COMPLETION_INDEX": "3", "id": "actor-remote-3"}
        commands = re.findall(r"exec navistar (.*)", script(doc).replace("\\\n", " "))
        assert len(commands) == (2 if name == "Job/navistar-head" else 1), commands
        for command in commands:
            argv = [re.sub(r"\$\{?(\w+)\}?", lambda m, values=values: values[m.group(1)], a.strip('"'))
                    for a in command.split()]
            args = parser.parse_args(argv)  # argparse exits (fails the test) on an unknown option
            assert args.run_id == "navistar"


def test_the_container_build_copies_every_package_and_the_build_script():
    """The image installs what pip installs here: each package of pyproject.toml, and setup.py (the codec's
    compiled fast path), which a COPY list kept by hand had missed."""
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    dockerfile = (REPO / "deploy" / "container" / "Dockerfile").read_text()
    copied = {name for line in re.findall(r"^COPY (.+) \S+$", dockerfile, re.M) for name in line.split()}
    packages = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]
    wanted = {name.rstrip("*") for name in packages["include"]} | {"pyproject.toml", "setup.py", "constraints.txt"}
    assert wanted <= copied, sorted(wanted - copied)
    assert 'python -c "import protocol._fastcodec"' in dockerfile  # the build fails if the extension did not build


def test_the_runs_objects_hold_its_files_and_an_actors_pod_only_actors_credentials(tmp_path):
    run_dir = tmp_path / "run"
    done = prepare(run_dir, "cluster.listen=tls/0.0.0.0:7447", "cluster.num_actors=0", "cluster.remote_actors=2",
                   "reward.kind=learned", kubernetes=tmp_path / "objects.json")
    assert done.returncode == 0, done.stderr
    assert "completions and parallelism set to 2" in done.stdout
    objects = json.loads((tmp_path / "objects.json").read_text())
    assert (tmp_path / "objects.json").stat().st_mode & 0o077 == 0  # every password of the run
    assert objects == run_objects(run_dir)
    for item in objects["items"]:
        kubernetes_validate.validate(item, K8S_VERSION, strict=True)
    head = mount(objects, "navistar-head", tmp_path / "head")
    actors = mount(objects, "navistar-actors", tmp_path / "actors")
    secrets = run_dir / "secrets"
    expected = {p.name: p.read_bytes() for p in [*secrets.glob("*.*"), *(secrets / "tls").glob("*")] if p.is_file()}
    assert {p.name: p.read_bytes() for p in head.iterdir()} == expected
    assert {"learner.learner-0.json", "reward.reward-0.json", "source.teacher-0.json", "router.key"} <= set(expected)
    assert sorted(p.name for p in actors.iterdir()) == ["actor.actor-remote-0.json", "actor.actor-remote-1.json"]
    remote = json.loads((actors / "actor.actor-remote-0.json").read_text())
    assert remote["tls_root_ca"] == (secrets / "tls" / "ca.pem").read_text()  # trusts the run's router only

    refused = prepare(tmp_path / "plain", "cluster.remote_actors=2", kubernetes=tmp_path / "x.json")
    assert refused.returncode == 2 and "--kubernetes" in refused.stderr and "tls/0.0.0.0" in refused.stderr
    assert not (tmp_path / "x.json").exists() and not (tmp_path / "plain").exists()
    other_port = prepare(tmp_path / "port", "cluster.listen=tls/0.0.0.0:9000", "cluster.remote_actors=1",
                         kubernetes=tmp_path / "port.json")
    assert other_port.returncode == 0 and "warning" in other_port.stderr and "port 7447" in other_port.stderr
    assert "warning" not in done.stderr  # 7447: the manifests' port
    again = prepare(run_dir, "cluster.listen=tls/0.0.0.0:7447")
    assert again.returncode == 2 and "already holds a run" in again.stderr


def shim(folder: Path, body: str) -> dict[str, str]:
    folder.mkdir()
    (folder / "navistar").write_text(f"#!/bin/sh\n{body}\n")
    (folder / "navistar").chmod(0o755)
    return {**os.environ, "PATH": f"{folder}:{os.environ['PATH']}"}


def test_the_head_resumes_from_its_volume_and_starts_clean_without_a_checkpoint(tmp_path):
    run_dir = tmp_path / "run"
    assert prepare(run_dir, "cluster.listen=tls/0.0.0.0:7447", kubernetes=tmp_path / "objects.json").returncode == 0
    objects = json.loads((tmp_path / "objects.json").read_text())
    head = documents()["Job/navistar-head"]
    volume = tmp_path / "volume" / "navistar"
    env = {**shim(tmp_path / "bin", f'echo "$@" > {tmp_path}/argv'), "RUN_DIR": str(volume),
           "SECRETS_IN": str(mount(objects, "navistar-head", tmp_path / "secrets")),
           "CONFIG_IN": str(mount(objects, "navistar-config", tmp_path / "config", key="data") / "config.json")}

    def start() -> str:
        done = subprocess.run(["/bin/sh", "-c", script(head)], env=env, capture_output=True, text=True, timeout=30)
        assert done.returncode == 0, done.stderr
        return (tmp_path / "argv").read_text().strip()

    (volume / "replay").mkdir(parents=True)  # what a try that died before its first checkpoint left
    (volume / "config.json").write_text("{}")
    argv = start()
    assert argv == f"train --config {env['CONFIG_IN']} --run-dir {volume} --run-id navistar --no-progress"
    assert sorted(p.name for p in volume.iterdir()) == ["secrets"]
    for name, where in (("users.txt", "secrets"), ("router.key", "secrets/tls"), ("learner.learner-0.json", "secrets")):
        assert (volume / where / name).read_bytes() == (run_dir / where / name).read_bytes()
        assert (volume / where / name).stat().st_mode & 0o777 == 0o600
    assert (volume / "secrets").stat().st_mode & 0o777 == 0o700

    (volume / "checkpoints").mkdir()
    (volume / "checkpoints" / "last.pt").write_bytes(b"x")
    assert start() == f"train --resume --run-dir {volume} --run-id navistar --no-progress"
    assert (volume / "checkpoints" / "last.pt").exists()


@pytest.mark.cluster
def test_the_manifests_containers_train_with_actors_joining_over_tls(tmp_path):
    """The head's and two actors' scripts, as their pods run them, on this machine: the actors reach the
    router at ROUTER over TLS with the credentials of their own index, the run trains and ends, every pod's
    process exits 0."""
    port = free_port()
    run_dir = tmp_path / "prepared"
    done = prepare(run_dir, *TINY, f"cluster.listen=tls/127.0.0.1:{port}", "cluster.num_actors=0",
                   "cluster.remote_actors=2", "cluster.remote_sources=0", "time_budget_s=25",
                   "total_env_steps=1000000", kubernetes=tmp_path / "objects.json")
    assert done.returncode == 0, done.stderr
    objects = json.loads((tmp_path / "objects.json").read_text())
    docs = documents()
    env = {**shim(tmp_path / "bin", f'exec {sys.executable} -m navistar.cli "$@"'),
           "CONFIG_IN": str(mount(objects, "navistar-config", tmp_path / "config") / "config.json")}
    volume = tmp_path / "volume" / "navistar"
    head = subprocess.Popen(["/bin/sh", "-c", script(docs["Job/navistar-head"])], cwd=REPO,
                            env={**env, "RUN_DIR": str(volume),
                                 "SECRETS_IN": str(mount(objects, "navistar-head", tmp_path / "head-secrets"))},
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    actor_secrets = mount(objects, "navistar-actors", tmp_path / "actor-secrets")
    actors = [subprocess.Popen(["/bin/sh", "-c", script(docs["Job/navistar-actors"])], cwd=REPO,
                               env={**env, "SECRETS_IN": str(actor_secrets), "JOB_COMPLETION_INDEX": str(i),
                                    "ROUTER": f"tls/127.0.0.1:{port}"},
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]
    try:
        out, _ = head.communicate(timeout=240)
        actor_outs = [a.communicate(timeout=60)[0] for a in actors]
    finally:
        for proc in (head, *actors):
            proc.kill()
    assert head.returncode == 0, out[-3000:]
    assert [a.returncode for a in actors] == [0, 0], [o[-1500:] for o in actor_outs]
    steps = re.search(r"(\d+) updates, (\d+) env steps", out)
    assert steps and int(steps.group(1)) > 0 and int(steps.group(2)) > 0, out[-3000:]  # only the two pods step
    assert (volume / "checkpoints" / "last.pt").is_file() and (volume / "config.json").is_file()
    assert processes_mentioning(str(tmp_path)) == []


BENCHMARK = REPO / "deploy" / "k8s" / "benchmark.yaml"


def test_the_benchmark_indexed_job_validates_and_its_pods_run_one_cell_each_into_one_table(tmp_path):
    """deploy/k8s/benchmark.yaml: the manifests and the sweep's ConfigMap validate; the cell container's script,
    run as two pods would run it (their completion indexes, the ConfigMap as a read-only folder, one shared
    volume), fills one table with both cells."""
    import csv

    docs = {f"{d['kind']}/{d['metadata']['name']}": d for d in yaml.safe_load_all(BENCHMARK.read_text())}
    assert set(docs) == {"PersistentVolumeClaim/navistar-sweep", "Job/navistar-benchmark"}
    for doc in docs.values():
        kubernetes_validate.validate(doc, K8S_VERSION, strict=True)
    job = docs["Job/navistar-benchmark"]
    assert job["spec"]["completionMode"] == "Indexed"  # pod i runs cell i
    assert docs["PersistentVolumeClaim/navistar-sweep"]["spec"]["accessModes"] == ["ReadWriteMany"]

    planned = subprocess.run([sys.executable, "-m", "navistar.cli", "benchmark", "--out", str(tmp_path / "plan"),
                              "--plan", "--settings", "fov90", "fov180", "--episodes", "2", "--num-envs", "2",
                              "--kubernetes", str(tmp_path / "objects.json")], cwd=REPO, capture_output=True,
                             text=True, timeout=120)
    assert planned.returncode == 0, planned.stderr
    assert "planned 2 cells" in planned.stdout and "completions: 2" in planned.stdout, planned.stdout
    objects = json.loads((tmp_path / "objects.json").read_text())
    for item in objects["items"]:
        kubernetes_validate.validate(item, K8S_VERSION, strict=True)
    spec_in = mount(objects, "navistar-sweep", tmp_path / "spec") / "sweep.json"
    env = {**shim(tmp_path / "bin", f'exec {sys.executable} -m navistar.cli "$@"'), **env_of(job),
           "SPEC_IN": str(spec_in), "OUT": str(tmp_path / "volume" / "table1")}
    pods = [subprocess.Popen(["/bin/sh", "-c", script(job)], cwd=REPO, env={**env, "JOB_COMPLETION_INDEX": str(i)},
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]
    try:
        logs = [p.communicate(timeout=180)[0] for p in pods]
    finally:
        for pod in pods:
            pod.kill()
    assert [p.returncode for p in pods] == [0, 0], [log[-2000:] for log in logs]
    out = Path(env["OUT"])
    assert "cell 0 orca-fov90: done" in logs[0] and "cell 1 orca-fov180: done" in logs[1], logs
    with open(out / "table1.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert sorted(r["setting"] for r in rows) == ["fov180", "fov90"]
    assert json.loads((out / "sweep.json").read_text()) == json.loads(spec_in.read_text())  # from the ConfigMap
    assert "Cells not in this table" not in (out / "table1.md").read_text()
