"""A process that computes, set up: glibc's allocator, numpy's BLAS threads, the garbage
collector, and the start-up the server's lifespan (``app.main``) and ``wayfinder worker``
share.

Every process that trains or localizes (the server, ``wayfinder worker``, the CLI's local
mode: ``import --train``, ``train``, ``walk``; the in-process evaluation) calls
``prepare_compute_process`` before its first photo or training, so that it computes as
the server does. ``open_job_process`` does that and opens the database for the lifespan
and the worker.

**glibc's allocator: keep freed memory** (``keep_freed_memory``). One SIFT extraction at
640 px builds two Gaussian and difference-of-Gaussian pyramids (detection, then the upright
descriptors) whose first octave is the image upsampled to 1280x720: dozens of float32
buffers of about 3.7 MB, all freed when the call returns. glibc's defaults then give most
of that memory back to the kernel (the heap's top is trimmed past twice the dynamic mmap
threshold), and the next photo takes a page fault for every 4 KB it touches again. On
these 2 cores (a Firecracker VM, where a fault is expensive) that measured about 18,900
minor faults and 73 ms for one ``features.extract`` against about 1,900 faults and 46-50 ms
when the memory happened to stay (ad hoc, 60 ie-tower-dev query frames at 640 px, 700
keypoints; which of the two a process got depended on its allocation history). With the
thresholds below set at start, a whole in-process localization (every test on) took 88-92
ms at the median against 118-129 ms, and the features stage 51-53 ms against 78-85 ms.

``keep_freed_memory`` fixes both thresholds, which also turns off glibc's dynamic
adjustment: blocks under ``MAX_MMAP_THRESHOLD`` come from the heap, and a heap keeps up to
``trim_threshold_mb`` of free memory at its top. The price is resident memory that stays at
its high-water mark (each thread arena keeps what its largest request needed). Elsewhere
than glibc (macOS, musl) it does nothing. It also sets glibc's top pad to
``ARENA_HEAP_SIZE``. A worker thread's arena grows in heaps of at most 64 MB, and when the
top heap frees up entirely glibc unmaps it, whatever the trim threshold, unless the heap
below has less free room than the pad. On one ie-tower-dev database (a map of the 1262
gallery images) a request's worker went past one heap, and every request then took about
13,000 minor faults and about 35 ms more of SIFT; the 1528-image map's server took 14
faults a request. With the pad no heap is given back; the main arena asks the kernel for
64 MB more address space each time it grows, which costs no resident memory until used.

**numpy's BLAS threads** (``limit_numpy_blas``). numpy's BLAS (OpenBLAS) starts one thread
per core and keeps them spinning for a while after each product. The products numpy
computes per request are small (verification's 500 x 64 by 64 x 1000 blocks), while
OpenCV's SIFT, faiss and the other request share the same two cores, so the spinning
threads only take time from them. On ie-tower-dev (40 query frames, every test on, in
process) one numpy BLAS thread measured 130 ms a photo at the median against 153 ms with
two (SIFT 71 against 85 ms). faiss's and OpenCV's own BLAS copies are left alone: faiss's
quantization at one BLAS thread took 83 ms against 10. Training all 1528 ie-tower-dev
images in the CLI's local mode took 134-151 s with the limit against 173-199 s without,
in three runs each (``bench/ingest_train.py``; the confidence self-calibration 44 against
90 s in an ad-hoc run), and the Corridor evaluation 70 against 109 s, with the same report.

**The garbage collector** (``exempt_startup_objects_from_gc``). A full collection walks
every container object the process holds, and it holds the GIL while it does: the event
loop and every request wait for it. After the imports (numpy, scipy, OpenCV, SQLAlchemy,
FastAPI) and the index load a server holds about 115,000 such objects, and one full
collection took 28-37 ms on an idle core. Under ``bench/latency.py`` (both cores busy) an
ad-hoc loop-lag probe saw the event loop stall for 76-90 ms about once every 20 s, and
``/health`` then answered in up to 96 ms. Almost all of those objects live as long as the
server, so the lifespan moves them into the permanent generation once startup is done,
and the collector stops walking them; ``return_startup_objects_to_gc`` puts them back at
shutdown (tests start many apps in one process). Frozen objects are still freed by
reference counting when they are dropped. Only a frozen object caught in a reference
cycle would stay until shutdown, and a serving index has none: one loaded from the
1528-image ie-tower-dev map, frozen, was freed as soon as its last reference went (an
ad-hoc weakref check), so a retrain's swap frees the old one.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import platform
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from threadpoolctl import ThreadpoolController

from app.db import create_engine_from_settings, create_session_factory, current_revision, head_revision
from app.services.jobs import JobContext, JobRunner, job_handlers, make_runner
from app.services.localization import localizer_config
from app.services.serving import IndexRegistry

if TYPE_CHECKING:
    from sqlalchemy.engine import Engine
    from sqlalchemy.orm import Session, sessionmaker

    from app.config import Settings

__all__ = [
    "MAX_MMAP_THRESHOLD",
    "ARENA_HEAP_SIZE",
    "keep_freed_memory",
    "limit_numpy_blas",
    "prepare_compute_process",
    "exempt_startup_objects_from_gc",
    "return_startup_objects_to_gc",
    "NotMigrated",
    "JobProcess",
    "open_job_process",
]

# ---------------------------------------------------------------- glibc's allocator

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


# ---------------------------------------------------------------- numpy's BLAS threads


def _numpy_blas_dirs() -> tuple[Path, ...]:
    site = Path(np.__file__).resolve().parent.parent
    # Wheels vendor their BLAS beside the package (numpy.libs, scipy.libs); a numpy linked
    # against a system BLAS keeps it elsewhere and is left as it is.
    return (site / "numpy.libs", site / "scipy.libs", Path(np.__file__).resolve().parent)


def limit_numpy_blas(threads: int) -> int:
    """Let numpy's (and scipy's) BLAS use at most ``threads`` threads; 0 leaves them as they
    are. Returns how many BLAS libraries were limited."""
    if threads <= 0:
        return 0
    dirs = _numpy_blas_dirs()
    limited = 0
    for library in ThreadpoolController().select(user_api="blas").lib_controllers:
        path = Path(library.filepath).resolve()
        if any(path.is_relative_to(d) for d in dirs):
            library.set_num_threads(threads)
            limited += 1
    return limited


def prepare_compute_process(settings: Settings) -> None:
    """Apply ``settings.malloc_trim_threshold_mb`` and ``settings.numpy_blas_threads`` to this
    process. Both are process-wide and idempotent; call it before the first photo or training."""
    keep_freed_memory(settings.malloc_trim_threshold_mb)
    limit_numpy_blas(settings.numpy_blas_threads)


# ---------------------------------------------------------------- the garbage collector


def exempt_startup_objects_from_gc() -> int:
    """Collect once, then exempt every live object from later collections (``gc.freeze``).
    Returns how many objects are frozen."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def return_startup_objects_to_gc() -> None:
    """Return the frozen objects to the oldest generation (``gc.unfreeze``)."""
    gc.unfreeze()


