"""glibc's malloc set up for training: the memory a step frees stays for the next step.

Why: a training step allocates and frees tens of MB of activations and gradients. glibc serves
every block above M_MMAP_THRESHOLD (128 KB at start) with a fresh `mmap` and unmaps it on free,
so each step page-faults and zeroes all of them again. glibc raises the threshold only after a
large mapped block is freed, which reading the splits into RAM happens to do and streaming them
does not: the same batch's step took 84–91 ms in a streaming process and 72–73 ms in the in-RAM
one (10× set, one thread), and 72–73 ms in the streaming one once the threshold was fixed at
32 MB. Fixing it (and the trim threshold, so the top of the heap is not returned after every
step) makes the speed independent of how the data was read. The cost is that up to a few hundred
MB freed by one step stay in the process for the next.

Linux with glibc only; elsewhere `keep_freed_memory` does nothing and says so.
"""

from __future__ import annotations

import ctypes
import sys

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameter numbers (malloc.h)
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 << 20  # glibc's own upper limit for the dynamic threshold on 64-bit
TRIM_THRESHOLD = 256 << 20


def keep_freed_memory(
    mmap_threshold: int = MMAP_THRESHOLD, trim_threshold: int = TRIM_THRESHOLD
) -> bool:
    """Fix glibc's mmap and trim thresholds for this process; False where there is no glibc."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, mmap_threshold)) and bool(
        mallopt(M_TRIM_THRESHOLD, trim_threshold)
    )
