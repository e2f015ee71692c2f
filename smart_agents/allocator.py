"""Keep freed tensor memory for reuse on CPU, so training steps stop paying page faults.

glibc serves every allocation above its mmap threshold (at most 32 MiB) with a fresh ``mmap``
and returns it with ``munmap`` on free. A training step allocates tensors of tens of MiB (a
batch's frames in bf16, the first convolution's output), so every step the kernel maps and
zeroes those pages again: on the 2-core machines this project is measured on that was a quarter
of the small preset's step. Turning mmap off for ``malloc`` and never trimming the heap makes
those buffers come back from the heap already resident. The cost is that the process keeps its
peak heap until it exits, which a training or evaluation process does anyway.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import sys

# mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
# The largest int mallopt takes: never give heap memory back to the system.
_NEVER_TRIM = 2**31 - 1


@functools.lru_cache(maxsize=1)
def reuse_freed_memory() -> bool:
    """Configure glibc's malloc as described above (once per process); False where unavailable.

    Only affects allocations made after the call. Child processes forked later inherit it.
    """
    if not sys.platform.startswith("linux"):
        return False
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (e.g. musl has no mallopt)
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, _NEVER_TRIM))
