"""What localize's hints (``floor``, ``near``) do to its answers on a dataset's query photos.

    python -m experiments.localize_hints --db PATH [--dataset DIR] [--port 8770] [--limit N] [--json PATH]

Starts ``wayfinder serve`` on ``--db`` (a SQLite file holding a trained building named after the
dataset, e.g. made by ``wayfinder import NAME gallery.manifest.csv --graph graph.json --train``
from the manifest's gallery rows, so that the query photos are new photos, as the stride
protocol asks), then asks every query photo three times: alone, with ``floor`` its true floor,
and with ``near`` its true place (the user was there a moment ago). Prints, per variant, place
top-1, the share localized, the precision of ``localized``, the localized-and-wrong share, the
ECE (10 bins) and the precision at a confidence of 0.9 or more, and how the answers the photo
alone gave confidently at a wrong floor fared.
"""

from __future__ import annotations

import argparse
import csv
import secrets
import sys
from pathlib import Path

import numpy as np

from bench.common import DATASET, add_json_argument, start_server, stop_server, table, write_json

VARIANTS = ("alone", "floor", "near")


def ece(confidence: np.ndarray, right: np.ndarray, bins: int = 10) -> float:
    """Expected calibration error over ``bins`` equal-width bins; (n,) float64 and (n,) bool."""
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.digitize(confidence, edges[1:-1]), 0, bins - 1)
    total = 0.0
    for b in range(bins):
        inside = which == b
        if inside.any():
            total += inside.mean() * abs(confidence[inside].mean() - right[inside].mean())
    return float(total)


def summary(answers: list[dict], truth: list[str]) -> dict:
    right = np.array([a["tag"] == t for a, t in zip(answers, truth, strict=True)])
    localized = np.array([a["status"] == "localized" for a in answers])
    confidence = np.array([float(a["confidence"]) for a in answers])
    sure = confidence >= 0.9
    return {
        "questions": len(answers),
        "place_top1": float(right.mean()),
        "localized": float(localized.mean()),
        "localized_precision": float(right[localized].mean()) if localized.any() else None,
        "localized_wrong": float((localized & ~right).mean()),
        "ece": ece(confidence, right),
        "precision_at_0_9": float(right[sure].mean()) if sure.any() else None,
        "at_0_9": int(sure.sum()),
    }


def main(argv: list[str] | None = None) -> int:
    import httpx

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--db", type=Path, required=True)
    parser.add_argument("--dataset", type=Path, default=DATASET)
    parser.add_argument("--name", default=None, help="the building's name (default: the dataset folder's)")
    parser.add_argument("--port", type=int, default=8770)
    parser.add_argument("--limit", type=int, default=0, help="ask at most this many query photos (0: all)")
    add_json_argument(parser)
    args = parser.parse_args(argv)
    name = args.name or args.dataset.name
    with open(args.dataset / "manifest.csv", newline="") as source:
        rows = [row for row in csv.DictReader(source) if row.get("split") == "query"]
    rows = rows[: args.limit] if args.limit else rows
    token = secrets.token_urlsafe(16)
    server = start_server(args.db.resolve(), args.port, args.dataset, name, token)
    answers: dict[str, list[dict]] = {v: [] for v in VARIANTS}
    try:
        http = httpx.Client(
            base_url=f"http://127.0.0.1:{args.port}", headers={"Authorization": f"Bearer {token}"}, timeout=120
        )
        building = next(b["id"] for b in http.get("/v1/buildings").json()["buildings"] if b["name"] == name)
        for k, row in enumerate(rows):
            content = (args.dataset / row["path"]).read_bytes()
            for variant, data in (("alone", {}), ("floor", {"floor": row["floor"]}), ("near", {"near": row["tag"]})):
                response = http.post(
                    f"/v1/buildings/{building}/localize", files={"image": ("q.jpg", content, "image/jpeg")}, data=data
                )
                response.raise_for_status()
                answers[variant].append(response.json())
            if k % 25 == 0:
                print(f"{k + 1}/{len(rows)}", file=sys.stderr)
    finally:
        stop_server(server)
    truth = [row["tag"] for row in rows]
    floors = {row["tag"]: row["floor"] for row in rows}
    figures = {v: summary(answers[v], truth) for v in VARIANTS}
    # The photo alone's confident answers at a wrong floor: what each hint made of them.
    wrong_floor = [
        i
        for i, a in enumerate(answers["alone"])
        if a["status"] == "localized" and a["tag"] != truth[i] and str(a["floor"]) != str(floors[truth[i]])
    ]
    figures["alone_localized_wrong_floor"] = {
        "n": len(wrong_floor),
        **{
            v: {
                "still_localized_wrong": sum(
                    answers[v][i]["status"] == "localized" and answers[v][i]["tag"] != truth[i] for i in wrong_floor
                ),
                "right": sum(answers[v][i]["tag"] == truth[i] for i in wrong_floor),
            }
            for v in ("floor", "near")
        },
    }
    keys = ("place_top1", "localized", "localized_precision", "localized_wrong", "ece", "precision_at_0_9")
    print(
        table(
            [[v, *("-" if figures[v][k] is None else f"{figures[v][k]:.3f}" for k in keys)] for v in VARIANTS],
            ["variant", *keys],
        )
    )
    print("the photo alone's localized answers at a wrong floor:", figures["alone_localized_wrong_floor"])
    write_json(args.json, "localize_hints", figures)
    return 0


if __name__ == "__main__":
    sys.exit(main())
