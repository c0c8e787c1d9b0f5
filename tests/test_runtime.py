"""app.runtime: a process that computes, set up.

glibc's allocator: freed SIFT-sized blocks stay in the heap instead of faulting in again.
mallopt is process-wide and glibc's dynamic thresholds cannot be restored, so every
check runs in a fresh interpreter. The probe does what one extraction does to the heap:
sixteen 3.7 MB blocks (a 1280x720 float32 pyramid layer each) allocated, written and
freed together, round after round, counting the minor page faults of the last rounds.

numpy's BLAS threads: only numpy's own BLAS is limited, in every process that computes.

The garbage collector: the objects alive after startup are left out of collections while serving.
"""

from __future__ import annotations

import gc
import json
import os
import platform
import subprocess
import sys
import textwrap
import weakref
from pathlib import Path

import cv2  # noqa: F401 - loads OpenCV's own BLAS, which must be left alone
import faiss  # noqa: F401 - likewise faiss's
import numpy as np
import pytest
from threadpoolctl import ThreadpoolController

from app.runtime import (
    exempt_startup_objects_from_gc,
    keep_freed_memory,
    limit_numpy_blas,
    return_startup_objects_to_gc,
)

# ---------------------------------------------------------------- glibc's allocator

# The skip asks the platform, not ``_glibc`` itself: a ``_glibc`` that failed to find glibc
# would otherwise skip every check here and pass.
glibc_only = pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's"
)

ROOT = Path(__file__).resolve().parents[1]
#: Blocks a probe round allocates; memory given back faults in again at least once a block
#: (about 900 times with 4 KB pages, fewer with transparent huge pages).
BLOCKS = 16

PROBE = textwrap.dedent("""
    import ctypes, json, resource, sys

    def faults_per_round(libc, rounds=6, blocks=16, size=1280 * 720 * 4):  # blocks: BLOCKS
        libc.malloc.restype = ctypes.c_void_p
        libc.malloc.argtypes = (ctypes.c_size_t,)
        libc.free.argtypes = (ctypes.c_void_p,)
        counts = []
        for _ in range(rounds):
            before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            pointers = [libc.malloc(size) for _ in range(blocks)]
            for p in pointers:
                ctypes.memset(p, 1, size)
            for p in pointers:
                libc.free(p)
            counts.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
        return counts[2:]
""")


def _run(body: str, env: dict[str, str] | None = None) -> dict:
    code = PROBE + textwrap.dedent(body)
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120, env=env)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


@glibc_only
def test_glibc_defaults_fault_every_round_and_kept_memory_does_not() -> None:
    default = _run("""
        libc = ctypes.CDLL("libc.so.6")
        print(json.dumps({"faults": faults_per_round(libc)}))
    """)
    kept = _run("""
        from app.runtime import _glibc, keep_freed_memory
        applied = keep_freed_memory(256)
        print(json.dumps({"applied": applied, "faults": faults_per_round(_glibc())}))
    """)
    assert min(default["faults"]) >= BLOCKS  # returned memory faults in again, block by block
    assert kept["applied"] is True
    assert max(kept["faults"]) < BLOCKS


def _worker_faults(trim_threshold_mb: int, blocks: int = BLOCKS) -> list[int]:
    """Faults a round in a worker thread of a fresh interpreter, after
    ``keep_freed_memory(trim_threshold_mb)``."""
    return _run(f"""
        import threading
        from app.runtime import _glibc, keep_freed_memory
        keep_freed_memory({trim_threshold_mb})
        out = {{}}
        worker = threading.Thread(target=lambda: out.update(faults=faults_per_round(_glibc(), blocks={blocks})))
        worker.start()
        worker.join()
        print(json.dumps(out))
    """)["faults"]


@glibc_only
def test_a_worker_threads_arena_keeps_freed_memory_too() -> None:
    # Requests compute in worker threads, whose allocations come from per-thread arenas.
    assert min(_worker_faults(0)) >= BLOCKS
    assert max(_worker_faults(256)) < BLOCKS


@glibc_only
def test_a_worker_threads_arena_past_one_heap_keeps_its_memory() -> None:
    # A thread arena grows in heaps of at most 64 MB, and glibc unmaps a heap that frees up
    # whatever the trim threshold. One request's SIFT buffers, numpy arrays and index reads
    # can take a worker past one heap: on one ie-tower-dev database every request then took
    # about 13,000 faults (docs/decisions/0011-allocator-keeps-freed-memory.md). 24 blocks are 88 MB.
    assert max(_worker_faults(256, blocks=24)) < 24


@glibc_only
def test_zero_leaves_glibc_alone() -> None:
    assert keep_freed_memory(0) is False
    untouched = _run("""
        from app.runtime import _glibc, keep_freed_memory
        applied = keep_freed_memory(0)
        print(json.dumps({"applied": applied, "faults": faults_per_round(_glibc())}))
    """)
    assert untouched["applied"] is False
    assert min(untouched["faults"]) >= BLOCKS


@glibc_only
def test_the_server_keeps_freed_memory_from_its_settings(tmp_path: Path) -> None:
    body = """
        import os
        from fastapi.testclient import TestClient
        from app.runtime import _glibc
        from app.config import Settings
        from app.db import migrate_to_head
        from app.main import create_app

        settings = Settings(database_url=os.environ["PROBE_DB"], admin_token="t" * 24)
        migrate_to_head(settings.database_url)
        with TestClient(create_app(settings)) as client:
            assert client.get("/health").status_code == 200
            print(json.dumps({"faults": faults_per_round(_glibc())}))
    """
    env = {"PATH": "/usr/bin:/bin", "PROBE_DB": f"sqlite:///{tmp_path / 'probe.db'}"}
    served = _run(body, env=env)
    assert max(served["faults"]) < BLOCKS
    untuned = _run(body, env={**env, "WAYFINDER_MALLOC_TRIM_THRESHOLD_MB": "0"})
    assert min(untuned["faults"]) >= BLOCKS


