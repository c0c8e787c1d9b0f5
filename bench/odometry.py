"""Walk odometry on rendered corridors with a known path, and on ie-tower-dev's walks.

Rendered (``bench.corridor_world``): corridors with turns of 45 to 135 degrees
left and right, a straight one, and one where the walker stops and looks around;
filmed at 1 to 30 frames a second with hand shake and exposure changes. Places sit at
the start, at every corner and at the end (and, on the straight walk, along it); the
odometry (``app.vision.odometry``) gets the true visits (1 s either side of the time at
each place) and the walk's true step count (0.7 m a step), and proposes edges. Figures:

- turn angle error at the places where the corridor turns (target: within 15 degrees
  in at least 90 % of turns);
- turn direction right (left / right / straight on, as ``app.navigation.instructions``
  reads it: under 30 degrees is straight on) at every inner place, corners and
  straight ones (target: 95 %); "invented turns" counts places without a turn that
  were proposed as one;
- edge length relative error, with the scale from the step count (target: within 20 %);
- the share of frame pairs bridged by the rotation alone, lost, or swept (lost inside a
  turn; those turns are marked unsure, ``?``), and the odometry's own time a walk
  (frames fed, the track and the proposal; not the rendering).

The walker turns a right angle over ``--turn-m`` metres (1.6 at 1.2 m/s: 1.3 s, a little
quicker than the 1.5-3 s a person takes at a corner); the camera spans 65 degrees.

ie-tower-dev (``--real``): each walk's frames (1 a second, ``frame`` order) are fed as
a walk; the figures are the pairs' kinds and the total heading change, and the
proposed turn at the walk's midpoint, for the hallway walks (which go straight).

    python -m bench.odometry [--fps 1,2,5,10,30] [--quick] [--turn-m M] [--real | --real-only] [--real-limit N]
        [--dataset DIR]
"""

from __future__ import annotations

import argparse
import csv
import math
import statistics
import time
from pathlib import Path

import cv2

from app.navigation.instructions import AROUND_DEGREES, STRAIGHT_DEGREES
from app.vision import odometry
from bench.common import add_json_argument, write_json
from bench.corridor_world import Corridor, Place, Stop, Walk, render_frame

STEP_M = 0.7
# The walker's heading eases through a right angle over this many metres (at 1.2 m/s: 1.3 s).
TURN_M = Walk.turn_m
# ../shared beside the checkout (a worktree one level deeper sees it at ../../shared).
_ROOT = Path(__file__).resolve().parents[1]
DATASET = (
    next((p for p in (_ROOT.parent / "shared", _ROOT.parent.parent / "shared") if p.is_dir()), _ROOT.parent / "shared")
    / "datasets"
    / "ie-tower-dev"
)


def _polyline(turns: list[float], legs: list[float]) -> list[tuple[float, float]]:
    points, heading = [(0.0, 0.0)], 90.0
    for i, leg in enumerate(legs):
        x, y = points[-1]
        points.append((x + leg * math.cos(math.radians(heading)), y + leg * math.sin(math.radians(heading))))
        if i < len(turns):
            heading += turns[i]
    return points


def scenarios(quick: bool) -> list[dict]:
    """name, corridor, places (tag, arc metres), stops, true turn at each inner place."""
    out = []
    shapes = [
        ("left90-right90", [90, -90], [9, 8, 7]),
        ("right45-left135", [-45, 135], [8, 7, 8]),
        ("left45-left90", [45, 90], [7, 8, 6]),
        ("right135-left90", [-135, 90], [9, 6, 8]),
    ]
    if quick:
        shapes = shapes[:2]
    for seed, (name, turns, legs) in enumerate(shapes):
        corridor = Corridor(_polyline(turns, legs), seed=100 * seed + 11)
        places = [Place("start", 0.0)]
        places += [Place(f"corner{i}", float(corridor.cumulative[i + 1])) for i in range(len(turns))]
        places.append(Place("end", corridor.length))
        out.append(dict(name=name, corridor=corridor, places=places, stops=(), turns=list(turns), seed=seed))
    straight = Corridor([(0.0, 0.0), (0.0, 22.0)], seed=777)
    out.append(
        dict(
            name="straight",
            corridor=straight,
            places=[Place(f"p{i}", at) for i, at in enumerate((0.0, 6.0, 13.0, 22.0))],
            stops=(),
            turns=[0.0, 0.0],
            seed=50,
        )
    )
    look = Corridor([(0.0, 0.0), (0.0, 18.0)], seed=888)
    out.append(
        dict(
            name="stop-look-around",
            corridor=look,
            places=[Place("a", 0.0), Place("b", 9.0), Place("c", 18.0)],
            stops=(Stop(9.0, 6.0, 70.0),),
            turns=[0.0],
            seed=60,
        )
    )
    return out


def direction(angle: float | None) -> str:
    if angle is None:
        return "none"
    if abs(angle) < STRAIGHT_DEGREES:
        return "straight"
    if abs(angle) > AROUND_DEGREES:
        return "around"
    return "left" if angle > 0 else "right"


