"""The propose step of a ``learn=propose`` walk: its key frames become a proposal to confirm.

Every key frame is localized against the serving index; consecutive key frames with the
same answer form segments. The walk's odometry gives the proposal its ``path``, the
``proposed_edges`` between the places it passed and a ``proposed_layout`` (x/y) for places
without coordinates. The proposal is kept with its key frames (``walk_keyframes``) until
``walk_confirm.confirm_walk`` stores what the mapper confirms or the walk is deleted.
``proposal_lines`` and ``proposal_graph`` show a proposal to people.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from sqlalchemy import delete

from app.config import Settings
from app.db import session_scope
from app.errors import NotFound
from app.models import Walk, WalkKeyframe, WalkUpload
from app.navigation.graph import BuildingGraph
from app.navigation.instructions import AROUND_DEGREES, STRAIGHT_DEGREES
from app.services.jobs import JobContext, Progress
from app.services.localization import answer, describe, load_graph, parse_tests
from app.services.serving import ServingIndex
from app.services.walks import OdometryOptions
from app.vision import odometry

if TYPE_CHECKING:  # the job calls this module; its types only annotate here
    from app.services.walk_job import Follow, Kept, Selection

__all__ = ["propose", "proposal_lines", "proposal_graph"]


def propose(
    context: JobContext,
    walk_id: int,
    building_id: int,
    selection: Selection,
    summary: dict[str, Any],
    progress: Progress,
    follow: Follow,
    options: OdometryOptions,
) -> dict[str, Any]:
    """Localize the key frames, group them into segments and keep the proposal with its key frames."""
    settings = context.settings
    serving = context.registry.get(building_id)
    with context.session_factory() as session:
        place_graph = load_graph(session, building_id)
    answers = _localize(settings, serving, place_graph, selection, progress)
    proposal_segments = _segments(selection, answers)
    proposal = {
        **summary,
        "index_version": serving.version,
        "segments": proposal_segments,
        "matched": [s["index"] for s in proposal_segments if s["matched"]],
        "unmatched": [s["index"] for s in proposal_segments if not s["matched"]],
        **_walked(follow, options, place_graph, proposal_segments, selection.kept),
    }
    progress(0.97, "saving the proposal")
    _store_proposal(context, walk_id, selection, proposal)
    return proposal


def _localize(
    settings: Settings, serving: ServingIndex, place_graph: BuildingGraph, selection: Selection, progress: Progress
) -> list[tuple[str | None, str | None, str, float]]:
    """Each key frame's answer: (tag, place name) when localized, else None twice; status; confidence."""
    chosen = parse_tests(None, 1)
    answers: list[tuple[str | None, str | None, str, float]] = []
    for i, kept in enumerate(selection.kept):
        views = describe(serving, settings, [(kept.filename, kept.data)])
        body = answer(serving, place_graph, settings, views, chosen)
        # Only a "localized" answer names a known place; uncertain and not_found are "nothing known".
        localized = body["status"] == "localized"
        answers.append(
            (
                body["tag"] if localized else None,
                body["name"] if localized else None,
                body["status"],
                float(body["confidence"]),
            )
        )
        progress(0.7 + 0.25 * (i + 1) / len(selection.kept), f"localizing key frame {i + 1}/{len(selection.kept)}")
    return answers


def _segments(selection: Selection, answers: list[tuple[str | None, str | None, str, float]]) -> list[dict[str, Any]]:
    """Consecutive key frames with the same answer as segments; labels each key frame with its segment."""
    proposal_segments: list[dict[str, Any]] = []
    for position, (kept, (label, place_name, status, confidence)) in enumerate(
        zip(selection.kept, answers, strict=True)
    ):
        if not proposal_segments or proposal_segments[-1]["tag"] != label:
            proposal_segments.append(
                {
                    "index": len(proposal_segments),
                    "matched": label is not None,
                    "tag": label,
                    "name": place_name,
                    "keyframes": [],
                    "confidences": [],
                    "statuses": {},
                    "start_s": kept.timestamp_s,
                }
            )
        segment = proposal_segments[-1]
        segment["keyframes"].append(position)
        segment["confidences"].append(confidence)
        segment["statuses"][status] = segment["statuses"].get(status, 0) + 1
        kept.label = segment["index"]
    for i, segment in enumerate(proposal_segments):
        following = proposal_segments[i + 1]["start_s"] if i + 1 < len(proposal_segments) else None
        segment["end_s"] = following if following is not None else round(selection.last_timestamp_s, 3)
        confidences = segment.pop("confidences")
        segment["frames"] = len(segment["keyframes"])
        segment["confidence"] = round(sum(confidences) / len(confidences), 4)
    return proposal_segments


