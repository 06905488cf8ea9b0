"""Bad inputs at start (issue 31, item 3-4): each must be one line on stderr and exit 2, leaving its folder as it was.

    python bench/bad_inputs.py [--no-mid-run]

Runs every case as a real ``navistar`` command in a scratch folder and checks what it printed, its exit code and
the files under the folder it was given (compared byte for byte before and after); the read-only cases mount a
tmpfs (root only; skipped elsewhere). ``mid-run read-only tb/`` (about 4 minutes) trains a tiny cluster run and
makes its ``tb/`` folder read-only while it runs: it must warn and finish with exit 0. One row per case is appended
to docs/results/bad_inputs.csv.
"""

from __future__ import annotations

import argparse
import contextlib
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from results import append_row  # noqa: E402

RESULTS = ROOT / "docs" / "results" / "bad_inputs.csv"
COLUMNS = ("date", "commit", "case", "exit_code", "expected_exit", "stderr_lines", "traceback", "folder_unchanged",
           "seconds", "ok", "message")
NAVISTAR = [sys.executable, "-m", "navistar.cli"]
TINY = ["--set", "encoder.kind=mlp", "--set", "reward.kind=handcrafted", "--set", "encoder.mlp_width=16",
        "--set", "learner.actor_hidden=[32]", "--set", "learner.critic_hidden=[32]", "--set", "learner.batch_size=32",
        "--set", "warmup_steps=200", "--set", "learner.replay_capacity=2000", "--set", "test_episodes=0",
        "--set", "cluster.num_actors=1", "--set", "eval_interval=0"]


def commit() -> str:
    return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                          text=True).stdout.strip()


def tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()} \
        if folder.exists() else {}


