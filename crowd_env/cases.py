"""Episode cases: every episode is generated from a (stream, index) pair.

Streams never overlap: each case's random generator is seeded from
``SeedSequence([stream_code, seed, index])``, so a validation case can never
equal a test or training case, whatever the counts. Test and validation cases
ignore the run seed (``seed`` is 0 for them), so every run evaluates on the same
cases; CrowdNav likewise fixes its test cases (it offsets them from 1000).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

Stream = Literal["train", "val", "test"]
STREAM_CODES: dict[str, int] = {"val": 1, "test": 2, "train": 3}


@dataclass(frozen=True)
class Case:
    """One reproducible episode: its stream, index in the stream and (train only) the run seed."""

    stream: Stream
    index: int
    seed: int = 0

    def __post_init__(self) -> None:
        if self.stream not in STREAM_CODES:
            raise ValueError(f"case.stream: must be one of {list(STREAM_CODES)}, got {self.stream!r}")
        if self.index < 0:
            raise ValueError(f"case.index: must be >= 0, got {self.index}")
        if self.seed < 0:
            raise ValueError(f"case.seed: must be >= 0, got {self.seed}")

    def rng(self) -> np.random.Generator:
        seed = self.seed if self.stream == "train" else 0
        return np.random.default_rng(np.random.SeedSequence([STREAM_CODES[self.stream], seed, self.index]))


class CaseCounter:
    """Hands out consecutive cases of one stream (used for auto-reset)."""

    def __init__(self, stream: Stream = "train", start: int = 0, seed: int = 0) -> None:
        Case(stream, start, seed)  # validate
        self.stream: Stream = stream
        self.next_index = start
        self.seed = seed

    def __call__(self) -> Case:
        case = Case(self.stream, self.next_index, self.seed)
        self.next_index += 1
        return case