def _store_proposal(context: JobContext, walk_id: int, selection: Selection, proposal: dict[str, Any]) -> None:
    """The proposal on the walk and its key frames in ``walk_keyframes``; the upload goes."""
    with session_scope(context.session_factory) as session:
        walk = session.get(Walk, walk_id)
        if walk is None:
            raise NotFound(f"walk {walk_id} was deleted while it was processed")
        for position, kept in enumerate(selection.kept):
            session.add(
                WalkKeyframe(
                    walk_id=walk_id,
                    position=position,
                    frame=kept.frame,
                    timestamp_s=kept.timestamp_s,
                    segment=int(kept.label or 0),
                    filename=kept.filename[:300],
                    content=kept.data,
                )
            )
        walk.state, walk.proposal, walk.error = "proposed", proposal, None
        session.execute(delete(WalkUpload).where(WalkUpload.walk_id == walk_id))


def _walked(
    follow: Follow,
    options: OdometryOptions,
    place_graph: BuildingGraph,
    segments: list[dict[str, Any]],
    kept: list[Kept],
) -> dict[str, Any]:
    """The proposal's ``path``, ``proposed_edges`` and ``proposed_layout`` (see ``confirm_walk``).

    Edges join consecutive matched segments naming different places (an unmatched stretch
    between them is walked as part of the edge); a pair of places met twice keeps its first
    edge. The layout is the path's frame moved onto the places that have coordinates
    (``odometry.fit_layout``), for every segment whose place has none.
    """
    if follow.odometer is None:
        return {"path": {"error": follow.stopped}, "proposed_edges": [], "proposed_layout": []}
    config = follow.odometer.config
    track = follow.odometer.track()
    visits = [odometry.Visit(s["start_s"], s["end_s"]) for s in segments]
    walked = odometry.propose(track, visits, config, options.steps, options.step_length_m)
    anchors = np.array([[p.x, p.y] for p in walked.places], np.float64).reshape(-1, 2)
    known = {
        i: xy
        for i, s in enumerate(segments)
        if s["tag"] in place_graph and (xy := place_graph.place(s["tag"]).position) is not None
    }
    frame = odometry.fit_layout(anchors, known)
    laid = frame.apply(anchors)
    return {
        "path": _path(track, walked, frame, laid, segments, kept),
        "proposed_edges": _proposed_edges(track, visits, config, options, segments),
        "proposed_layout": _layout(segments, laid, known),
    }


def _path(
    track: odometry.Track,
    walked: odometry.Proposal,
    frame: odometry.Similarity,
    laid: np.ndarray,
    segments: list[dict[str, Any]],
    kept: list[Kept],
) -> dict[str, Any]:
    """The proposal's ``path``: the walk's scale and steps, and where each key frame and segment lies."""
    positions, headings = odometry.locate(track, [k.timestamp_s for k in kept])
    keyframe_xy = frame.apply(positions * walked.metres_per_moving_s)

    def heading(value: float) -> float:
        return round((value + frame.rotation_degrees) % 360.0, 1)

    kinds = [p.kind for p in track.pairs]
    return {
        "scale": walked.scale,
        "total_steps": walked.total_steps,
        "step_length_m": walked.metres_per_step,
        "moving_s": walked.moving_s,
        "frames": len(track),
        "pairs": {kind: kinds.count(kind) for kind in odometry.MOTION_KINDS},
        "unsure": [list(span) for span in walked.unsure_spans],
        "bridged": [list(span) for span in walked.bridged_spans],
        "keyframes": [
            {
                "position": position,
                "time_s": k.timestamp_s,
                "x": round(float(xy[0]), 2),
                "y": round(float(xy[1]), 2),
                "heading": heading(float(h)),
            }
            for position, (k, xy, h) in enumerate(zip(kept, keyframe_xy, headings))
        ],
        "segments": [
            {
                "index": s["index"],
                "tag": s["tag"],
                "time_s": fix.time_s,
                "x": round(float(xy[0]), 2),
                "y": round(float(xy[1]), 2),
                "heading": heading(fix.heading_degrees),
                "steps_at": round(fix.steps_at, 1),
            }
            for s, fix, xy in zip(segments, walked.places, laid)
        ],
    }