def run_rendered(
    fps: float,
    scenario: dict,
    size: tuple[int, int],
    config: odometry.OdometryConfig | None = None,
    turn_m: float = TURN_M,
) -> dict:
    config = config or odometry.OdometryConfig()
    walk = Walk(scenario["corridor"], turn_m=turn_m, stops=scenario["stops"], speed_jitter=0.1, seed=scenario["seed"])
    odometer = odometry.Odometer(config)
    seconds = 0.0  # the odometry's own time, not the rendering's
    frames = 0
    t = 0.0
    while t <= walk.duration_s + 1e-9:
        if odometer.wants(t):
            position, yaw, pitch, roll, height = walk.pose_at(t)
            gain = 1.0 + walk.exposure * math.sin(0.7 * t)
            frame = render_frame(walk.corridor, position, yaw, pitch, roll, height, size, gain=gain)
            started = time.perf_counter()
            odometer.feed(t, frame)
            seconds += time.perf_counter() - started
            frames += 1
        t = round(t + 1.0 / fps, 6)
    started = time.perf_counter()
    track = odometer.track()
    visits = [odometry.Visit(a, b) for a, b, _ in walk.segments(scenario["places"])]
    truth_m = [b.at_m - a.at_m for a, b in zip(scenario["places"], scenario["places"][1:])]
    steps = round(walk.corridor.length / STEP_M)
    proposal = odometry.propose(track, visits, config, steps=steps, step_length_m=STEP_M)
    seconds += time.perf_counter() - started
    kinds = [p.kind for p in track.pairs]
    unsure = [e.unsure for e in proposal.edges[1:]]
    return dict(
        frames=frames,
        seconds=seconds,
        unsure=unsure,
        swept=kinds.count("swept"),
        turns=[(e.turn_degrees, truth) for e, truth in zip(proposal.edges[1:], scenario["turns"])],
        lengths=[(e.steps * STEP_M, truth) for e, truth in zip(proposal.edges, truth_m)],
        bridged=kinds.count("rotation"),
        lost=kinds.count("lost"),
        pairs=len(kinds),
    )


def rendered(fps_list: list[float], quick: bool, turn_m: float = TURN_M) -> dict:
    size = (480, 360)
    turn_errors, direction_right, direction_total, invented, length_errors = [], 0, 0, 0, []
    bridged = lost = swept = pairs = 0
    by_fps: dict[float, list[float]] = {}
    unsure_turns = unsure_within = 0
    seconds = []
    print(
        f"{'walk':<20} {'fps':>4} {'frames':>6} {'turns (est/true, ? unsure)':<34} {'len err %':<24} "
        f"{'bridged':>7} {'lost':>4} {'swept':>5} {'odometry s':>10}"
    )
    for fps in fps_list:
        for scenario in scenarios(quick):
            r = run_rendered(fps, scenario, size, turn_m=turn_m)
            seconds.append(r["seconds"])
            for (estimate, truth), unsure in zip(r["turns"], r["unsure"]):
                truth_direction = direction(truth)
                right = direction(estimate) == truth_direction
                direction_right += right
                direction_total += 1
                if truth_direction == "straight" and not right:
                    invented += 1
                if abs(truth) >= STRAIGHT_DEGREES:
                    error = math.inf if estimate is None else abs(odometry.angle_difference(estimate, truth))
                    turn_errors.append(error)
                    by_fps.setdefault(fps, []).append(error)
                    unsure_turns += unsure
                    unsure_within += unsure and error <= 15.0
            errors = [abs(est - truth) / truth for est, truth in r["lengths"]]
            length_errors += errors
            bridged, lost, pairs = bridged + r["bridged"], lost + r["lost"], pairs + r["pairs"]
            swept += r["swept"]
            turns = " ".join(
                f"{'-' if e is None else round(e)}/{t:g}{'?' if u else ''}"
                for (e, t), u in zip(r["turns"], r["unsure"])
            )
            print(
                f"{scenario['name']:<20} {fps:>4g} {r['frames']:>6} {turns:<34} "
                f"{' '.join(f'{100 * e:.0f}' for e in errors):<24} {r['bridged']:>7} {r['lost']:>4} "
                f"{r['swept']:>5} {r['seconds']:>10.2f}",
                flush=True,
            )
    within = sum(e <= 15.0 for e in turn_errors)
    print()
    print(f"turn angle within 15 deg: {within}/{len(turn_errors)} = {100 * within / max(1, len(turn_errors)):.1f} %")
    print(f"  median error {statistics.median(turn_errors):.1f} deg, worst {max(turn_errors):.1f} deg")
    for fps, errors in by_fps.items():
        print(f"  at {fps:g} fps: {sum(e <= 15.0 for e in errors)}/{len(errors)}, worst {max(errors):.1f} deg")
    print(f"  turns marked unsure: {unsure_turns}, of which within 15 deg: {unsure_within}")
    print(
        f"turn direction right: {direction_right}/{direction_total} = {100 * direction_right / direction_total:.1f} %"
    )
    print(f"invented turns (a straight place proposed as a turn): {invented}")
    short = sum(e <= 0.2 for e in length_errors)
    print(
        f"edge length within 20 %: {short}/{len(length_errors)} = {100 * short / len(length_errors):.1f} %; "
        f"median error {100 * statistics.median(length_errors):.1f} %, worst {100 * max(length_errors):.1f} %"
    )
    print(f"pairs bridged by rotation: {bridged}/{pairs}, lost: {lost}/{pairs}, swept: {swept}/{pairs}")
    print(
        f"odometry time a walk: median {statistics.median(seconds):.2f} s, "
        f"total {sum(seconds):.1f} s over {len(seconds)} walks"
    )
    return {
        "turn_m": turn_m,
        "turns_within_15_deg": within,
        "turns": len(turn_errors),
        "turn_error_median_deg": statistics.median(turn_errors),
        "turns_within_15_deg_by_fps": {f"{fps:g}": sum(e <= 15.0 for e in errors) for fps, errors in by_fps.items()},
        "turns_unsure": unsure_turns,
        "turns_unsure_within_15_deg": unsure_within,
        "directions_right": direction_right,
        "directions": direction_total,
        "invented_turns": invented,
        "edges_within_20_pct": short,
        "edges": len(length_errors),
        "edge_error_median": statistics.median(length_errors),
        "pairs": pairs,
        "pairs_bridged": bridged,
        "pairs_lost": lost,
        "pairs_swept": swept,
        "odometry_s_median": statistics.median(seconds),
        "odometry_s_total": sum(seconds),
    }