@contextlib.contextmanager
def tmpfs(where: Path, read_only: bool) -> Iterator[Path | None]:
    """A 4 MiB tmpfs at ``where`` (None where this machine does not let us mount one)."""
    where.mkdir(parents=True, exist_ok=True)
    options = "size=4m" + (",ro" if read_only else "")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)], capture_output=True,
                          check=False)
    if done.returncode != 0:
        yield None
        return
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def run(argv: list[str], timeout: float = 120.0) -> tuple[int, str, float]:
    started = time.monotonic()
    done = subprocess.run([*NAVISTAR, *argv], cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    return done.returncode, done.stderr, time.monotonic() - started


def star_checkpoint_in_an_mlp_run(run_dir: Path, damage: bool = False) -> None:
    """An MLP run folder holding a STAR checkpoint (a file copied from another run), or its own damaged one."""
    from navistar.builders import make_agent
    from navistar.training import TrainConfig

    star = TrainConfig.quick().with_overrides(["reward.kind=handcrafted"])
    mlp = star.with_overrides(["encoder.kind=mlp"])
    mlp.save(run_dir / "config.json")
    made = mlp if damage else star
    path = make_agent(made.env, made.encoder, made.learner, 0).save_checkpoint(run_dir / "checkpoints" / "last.pt")
    if damage:
        raw = bytearray(path.read_bytes())
        raw[len(raw) // 2] ^= 0x01
        path.write_bytes(bytes(raw))


def checkpoint_without_digest(path: Path) -> None:
    import torch

    from navistar.builders import make_agent
    from navistar.training import TrainConfig

    cfg = TrainConfig.quick()
    make_agent(cfg.env, cfg.encoder, cfg.learner, 0).save_checkpoint(path)
    payload = torch.load(path, weights_only=True)
    del payload["sha256"]
    torch.save(payload, path)


def cases(scratch: Path) -> list[tuple[str, Callable[[], tuple[Path, list[str]] | None]]]:
    """(name, set-up returning (the folder to compare, argv), or None: cannot run here)."""
    def invalid_run_id():
        return scratch / "r1", ["train", "--run-id", "bad id!", "--run-dir", str(scratch / "r1"), "--no-progress"]

    def busy_port():
        held = socket.socket()
        held.bind(("127.0.0.1", 0))
        held.listen()
        busy_port.socket = held  # kept open while the command runs
        return scratch / "r2", ["train", "--run-dir", str(scratch / "r2"), "--no-progress", "--set",
                                f"cluster.listen=tcp/127.0.0.1:{held.getsockname()[1]}"]

    def unbindable():
        return scratch / "r3", ["train", "--run-dir", str(scratch / "r3"), "--no-progress", "--set",
                                "cluster.listen=tls/8.8.8.8:7447"]

    def read_only_run_folder():
        return scratch / "ro", ["train", "--run-dir", str(scratch / "ro" / "run"), "--no-progress"]

    def evaluate_json_read_only():
        return scratch / "ro", ["evaluate", "--policy", "orca", "--episodes", "20", "--no-progress", "--json",
                                str(scratch / "ro" / "orca.json")]

    def serial_resume_star_into_mlp():
        star_checkpoint_in_an_mlp_run(scratch / "r4")
        return scratch / "r4", ["train", "--serial", "--resume", "--run-dir", str(scratch / "r4"), "--no-progress"]

    def cluster_resume_star_into_mlp():
        star_checkpoint_in_an_mlp_run(scratch / "r5")
        return scratch / "r5", ["train", "--resume", "--run-dir", str(scratch / "r5"), "--no-progress",
                                "--minutes", "5"]

    def cluster_resume_damaged_checkpoint():
        star_checkpoint_in_an_mlp_run(scratch / "r6", damage=True)
        return scratch / "r6", ["train", "--resume", "--run-dir", str(scratch / "r6"), "--no-progress"]

    def evaluate_without_digest():
        checkpoint_without_digest(scratch / "r7" / "last.pt")
        return scratch / "r7", ["evaluate", str(scratch / "r7" / "last.pt"), "--episodes", "5", "--no-progress"]

    return [("invalid --run-id", invalid_run_id), ("invalid --run-id, again", invalid_run_id),
            ("router port in use", busy_port), ("router address not this machine's (tls/8.8.8.8)", unbindable),
            ("new run folder on a read-only disk", read_only_run_folder),
            ("evaluate --json onto a read-only disk", evaluate_json_read_only),
            ("train --serial --resume: STAR checkpoint in an MLP run", serial_resume_star_into_mlp),
            ("train --resume (cluster): STAR checkpoint in an MLP run", cluster_resume_star_into_mlp),
            ("train --resume (cluster): damaged checkpoint", cluster_resume_damaged_checkpoint),
            ("evaluate a checkpoint without its sha256", evaluate_without_digest)]


def mid_run_read_only_tb(scratch: Path) -> dict:
    """A tiny cluster run whose tb/ turns read-only 30 s in (TensorBoard flushes every 120 s): warn, go on, exit 0."""
    run_dir = scratch / "mid"
    started = time.monotonic()
    proc = subprocess.Popen([*NAVISTAR, "train", "--run-dir", str(run_dir), "--minutes", "3.5", "--no-progress",
                             *TINY], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    tb = run_dir / "tb"
    mounted = False
    try:
        deadline = time.monotonic() + 90
        while not (run_dir / "checkpoints" / "last.pt").exists() and time.monotonic() < deadline:
            time.sleep(0.5)
        time.sleep(10)
        bind = subprocess.run(["mount", "--bind", str(tb), str(tb)], capture_output=True, check=False)
        mounted = bind.returncode == 0 and subprocess.run(["mount", "-o", "remount,bind,ro", str(tb)],
                                                          capture_output=True, check=False).returncode == 0
        out, _ = proc.communicate(timeout=400)
    finally:
        if proc.poll() is None:
            proc.kill()
        if mounted:
            subprocess.run(["umount", "-l", str(tb)], check=False)
    learner_log = (run_dir / "logs" / "learner.log").read_text() if (run_dir / "logs" / "learner.log").exists() \
        else ""
    warned = "TensorBoard write failed" in learner_log
    fatal = "fatal:" in learner_log or "Traceback" in learner_log
    line = next((ln for ln in learner_log.splitlines() if "TensorBoard write failed" in ln), out.strip()[-200:])
    return {"case": "tb/ read-only mid-run (tiny cluster run, 3.5 min)", "exit_code": proc.returncode,
            "expected_exit": 0, "stderr_lines": "", "traceback": fatal, "folder_unchanged": "",
            "seconds": time.monotonic() - started, "ok": mounted and proc.returncode == 0 and warned and not fatal,
            "message": line.split("WARNING ")[-1][:300] if mounted else "could not bind-mount tb/ read-only"}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--no-mid-run", action="store_true", help="skip the 4-minute mid-run read-only case")
    args = p.parse_args(argv)
    date, head = time.strftime("%Y-%m-%d"), commit()
    failures = 0
    with tempfile.TemporaryDirectory(prefix="bad-inputs-") as tmp, tmpfs(Path(tmp) / "ro", read_only=True) as ro:
        scratch = Path(tmp)
        for name, setup in cases(scratch):
            if ro is None and "read-only" in name:
                print(f"{name:58s} skipped: cannot mount a read-only tmpfs here")
                continue
            folder, command = setup()
            before = tree(folder)
            code, err, seconds = run(command)
            lines = err.strip().splitlines()
            row = {"case": name, "exit_code": code, "expected_exit": 2, "stderr_lines": len(lines),
                   "traceback": "Traceback" in err, "folder_unchanged": tree(folder) == before,
                   "seconds": seconds, "message": lines[-1][:300] if lines else ""}
            row["ok"] = code == 2 and len(lines) == 1 and not row["traceback"] and row["folder_unchanged"]
            failures += not row["ok"]
            kept = "as it was" if row["folder_unchanged"] else "CHANGED"
            print(f"{name:58s} exit {code}  {len(lines)} line(s)  folder {kept}  {seconds:.1f} s  "
                  f"{'ok' if row['ok'] else 'FAIL'}\n    {row['message']}", flush=True)
            append_row(RESULTS, COLUMNS, {"date": date, "commit": head, **row})
        if not args.no_mid_run:
            row = mid_run_read_only_tb(scratch)
            failures += not row["ok"]
            print(f"{row['case']:58s} exit {row['exit_code']}  {'ok' if row['ok'] else 'FAIL'}  {row['seconds']:.0f} s"
                  f"\n    {row['message']}", flush=True)
            append_row(RESULTS, COLUMNS, {"date": date, "commit": head, **row})
    print(f"appended to {RESULTS}; {failures} case(s) failed")
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
