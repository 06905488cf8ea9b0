"""What every benchmark that appends to docs/results/ shares: the machine's reference figure and the row writer."""

from __future__ import annotations

import csv
import subprocess
import time
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def commit() -> str:
    """The checkout's short commit hash (blank outside a git checkout)."""
    try:
        return subprocess.check_output(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, text=True,
                                       stderr=subprocess.DEVNULL).strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


def reference_gflops(seconds: float = 3.0) -> float:
    """GFLOP/s of one thread on a fixed 256x256 matmul chain: the machine's speed beside the run's."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        a, b = torch.randn(256, 256), torch.randn(256, 256)
        n, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            for _ in range(10):
                a = torch.tanh(a @ b)
            n += 10
        return n * 2 * 256**3 / (time.perf_counter() - start) / 1e9
    finally:
        torch.set_num_threads(threads)


def append_row(path: Path, columns: Sequence[str], row: dict) -> None:
    """Append ``row`` (the ``columns`` of it, blank where missing) to the CSV ``path``, header first if new.
    Counts stay integers, other floats get 4 significant digits. A file written before columns were added
    is rewritten once with the new header (its rows blank in the new columns)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    new = not path.exists()
    if not new:
        with open(path, newline="") as fh:
            reader = csv.DictReader(fh)
            header, rows = reader.fieldnames or [], list(reader)
        if header != list(columns):
            missing = [c for c in header if c not in columns]
            if missing:
                raise ValueError(f"{path}: holds columns {missing} this benchmark does not write")
            with open(path, "w", newline="") as fh:
                writer = csv.DictWriter(fh, fieldnames=list(columns))
                writer.writeheader()
                writer.writerows(rows)
    with open(path, "a", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(columns))
        if new:
            writer.writeheader()
        writer.writerow({k: _cell(k, row.get(k, "")) for k in columns})


def _cell(key: str, value):
    if key in ("updates", "env_steps", "labels", "seed") and isinstance(value, float) and value.is_integer():
        return int(value)
    return f"{value:.4g}" if isinstance(value, float) else value