def test_the_setting_is_read_from_the_environment_and_refuses_bad_values(monkeypatch) -> None:
    from pydantic import ValidationError

    from app.config import Settings

    assert Settings(admin_token="x").malloc_trim_threshold_mb == 256
    monkeypatch.setenv("WAYFINDER_MALLOC_TRIM_THRESHOLD_MB", "0")
    assert Settings(admin_token="x").malloc_trim_threshold_mb == 0
    for bad in ("-1", "2048", "lots"):
        monkeypatch.setenv("WAYFINDER_MALLOC_TRIM_THRESHOLD_MB", bad)
        with pytest.raises(ValidationError, match="malloc_trim_threshold_mb"):
            Settings(admin_token="x")


# ---------------------------------------------------------------- numpy's BLAS threads


@pytest.fixture
def restore_threads():
    before = {lib.filepath: lib.num_threads for lib in ThreadpoolController().lib_controllers}
    yield before
    for lib in ThreadpoolController().lib_controllers:
        if lib.filepath in before:
            lib.set_num_threads(before[lib.filepath])


def _numpy_own(path: str) -> bool:
    return Path(path).resolve().is_relative_to(Path(np.__file__).resolve().parent.parent / "numpy.libs")


def test_only_numpys_blas_is_limited(restore_threads):
    if not any(_numpy_own(p) for p in restore_threads):
        pytest.skip("numpy here does not vendor its BLAS")
    assert limit_numpy_blas(1) >= 1
    after = {lib.filepath: lib.num_threads for lib in ThreadpoolController().select(user_api="blas").lib_controllers}
    for path, threads in after.items():
        if _numpy_own(path):
            assert threads == 1
        elif "scipy.libs" not in path:
            assert threads == restore_threads[path], path


def test_zero_leaves_every_library_as_it_was(restore_threads):
    assert limit_numpy_blas(0) == 0
    assert {lib.filepath: lib.num_threads for lib in ThreadpoolController().lib_controllers} == restore_threads


# Run in a fresh process: once this process's numpy BLAS has been limited (any app's lifespan
# does it), OpenBLAS may not take more threads again, so the test could not widen it first.
_LIMITED_BY = """
import json
from pathlib import Path
import numpy as np
from threadpoolctl import ThreadpoolController

def numpy_threads():
    root = Path(np.__file__).resolve().parent.parent / "numpy.libs"
    return sorted({lib.num_threads for lib in ThreadpoolController().select(user_api="blas").lib_controllers
                   if Path(lib.filepath).resolve().is_relative_to(root)})

def widen():
    for lib in ThreadpoolController().select(user_api="blas").lib_controllers:
        lib.set_num_threads(2)
    return numpy_threads()

from app.cli.local import LocalBackend
from app.evaluation.runner import InProcess
seen = {"widened": widen()}
LocalBackend().close()
seen["local"] = numpy_threads()
seen["widened_again"] = widen()
InProcess(progress=False).close()
seen["in_process"] = numpy_threads()
print(json.dumps(seen))
"""


def test_local_mode_and_in_process_evaluation_limit_numpys_blas(tmp_path):
    # They train and localize in their own process, which must compute as the server does:
    # two BLAS threads beside the verification threads doubled the self-calibration's time.
    env = {
        **os.environ,
        "WAYFINDER_DATABASE_URL": f"sqlite:///{tmp_path / 'local.db'}",
        "WAYFINDER_NUMPY_BLAS_THREADS": "1",
        "PYTHONPATH": str(Path(__file__).resolve().parents[1]),
    }
    done = subprocess.run([sys.executable, "-c", _LIMITED_BY], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    seen = json.loads(done.stdout.strip().splitlines()[-1])
    if seen["widened"] != [2] or seen["widened_again"] != [2]:
        pytest.skip(f"numpy's BLAS here does not take 2 threads ({seen})")
    assert seen["local"] == [1]
    assert seen["in_process"] == [1]


# ---------------------------------------------------------------- the garbage collector


def test_freeze_exempts_live_objects_and_thaw_returns_them() -> None:
    kept = [[i] for i in range(1000)]  # containers the collector would walk
    try:
        frozen = exempt_startup_objects_from_gc()
        assert frozen == gc.get_freeze_count() >= len(kept)
    finally:
        return_startup_objects_to_gc()
    assert gc.get_freeze_count() == 0


def test_the_server_freezes_at_startup_and_thaws_at_shutdown(settings_factory, make_client) -> None:
    assert gc.get_freeze_count() == 0
    with make_client(settings_factory()) as client:
        assert gc.get_freeze_count() > 0
        assert client.get("/health").status_code == 200
    assert gc.get_freeze_count() == 0


def test_freeze_collects_the_garbage_first() -> None:
    # Garbage in a reference cycle at startup would otherwise be frozen and kept until shutdown.
    class Node:
        pass

    enabled = gc.isenabled()
    gc.disable()  # no automatic collection may free the cycle for us
    try:
        node = Node()
        node.self = node  # type: ignore[attr-defined]
        gone = weakref.ref(node)
        del node
        try:
            exempt_startup_objects_from_gc()
            assert gone() is None
        finally:
            return_startup_objects_to_gc()
    finally:
        if enabled:
            gc.enable()