def _proposed_edges(
    track: odometry.Track,
    visits: list[odometry.Visit],
    config: odometry.OdometryConfig,
    options: OdometryOptions,
    segments: list[dict[str, Any]],
) -> list[dict[str, Any]]:
    """An edge between each two consecutive matched segments of different places, once per pair."""
    matched = [i for i, s in enumerate(segments) if s["matched"]]
    places = odometry.propose(track, [visits[i] for i in matched], config, options.steps, options.step_length_m)
    edges: list[dict[str, Any]] = []
    joined: set[frozenset[str]] = set()
    for edge in places.edges:
        a, b = segments[matched[edge.source]], segments[matched[edge.target]]
        pair = frozenset((a["tag"], b["tag"]))
        if len(pair) < 2 or pair in joined:
            continue
        joined.add(pair)
        edges.append(
            {
                "from": a["tag"],
                "to": b["tag"],
                "from_segment": a["index"],
                "to_segment": b["index"],
                "steps": edge.steps,
                "distance_m": edge.distance_m,
                "turn": edge.turn_degrees,
                "unsure": edge.unsure,
            }
        )
    return edges


def _layout(segments: list[dict[str, Any]], laid: np.ndarray, known: dict[int, Any]) -> list[dict[str, Any]]:
    """x/y for the segments whose place has none: a place's first segment, and every unmatched one."""
    layout, placed = [], set()
    for i, (segment, xy) in enumerate(zip(segments, laid)):
        if i in known or (segment["tag"] is not None and segment["tag"] in placed):
            continue
        if segment["tag"] is not None:
            placed.add(segment["tag"])
        layout.append(
            {
                "segment": segment["index"],
                "tag": segment["tag"],
                "x": round(float(xy[0]), 2),
                "y": round(float(xy[1]), 2),
            }
        )
    return layout


def _turn_words(turn: float | None) -> str:
    if turn is None:
        return "no turn known"
    if abs(turn) < STRAIGHT_DEGREES:
        return f"straight on ({turn:+.0f} deg)"
    if abs(turn) > AROUND_DEGREES:
        return f"turn around ({turn:+.0f} deg)"
    return f"turn {'left' if turn > 0 else 'right'} {abs(turn):.0f} deg"


def proposal_lines(proposal: dict[str, Any]) -> list[str]:
    """A proposal for people: its segments, proposed edges (with turns) and coordinates."""
    lines = []
    path = proposal.get("path") or {}
    where = {s["index"]: s for s in path.get("segments", [])}
    for segment in proposal.get("segments", []):
        place = where.get(segment["index"], {})
        at = f" at ({place['x']:.1f}, {place['y']:.1f}) m" if place else ""
        name = segment["tag"] if segment["matched"] else "unmatched (a new place?)"
        lines.append(
            f"segment {segment['index']}: {name}, {segment['start_s']:.1f}-{segment['end_s']:.1f} s, "
            f"{segment['frames']} key frames{at}"
        )
    if path.get("error"):
        lines.append(f"no path: {path['error']}")
    for edge in proposal.get("proposed_edges", []):
        unsure = " (unsure)" if edge["unsure"] else ""
        lines.append(f"edge {edge['from']} -> {edge['to']}: {edge['steps']} steps, {_turn_words(edge['turn'])}{unsure}")
    for point in proposal.get("proposed_layout", []):
        lines.append(
            f"layout: segment {point['segment']} ({point['tag'] or 'unmatched'}) at x={point['x']}, y={point['y']}"
        )
    if path.get("unsure"):
        lines.append("unsure (frames lost): " + ", ".join(f"{a:.1f}-{b:.1f} s" for a, b in path["unsure"]))
    return lines


def proposal_graph(proposal: dict[str, Any]) -> dict[str, Any]:
    """The proposal as a graph document to review: ``nodes`` (matched places and, as
    ``segment-<i>``, the unmatched segments) with the proposed x/y, and ``edges``."""
    layout = {p["segment"]: p for p in proposal.get("proposed_layout", [])}
    nodes, seen = [], set()
    for segment in proposal.get("segments", []):
        tag = segment["tag"] if segment["matched"] else f"segment-{segment['index']}"
        if tag in seen:
            continue
        seen.add(tag)
        point = layout.get(segment["index"])
        nodes.append(
            {
                "tag": tag,
                "name": segment["name"] or f"unmatched segment {segment['index']}",
                "x": point["x"] if point else None,
                "y": point["y"] if point else None,
            }
        )
    edges = [{"from": e["from"], "to": e["to"], "steps": e["steps"]} for e in proposal.get("proposed_edges", [])]
    return {"nodes": nodes, "edges": edges}