def real(limit: int | None, dataset: Path) -> dict:
    manifest = dataset / "manifest.csv"
    if not manifest.exists():
        print(f"no {manifest}: skipping the real walks")
        return {}
    walks: dict[str, list[tuple[int, str, str]]] = {}
    with manifest.open() as handle:
        for row in csv.DictReader(handle):
            walks.setdefault(row["walk"], []).append((int(row["frame"]), row["path"], row["tag"]))
    names = sorted(walks, key=lambda n: (not n.count("hallway"), n))[: limit or None]
    print(
        f"\n{'walk':<42} {'frames':>6} {'pose':>4} {'rot':>4} {'lost':>4} {'swept':>5} {'heading change':>14} "
        f"{'mid turn':>8} {'odometry s':>10}"
    )
    summary = dict.fromkeys(odometry.MOTION_KINDS, 0)
    hallway_turns = []
    for name in names:
        rows = sorted(walks[name])
        odometer = odometry.Odometer()
        seconds = 0.0
        for frame, path, _ in rows:
            image = cv2.imread(str(dataset / path), cv2.IMREAD_GRAYSCALE)
            started = time.perf_counter()
            odometer.feed(float(frame), image)
            seconds += time.perf_counter() - started
        track = odometer.track()
        kinds = [p.kind for p in track.pairs]
        for kind in summary:
            summary[kind] += kinds.count(kind)
        start, end = float(rows[0][0]), float(rows[-1][0])
        third = (end - start) / 3
        visits = [odometry.Visit(start, start + 1), odometry.Visit(start + third, start + 2 * third)]
        visits.append(odometry.Visit(end - 1, end))
        proposal = odometry.propose(track, visits)
        mid = proposal.edges[1].turn_degrees
        change = track.headings_degrees[-1] - track.headings_degrees[0]
        if "hallway" in name:
            hallway_turns.append(mid)
        print(
            f"{name:<42} {len(rows):>6} {kinds.count('pose'):>4} {kinds.count('rotation'):>4} "
            f"{kinds.count('lost'):>4} {kinds.count('swept'):>5} {change:>14.0f} "
            f"{'-' if mid is None else f'{mid:.0f}':>8} {seconds:>10.2f}",
            flush=True,
        )
    total = sum(summary.values())
    print(f"pairs: {summary} of {total}")
    if hallway_turns:
        straight = sum(direction(t) == "straight" for t in hallway_turns)
        print(f"hallway walks proposed straight at their middle: {straight}/{len(hallway_turns)}")
    return {
        "pairs": summary,
        "hallway_walks": len(hallway_turns),
        "hallway_walks_straight": sum(direction(t) == "straight" for t in hallway_turns),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fps", default="1,2,5,10,30")
    parser.add_argument("--quick", action="store_true", help="two turning walks, not four")
    parser.add_argument(
        "--turn-m", type=float, default=TURN_M, help="metres a right-angle turn takes (1.2 m/s walking)"
    )
    parser.add_argument("--real", action="store_true", help="also run ie-tower-dev's walks")
    parser.add_argument("--real-only", action="store_true")
    parser.add_argument("--real-limit", type=int, default=None)
    parser.add_argument("--dataset", type=Path, default=DATASET)
    add_json_argument(parser)
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)
    figures: dict = {}
    if not args.real_only:
        figures["rendered"] = rendered([float(f) for f in args.fps.split(",")], args.quick, args.turn_m)
    if args.real or args.real_only:
        figures["real"] = real(args.real_limit, args.dataset)
    write_json(args.json, "odometry", figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
