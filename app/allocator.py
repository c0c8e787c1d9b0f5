"""glibc malloc in a process that runs SIFT: keep freed memory instead of returning it.

One SIFT extraction at 640 px builds two Gaussian and difference-of-Gaussian pyramids
(detection, then the upright descriptors) whose first octave is the image upsampled to
1280x720: dozens of float32 buffers of about 3.7 MB, all freed when the call returns.
glibc's defaults then give most of that memory back to the kernel (the heap's top is
trimmed past twice the dynamic mmap threshold), and the next photo takes a page fault
for every 4 KB it touches again. On these 2 cores (a Firecracker VM, where a fault is
expensive) that measured about 18,900 minor faults and 73 ms for one ``features.extract``
against about 1,900 faults and 46-50 ms when the memory happened to stay (ad hoc, 60
ie-tower-dev query frames at 640 px, 700 keypoints; which of the two a process got
depended on its allocation history). With the thresholds below set at start, a whole
in-process localization (every test on) took 88-92 ms at the median against 118-129 ms,
and the features stage 51-53 ms against 78-85 ms.

``keep_freed_memory`` fixes both thresholds, which also turns off glibc's dynamic
adjustment: blocks under ``MAX_MMAP_THRESHOLD`` come from the heap, and a heap keeps up to
``trim_threshold_mb`` of free memory at its top. The price is resident memory that stays
at its high-water mark (each thread arena keeps what its largest request needed).
Elsewhere than glibc (macOS, musl) it does nothing.

It also sets glibc's top pad to ``ARENA_HEAP_SIZE``. A worker thread's arena grows in
heaps of at most 64 MB, and when the top heap frees up entirely glibc unmaps it, whatever
the trim threshold, unless the heap below has less free room than the pad. On one
ie-tower-dev database a request's worker went past one heap, and every request then took
about 13,000 minor faults and about 35 ms more of SIFT (2026-12-18: a map of the 1262
gallery images; the 1528-image map's server took 14 faults a request). With the pad no
heap is given back; the main arena asks the kernel for 64 MB more address space each time
it grows, which costs no resident memory until used.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform

__all__ = ["MAX_MMAP_THRESHOLD", "ARENA_HEAP_SIZE", "keep_freed_memory"]

# mallopt parameter numbers, from glibc's malloc.h.
_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3

#: The largest mmap threshold glibc accepts on 64-bit (half its 64 MB arena heap).
MAX_MMAP_THRESHOLD = 32 * 1024 * 1024
#: The size of one heap of a thread arena on 64-bit (glibc's HEAP_MAX_SIZE).
ARENA_HEAP_SIZE = 2 * MAX_MMAP_THRESHOLD


def _glibc() -> ctypes.CDLL | None:
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    return libc if hasattr(libc, "mallopt") else None


def keep_freed_memory(trim_threshold_mb: int) -> bool:
    """Serve blocks under 32 MB from the heap, keep up to ``trim_threshold_mb`` MB of
    freed memory at each heap's top, and keep a thread arena's heaps mapped (the top pad).
    0 leaves glibc's defaults. Returns whether all three were set (False off glibc)."""
    if trim_threshold_mb <= 0:
        return False
    libc = _glibc()
    if libc is None:
        return False
    libc.mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    libc.mallopt.restype = ctypes.c_int
    trim = min(trim_threshold_mb * 1024 * 1024, 2**31 - 1)
    return (
        bool(libc.mallopt(_M_MMAP_THRESHOLD, MAX_MMAP_THRESHOLD))
        and bool(libc.mallopt(_M_TRIM_THRESHOLD, trim))
        and bool(libc.mallopt(_M_TOP_PAD, ARENA_HEAP_SIZE))
    )
