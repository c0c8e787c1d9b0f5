"""Thread pools of the native libraries, set once when a process starts serving.

numpy's BLAS (OpenBLAS) starts one thread per core and keeps them spinning for a while
after each product. The products numpy computes per request are small (verification's
500 x 64 by 64 x 1000 blocks), while OpenCV's SIFT, faiss and the other request share the
same two cores, so the spinning threads only take time from them. On ie-tower-dev (40
query frames, every test on, in process) one numpy BLAS thread measured 130 ms a photo at
the median against 153 ms with two (SIFT 71 against 85 ms). faiss's and OpenCV's own
BLAS copies are left alone: faiss's quantization at one BLAS thread took 83 ms against 10.

Every process that computes sets it through ``app.process.prepare_compute_process``: the
server, ``wayfinder worker``, the CLI's local mode (``wayfinder import --train``, ``train``,
``walk``) and the in-process evaluation. The last two did not until 2026-12-18. Training all
1528 ie-tower-dev images there took 173-199 s against 134-151 s in three runs each
(``bench/ingest_train.py``; the confidence self-calibration 90 against 44 s in an ad-hoc run),
and the Corridor evaluation 109 against 70 s, with the same report.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from threadpoolctl import ThreadpoolController

__all__ = ["limit_numpy_blas"]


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
