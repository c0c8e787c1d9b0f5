"""What every process that computes sets up first, in one call.

The server (its lifespan), ``wayfinder worker``, the CLI's local mode (``import --train``,
``train``, ``walk``) and the in-process evaluation all train or localize in their own
process, and each must run the native libraries as the server does: glibc keeping freed
memory (``app/allocator.py``) and numpy's BLAS on ``numpy_blas_threads`` (``app/threads.py``).
Until 2026-12-18 the local mode and the evaluation made only the first call, and their
training took a third longer (``app/threads.py`` has the figures).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from app.allocator import keep_freed_memory
from app.threads import limit_numpy_blas

if TYPE_CHECKING:
    from app.config import Settings

__all__ = ["prepare_compute_process"]


def prepare_compute_process(settings: Settings) -> None:
    """Apply ``settings.malloc_trim_threshold_mb`` and ``settings.numpy_blas_threads`` to this
    process. Both are process-wide and idempotent; call it before the first photo or training."""
    keep_freed_memory(settings.malloc_trim_threshold_mb)
    limit_numpy_blas(settings.numpy_blas_threads)
