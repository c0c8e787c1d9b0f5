from pathlib import Path

import cv2  # noqa: F401 - loads OpenCV's own BLAS, which must be left alone
import faiss  # noqa: F401 - likewise faiss's
import numpy as np
import pytest
from threadpoolctl import ThreadpoolController

from app.threads import limit_numpy_blas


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


def _numpy_blas_threads() -> list[int]:
    return [lib.num_threads for lib in ThreadpoolController().select(user_api="blas").lib_controllers
            if _numpy_own(lib.filepath)]


def _widen_numpy_blas() -> None:
    for lib in ThreadpoolController().select(user_api="blas").lib_controllers:
        if _numpy_own(lib.filepath):
            lib.set_num_threads(2)


def test_local_mode_and_in_process_evaluation_limit_numpys_blas(restore_threads, tmp_path, monkeypatch):
    # They train and localize in their own process, which must compute as the server does:
    # two BLAS threads beside the verification threads doubled the self-calibration's time.
    if not _numpy_blas_threads():
        pytest.skip("numpy here does not vendor its BLAS")
    from app.cli import _Local
    from app.evaluation.runner import InProcess

    monkeypatch.setenv("WAYFINDER_DATABASE_URL", f"sqlite:///{tmp_path / 'local.db'}")
    monkeypatch.setenv("WAYFINDER_NUMPY_BLAS_THREADS", "1")
    _widen_numpy_blas()
    assert set(_numpy_blas_threads()) == {2}
    _Local().close()
    assert set(_numpy_blas_threads()) == {1}

    _widen_numpy_blas()
    InProcess(progress=False).close()
    assert set(_numpy_blas_threads()) == {1}
