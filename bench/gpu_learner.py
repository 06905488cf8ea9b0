"""GPU learner check: STAR updates/s on an accelerator, then a short paper-preset training burst.

Usage (on a machine with a CUDA GPU, from the repository root):

    python bench/gpu_learner.py [--out DIR] [--seconds 5] [--burst-minutes 5] [--actors 10]

1. Speed: ``SacAgent.update`` updates/s for STAR small and STAR paper (the official sizes, T=4,
   the paper's scenario with 10 humans) at batch 256 and 1024, under fp32, TF32 and bf16 autocast,
   and for STAR paper at batch 256 also with ``torch.compile`` (default and reduce-overhead = CUDA
   graphs), plus the MLP encoder for reference. Goal (issue 10): >= 200 STAR-paper updates/s at
   batch 256 on one H100-class GPU.
2. Burst: ``navistar train --preset navistar`` (STAR paper, learned reward, scripted teacher) for
   ``--burst-minutes`` with ``learner.device=cuda``, ``--actors`` CPU actor processes and a
   100-case test at the end; prints updates, env steps and the test table.

Everything is written to ``--out`` (default ``$OUT`` if set, else runs/gpu_learner): ``speed.json``,
``speed.txt``, ``burst_curve.csv``, ``burst_test.json`` and ``burst_learner.log`` (the burst's run
folder itself stays in a temporary folder). ``--device cpu --seconds 1 --burst-minutes 0.5
--burst-preset quick`` is a smoke test of the script on a CPU-only machine.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from learner_speed import fill_buffer, time_updates  # noqa: E402

from crowd_env.config import preset  # noqa: E402
from learner import LearnerConfig, SacAgent  # noqa: E402
from networks.config import EncoderConfig  # noqa: E402

ENCODERS = {"STAR small": EncoderConfig.small(), "STAR paper": EncoderConfig.paper(),
            "MLP (width 128)": EncoderConfig(kind="mlp")}


def variants(name: str, batch: int, device: str) -> list[tuple[str, dict]]:
    """(label, LearnerConfig changes) to time for one encoder and batch."""
    if device == "cpu":  # the smoke test: one variant each
        return [("fp32", {"precision": "fp32"})]
    if name.startswith("MLP"):
        return [("tf32", {"precision": "tf32"})]
    rows = [("fp32", {"precision": "fp32"}), ("tf32", {"precision": "tf32"}), ("bf16", {"precision": "bf16"})]
    if name == "STAR paper" and batch == 256:
        rows += [("tf32+compile", {"precision": "tf32", "compile": "default"}),
                 ("bf16+cudagraphs", {"precision": "bf16", "compile": "reduce-overhead"})]
    return rows


def speed(args: argparse.Namespace) -> list[dict]:
    env_cfg = preset("paper").replace(history_length=4)
    rows = []
    buffers = {}
    for name, enc_cfg in ENCODERS.items():
        for batch in args.batches:
            if batch not in buffers:
                buffers[batch] = fill_buffer(env_cfg, max(4096, 4 * batch), batch)
            for label, changes in variants(name, batch, args.device):
                torch.manual_seed(0)
                started = time.perf_counter()
                try:
                    agent = SacAgent(env_cfg, enc_cfg, LearnerConfig(batch_size=batch, device=args.device, **changes))
                    for _ in range(3 if changes.get("compile", "off") == "off" else 10):  # compiles happen here
                        agent.update(buffers[batch].sample())
                    warm_s = time.perf_counter() - started
                    if agent.compile_failures:  # the agent fell back to eager: not a compiled figure
                        raise RuntimeError("compile failed: " + "; ".join(agent.compile_failures))
                    ups, n = time_updates(agent, buffers[batch], args.seconds)
                    row = {"encoder": name, "batch": batch, "variant": label, "updates_per_s": ups, "updates": n,
                           "warmup_s": warm_s}
                except Exception as err:  # one variant failing (e.g. a compile error) must not hide the others
                    row = {"encoder": name, "batch": batch, "variant": label, "error": f"{type(err).__name__}: {err}"}
                rows.append(row)
                shown = f"{row['updates_per_s']:.1f} updates/s" if "error" not in row else row["error"][:200]
                print(f"  {name:<16} batch {batch:>4} {label:<16} {shown}", flush=True)
                if args.device.startswith("cuda"):
                    torch.cuda.empty_cache()
    return rows


def burst(args: argparse.Namespace, out: Path) -> dict:
    # The run folder (checkpoints, logs, TensorBoard) stays out of --out: the device tool returns at most
    # 8 files. Its curve, test table and learner log are copied beside speed.json.
    run_dir = Path(tempfile.mkdtemp(prefix="navistar-burst-")) / "burst"
    cmd = [sys.executable, "-m", "navistar.cli", "train", "--preset", args.burst_preset, "--minutes",
           str(args.burst_minutes), "--run-dir", str(run_dir), "--no-progress", "--actors", str(args.actors),
           "--set", f"learner.device={args.device}", "--set", f"test_episodes={args.burst_test_episodes}",
           "--set", "cluster.learner_torch_threads=2"]
    print(f"[{time.strftime('%H:%M:%S')}] {' '.join(cmd[2:])}", flush=True)
    code = subprocess.call(cmd, cwd=ROOT)
    result: dict = {"exit_code": code, "command": cmd[2:]}
    curve = run_dir / "cluster_curve.csv"
    if curve.exists():
        lines = curve.read_text().splitlines()
        result["curve_last"] = dict(zip(lines[0].split(","), lines[-1].split(","), strict=False))
    if (run_dir / "test.json").exists():
        result["test"] = json.loads((run_dir / "test.json").read_text())
    for name, target in (("cluster_curve.csv", "burst_curve.csv"), ("test.json", "burst_test.json"),
                         ("logs/learner.log", "burst_learner.log")):
        if (run_dir / name).exists():
            shutil.copy(run_dir / name, out / target)
    result["run_dir"] = str(run_dir)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="\n".join(__doc__.splitlines()[2:]))
    parser.add_argument("--device", default="cuda", help="learner device (default cuda; cpu = smoke test)")
    parser.add_argument("--seconds", type=float, default=5.0, help="timing window per row (default 5 s)")
    parser.add_argument("--batches", type=int, nargs="+", default=[256, 1024], help="batch sizes (256 1024)")
    parser.add_argument("--burst-minutes", type=float, default=5.0, help="training burst budget; 0 = skip")
    parser.add_argument("--burst-preset", default="navistar", help="training preset of the burst (navistar)")
    parser.add_argument("--burst-test-episodes", type=int, default=100, help="test cases after the burst (100)")
    parser.add_argument("--actors", type=int, default=10, help="CPU actor processes in the burst (default 10)")
    parser.add_argument("--out", default=os.environ.get("OUT") or "runs/gpu_learner", help="output folder")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise SystemExit("gpu_learner: torch sees no CUDA device (use --device cpu for a smoke test)")
        device_name = torch.cuda.get_device_name()
    else:
        device_name = "cpu"
    # A GPU learner needs a few CPU threads for its host work; on a shared CPU more than one thread stalls.
    torch.set_num_threads(min(4, os.cpu_count() or 1) if args.device.startswith("cuda") else 1)
    print(f"gpu_learner on {device_name}, torch {torch.__version__}", flush=True)
    rows = speed(args)
    report = {"device": device_name, "torch": torch.__version__, "speed": rows}
    lines = [f"SAC learner on {device_name} (paper scenario, 10 humans, T=4; heads 256x256)",
             f"{'encoder':<16} {'batch':>5} {'variant':<16} {'updates/s':>10} {'ms/update':>10}"]
    for r in rows:
        if "error" in r:
            lines.append(f"{r['encoder']:<16} {r['batch']:>5} {r['variant']:<16} failed: {r['error'][:60]}")
        else:
            lines.append(f"{r['encoder']:<16} {r['batch']:>5} {r['variant']:<16} {r['updates_per_s']:>10.1f} "
                         f"{1e3 / r['updates_per_s']:>10.2f}")
    paper = [r["updates_per_s"] for r in rows if r["encoder"] == "STAR paper" and r["batch"] == 256
             and "error" not in r]
    if paper:
        lines.append(f"best STAR paper at batch 256: {max(paper):.1f} updates/s (goal >= 200 on an H100)")
    text = "\n".join(lines)
    print("\n" + text, flush=True)
    (out / "speed.txt").write_text(text + "\n")
    (out / "speed.json").write_text(json.dumps(report, indent=2) + "\n")
    if args.burst_minutes > 0:
        report["burst"] = burst(args, out)
        (out / "speed.json").write_text(json.dumps(report, indent=2) + "\n")
        b = report["burst"]
        last, test = b.get("curve_last", {}), b.get("test", {})
        print(f"burst ({args.burst_preset}, {args.burst_minutes:g} min, {args.actors} actors): exit {b['exit_code']}, "
              f"{last.get('updates', '?')} updates ({last.get('updates_per_s', '?')}/s), "
              f"{last.get('env_steps', '?')} env steps; test success {test.get('success_rate', float('nan')):.3f} "
              f"on {test.get('episodes', 0)} cases")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
