"""Process-wide tuning of the C libraries under the server (the allocator, numpy's BLAS) and of
Python's garbage collector.

The first two are called once at the start of every ``sgalign-server`` command (cli.py) and of
every child process (service/child.py); both are idempotent and do nothing where they do not
apply. :func:`settle_gc` runs once start-up is done: in ``serve`` and in each child.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import sys

log = logging.getLogger(__name__)

#: glibc's mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
#: Blocks below this come from the heap and are reused; larger ones are mapped and unmapped.
MMAP_THRESHOLD_BYTES = 32 << 20  # glibc's largest accepted value on 64-bit (HEAP_MAX_SIZE / 2)
#: Free memory kept at the top of the heap before it is given back to the system.
TRIM_THRESHOLD_BYTES = 128 << 20
#: ``SGALIGN_MALLOC_TUNING=0`` leaves glibc's defaults.
ENV_SWITCH = "SGALIGN_MALLOC_TUNING"
#: ``SGALIGN_GC_FREEZE=0`` leaves Python's collector as it is (:func:`settle_gc`).
GC_SWITCH = "SGALIGN_GC_FREEZE"

_tuned = False


def _switched_off(name: str) -> bool:
    """The environment variable ``name`` turns a tuning off (0, false, no, off; on by default)."""
    return os.environ.get(name, "1").strip().lower() in ("0", "false", "no", "off")


def keep_freed_memory() -> bool:
    """Make glibc's malloc reuse freed blocks of up to 32 MB instead of mapping fresh pages.

    By default glibc maps large blocks (above 128 kB, a threshold it raises as such blocks are
    freed) with their own ``mmap``, unmaps them on free and trims free memory off the heap top
    beyond twice that threshold, so the same sizes allocated again come back as fresh pages. The
    encoder's per-point tensors are 1-4 MB each (30 objects x 512 points x 32-64 channels,
    float32) and numpy's sampling buffers as large: a 30-node P+M+S encode took about 2,000 minor
    page faults and 4 ms of system time per call, a dozen faults and 0.2 ms with this
    (benchmarks/bench_allocator.py; docs/BENCHMARKS.md, Allocator). What is held stays bounded: a heap keeps at most 128 MB free
    at its top, and blocks of 32 MB and more (FAISS indexes, large uploads) are still mapped and
    unmapped.

    Returns True when the settings were applied (glibc, not turned off by ``SGALIGN_MALLOC_TUNING=0``).
    """
    global _tuned
    if _tuned:
        return True
    if _switched_off(ENV_SWITCH):
        return False
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and others: no mallopt
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    ok = mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1 and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1
    if not ok:
        log.debug("mallopt refused the thresholds; glibc's defaults stay")
    _tuned = ok
    return ok


def one_blas_thread() -> None:
    """numpy's BLAS (OpenBLAS) on one thread for the whole process: its calls here are small
    (30 x N similarity matrices, 3 x 3 fits) and come from many request threads at once, and
    OpenBLAS's own threads (process-wide, one per core by default) then fight over the cores. On
    the 2-core machine at load 3.5, 16 sequential uploads took a median 239 ms with OpenBLAS's 2
    threads and 102 ms with 1 (encode 245 -> 38 ms, merge 82 -> 40 ms; docs/BENCHMARKS.md, Upload)."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1, user_api="blas")


def settle_gc() -> None:
    """Once a process has started (the model loaded, the gRPC stack, the store and the children
    set up): collect, then move every object alive into the collector's permanent generation
    (``gc.freeze``), where its full passes no longer walk them.

    The server holds about 330,000 tracked objects after start-up (grpc, SQLAlchemy, FAISS,
    numpy), the merge process 110,000; the uploads' allocations trigger a full pass every 150 or
    so, and each walked all of them: 0.2 s of the server's CPU per pass (2 passes in 300 bench
    uploads, 0.39 s; the merge process 0.11 s), a stop of every request thread meanwhile. Frozen,
    the same passes took 0.035 and 0.041 s. What requests allocate is collected as before.
    ``SGALIGN_GC_FREEZE=0`` leaves the collector as Python sets it."""
    import gc

    if _switched_off(GC_SWITCH):
        return
    gc.collect()
    gc.freeze()