# ---------------------------------------------------------------- start-up of the server and the worker


class NotMigrated(RuntimeError):
    """The database is not at this version's head migration."""


@dataclass(frozen=True)
class JobProcess:
    """What the server's lifespan and ``wayfinder worker`` open: the engine, its sessions
    and the serving indexes (not loaded yet)."""

    settings: Settings
    engine: Engine
    session_factory: sessionmaker[Session]
    registry: IndexRegistry

    def job_runner(self, in_server: bool) -> JobRunner:
        """A runner of every job kind (``job_handlers``), not started."""
        context = JobContext(self.session_factory, self.settings, self.registry)
        return make_runner(self.session_factory, context, job_handlers(), self.settings, in_server=in_server)


def open_job_process(settings: Settings) -> JobProcess:
    """``prepare_compute_process``, then the database of ``settings``, which must be
    migrated to head (``NotMigrated`` otherwise, the engine disposed)."""
    prepare_compute_process(settings)
    engine = create_engine_from_settings(settings)
    at, head = current_revision(engine), head_revision()
    if at != head:
        engine.dispose()
        raise NotMigrated(
            f"the database is at migration {at!r}, not {head!r}; run `wayfinder serve` (it migrates) "
            "or app.db.migrate_to_head first"
        )
    session_factory = create_session_factory(engine)
    registry = IndexRegistry(
        session_factory,
        settings.max_loaded_indexes,
        settings.index_poll_s,
        query_graph=localizer_config(settings).query_ef_search > 0,
    )
    return JobProcess(settings, engine, session_factory, registry)
