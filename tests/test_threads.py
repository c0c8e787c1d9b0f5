import json
import os
import subprocess
import sys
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
