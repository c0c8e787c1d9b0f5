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
