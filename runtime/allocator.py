"""glibc malloc settings for processes that send and receive large messages.

Every message a role sends is a fresh ``bytes`` of its frame, and every one it receives is another (Zenoh's
payload copied out). With glibc's defaults, blocks above the mmap threshold (128 KiB, raised on the fly up to
32 MiB) and free memory at the heap's top beyond the trim threshold go back to the kernel when freed, so the
next message of that size page-faults its memory in again: 114 minor faults per 300 kB message sent and
received (tests/test_allocator.py), which made a fresh copy of a 283 KiB payload 5-7x slower to send than
the payload itself (bench/transport.py, "raw, copies"). Fixed thresholds keep that memory in the process.

The learner's update is the other client: each of its activations and gradients is a fresh 1-3 MB tensor
(STAR at paper-cpu, batch 128), so with the defaults the first write into each (often the bias copy in
``addmm``) page-faults it in. Measured beside each other on one thread (4 alternating runs, a loaded host):
a paper-cpu update (10 humans) 334-348 ms with the defaults, 285-299 ms tuned (1.16x); STAR quick (5 humans,
smaller tensors) 77 vs 72-76 ms. The serial runner and bench/learner_speed.py tune it as every Node does.
Such an update allocates and frees ~125 MB (its ~31,000 faults an update with the defaults), so the trim
threshold keeps more than that.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import sys

log = logging.getLogger("runtime.allocator")

_M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 << 20  # glibc's largest (HEAP_MAX_SIZE / 2 on 64-bit): a larger one is refused
# Free memory at the heap's top kept for reuse before it goes back to the kernel. A paper-cpu update frees
# ~125 MB at once: with 128 MB kept, some processes still faulted 8,000-15,000 times an update; 512 MB: <= 282.
TRIM_THRESHOLD = 512 << 20


def tune_allocator(mmap_threshold: int = MMAP_THRESHOLD, trim_threshold: int = TRIM_THRESHOLD) -> bool:
    """Set glibc's mmap and trim thresholds for this process; False where this is not glibc, or where
    NAVISTAR_MALLOC_DEFAULTS=1 keeps glibc's defaults (nothing changed then).

    Costs up to ``trim_threshold`` bytes of resident memory that the defaults would have returned.
    """
    if not sys.platform.startswith("linux") or os.environ.get("NAVISTAR_MALLOC_DEFAULTS", "") == "1":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and others: no mallopt
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    ok = mallopt(_M_MMAP_THRESHOLD, mmap_threshold) == 1 and mallopt(_M_TRIM_THRESHOLD, trim_threshold) == 1
    if not ok:
        log.warning("mallopt refused the thresholds (mmap %d, trim %d): glibc's defaults stay", mmap_threshold,
                    trim_threshold)
    return ok
