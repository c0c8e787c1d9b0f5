"""GIST speed, key-frame selection speed, and whether the 0.25 threshold fits real walks.

1. Time ``gist.gist`` per frame (one OpenCV thread) on 640x480 and 1280x720 BGR
   frames, for the default 128 px analysis, the reference's 256 px, and 128 px with
   every filter at full resolution (``support_tol=0``).
2. Time key-frame selection on a synthetic walk (a pan with still stretches).
3. If ``../shared/datasets/ie-tower-dev`` exists: GIST over ordered walk frames
   (1 frame a second), the distribution of distances between consecutive frames,
   between frames of different places, and how many frames the threshold keeps.

Prints figures; asserts nothing.

    python -m experiments.gist_speed [--repeats 50] [--walks all|longest|<walk name>] [--threshold 0.25]
"""

from __future__ import annotations

import argparse
import csv
import statistics
import time
from collections import defaultdict

import cv2
import numpy as np

from app.vision import gist, keyframes
from bench.common import DATASET
from tests.utils import scenes
from tests.vision.test_keyframes import synthetic_walk


def _time(fn, repeats: int) -> tuple[float, float]:
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times) * 1e3, statistics.median(times) * 1e3


def speed(repeats: int) -> None:
    configs = {
        "default (128 px)": gist.GistConfig(),
        "reference size (256 px)": gist.GistConfig(image_size=256, boundary=32),
        "128 px, all filters full-res": gist.GistConfig(support_tol=0.0),
    }
    print("GIST per frame, one OpenCV thread (min / median ms):")
    for width, height in ((640, 480), (1280, 720)):
        frame = cv2.cvtColor(scenes.place_texture(3, (width, height)), cv2.COLOR_GRAY2BGR)
        for name, config in configs.items():
            best, median = _time(lambda: gist.gist(frame, config), repeats)
            print(f"  {width}x{height}  {name:30s} {best:6.2f} / {median:6.2f}")
    frames, moving = synthetic_walk()
    start = time.perf_counter()
    descriptors = gist.gist_batch(frames)
    gist_s = time.perf_counter() - start
    best, median = _time(lambda: keyframes.select_keyframes(descriptors), max(5, repeats // 5))
    kept = keyframes.select_keyframes(descriptors)
    flags = np.zeros(len(frames), bool)
    flags[kept] = True
    print(
        f"Synthetic walk ({len(frames)} frames 320x240; {moving.sum()} moving): GIST {gist_s * 1e3:.0f} ms total, "
        f"select_keyframes {best:.2f} / {median:.2f} ms; kept {len(kept)} "
        f"({flags[moving].sum()} of {moving.sum()} moving, {flags[~moving].sum()} of {(~moving).sum()} still)"
    )


def _percentiles(values: np.ndarray) -> str:
    if values.size == 0:
        return "n/a"
    p = np.percentile(values, [5, 25, 50, 75, 95])
    return "p5 {:.3f}  p25 {:.3f}  median {:.3f}  p75 {:.3f}  p95 {:.3f}  max {:.3f}".format(*p, values.max())


def real_walks(which: str, threshold: float) -> None:
    manifest = DATASET / "manifest.csv"
    if not manifest.exists():
        print(f"No {manifest}: skipping the real-walk threshold check.")
        return
    walks: dict[str, list[tuple[int, str, str]]] = defaultdict(list)
    with manifest.open() as handle:
        for row in csv.DictReader(handle):
            walks[row["walk"]].append((int(row["frame"]), row["path"], row["tag"]))
    if which == "longest":
        names = [max(walks, key=lambda w: len(walks[w]))]
    elif which == "all":
        names = sorted(walks)
    else:
        names = [which]
    consecutive, raw_norms, kept_total, frames_total = [], [], 0, 0
    tagged: list[tuple[str, str, np.ndarray]] = []
    raw_config = gist.GistConfig(normalize=False)
    start = time.perf_counter()
    for name in names:
        rows = sorted(walks[name])
        descriptors = []
        for _, rel, tag in rows:
            # Half-size decode (640x360): GIST analyses at 128 px anyway.
            image = cv2.imread(str(DATASET / rel), cv2.IMREAD_REDUCED_COLOR_2)
            raw = gist.gist(image, raw_config)
            norm = float(np.linalg.norm(raw))
            raw_norms.append(norm)
            descriptors.append(raw / norm if norm > 0 else raw)
            tagged.append((name, tag, descriptors[-1]))
        d = np.stack(descriptors).astype(np.float32)
        consecutive.extend(np.linalg.norm(np.diff(d, axis=0), axis=1).tolist())
        kept = keyframes.select_keyframes(d, threshold)
        kept_total += len(kept)
        frames_total += len(d)
        if len(names) <= 5:
            print(f"  walk {name}: {len(d)} frames, kept {len(kept)} at {threshold}: {kept.tolist()}")
    elapsed = time.perf_counter() - start
    consecutive_a = np.array(consecutive)
    print(
        f"Real walks ({len(names)} walk(s) of ie-tower-dev, {frames_total} frames at 1 frame/s; "
        f"decode + GIST {elapsed / max(1, frames_total) * 1e3:.1f} ms a frame):"
    )
    print(f"  raw (unnormalised) GIST norm: {_percentiles(np.array(raw_norms))}")
    print(f"  consecutive frames (1 s apart): {_percentiles(consecutive_a)}")
    print(f"  fraction of consecutive distances > {threshold}: {(consecutive_a > threshold).mean():.1%}")
    print(f"  key frames kept at {threshold}: {kept_total} of {frames_total} ({kept_total / frames_total:.1%})")
    for t in (0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8):
        kept_t = 0
        for name in names:
            d = np.stack([v for w, _, v in tagged if w == name])
            kept_t += len(keyframes.select_keyframes(d, t))
        print(f"    at {t}: {kept_t} of {frames_total} ({kept_t / frames_total:.1%})")
    if len({tag for _, tag, _ in tagged}) > 1:
        rng = np.random.default_rng(0)
        pairs = []
        while len(pairs) < 2000:
            a, b = rng.integers(0, len(tagged), 2)
            if tagged[a][1] != tagged[b][1]:
                pairs.append(float(np.linalg.norm(tagged[a][2] - tagged[b][2])))
        print(f"  different places (2000 random pairs): {_percentiles(np.array(pairs))}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--walks", default="all", help="all, longest, or one walk name")
    parser.add_argument("--threshold", type=float, default=keyframes.KeyframeConfig().threshold)
    args = parser.parse_args()
    cv2.setNumThreads(1)  # per-frame cost on one core, as one ingest worker sees it
    speed(args.repeats)
    real_walks(args.walks, args.threshold)


if __name__ == "__main__":
    main()
