"""Buildings: create, list, describe (counts and index state), delete."""

from __future__ import annotations

import unicodedata
from dataclasses import dataclass
from typing import Any

from sqlalchemy import delete, func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.db import rowcount
from app.errors import Conflict, InvalidInput, NotFound
from app.models import Building, Image, Node
from app.services.names import control_character
from app.services.serving import IndexRegistry
from app.vision import confidence, localizer
from app.vision.calibration import UNRECORDED_CALIBRATION_SAMPLING, CalibrationSampling

__all__ = [
    "BuildingInfo",
    "clean_name",
    "create_building",
    "get_building",
    "hold_building",
    "find_building",
    "list_buildings",
    "describe",
    "delete_building",
    "index_state",
    "retrain_advice",
    "confidence_state",
    "RETRAIN_CHANGED_SHARE",
    "RETRAIN_DISTANCE_RATIO",
    "MIN_ADVICE_DESCRIPTORS",
    "CALIBRATED_LOCALIZER_FIELDS",
]

# A full retraining is advised when, since the last one, added plus removed images
# exceed this share of the images it was trained on (the vocabulary, tree and
# confidence model then describe a map that is mostly another one) ...
RETRAIN_CHANGED_SHARE = 0.5
# ... or when the added descriptors sit this much farther from their words than the
# training descriptors did (a vocabulary that does not fit the new views). Held-out
# views of the same building measure about 1.0 (experiments/incremental.py).
RETRAIN_DISTANCE_RATIO = 1.10
# Below this many added descriptors the mean distance is too noisy to judge the fit.
MIN_ADVICE_DESCRIPTORS = 2000
# Localizer choices that are code defaults, not settings, and change the evidence the
# confidence model was fitted on: an index trained with other values answers with a
# calibration that no longer matches (a full training refits it).
CALIBRATED_LOCALIZER_FIELDS = (
    "graph_winner",
    "inlier_power",
    "neighbour_support",
    "graph_min_share",
    "expansion",
    "expansion_top",
    "expansion_extra",
    "early_exit_top",
    "early_exit_inliers",
)


@dataclass
class BuildingInfo:
    building: Building
    image_count: int
    node_count: int
    index: dict[str, Any]


_INVISIBLE = dict.fromkeys(map(ord, "\u200b\u2060\ufeff"))


def clean_name(name: str) -> str:
    """A building name as stored and looked up: NFC, without zero-width spaces, word
    joiners or byte-order marks, and without spaces or invisible format characters at
    either end. So a name typed on macOS (decomposed accents) or pasted with a stray
    zero-width space finds the same building. Joiners inside a name stay: some scripts
    are written with them. ``InvalidInput`` when nothing is left or a control character
    is in it."""
    cleaned = unicodedata.normalize("NFC", name).translate(_INVISIBLE)
    while cleaned and (cleaned[0].isspace() or unicodedata.category(cleaned[0]) == "Cf"):
        cleaned = cleaned[1:]
    while cleaned and (cleaned[-1].isspace() or unicodedata.category(cleaned[-1]) == "Cf"):
        cleaned = cleaned[:-1]
    if not cleaned:
        raise InvalidInput("building name must not be empty")
    control = control_character(cleaned)
    if control is not None:
        raise InvalidInput(f"building name {name!r} contains the control character {control}")
    return cleaned


def create_building(session: Session, name: str) -> Building:
    name = clean_name(name)
    if session.scalar(select(Building.id).where(Building.name == name)) is not None:
        raise Conflict(f"a building named {name!r} already exists")
    building = Building(name=name)
    session.add(building)
    try:
        session.flush()
    except IntegrityError as exc:  # a concurrent create with the same name
        raise Conflict(f"a building named {name!r} already exists") from exc
    return building


def get_building(session: Session, building_id: int) -> Building:
    building = session.get(Building, building_id)
    if building is None:
        raise NotFound(f"building {building_id} does not exist")
    return building


def hold_building(session: Session, building_id: int, **values: Any) -> None:
    """Write ``values`` to the building's row, first in a transaction that must run one at
    a time per building: the write takes SQLite's write lock (PostgreSQL's row lock) until
    the commit, so what the transaction reads next is what the one before it left.
    ``NotFound`` when the building is gone."""
    held = rowcount(session, update(Building).where(Building.id == building_id).values(**values))
    if held != 1:
        raise NotFound(f"building {building_id} does not exist")


def find_building(session: Session, name: str) -> Building | None:
    try:
        name = clean_name(name)
    except InvalidInput:
        return None  # no building is stored under such a name
    return session.scalar(select(Building).where(Building.name == name))


def list_buildings(session: Session) -> list[Building]:
    return list(session.scalars(select(Building).order_by(Building.id)))


def retrain_advice(config: dict[str, Any]) -> tuple[bool, str | None, dict[str, Any]]:
    """(retrain advisable, why, the numbers behind it) from an index's config.

    Any index: a full training is advised when the localizer it was calibrated with
    differs from today's defaults in ``CALIBRATED_LOCALIZER_FIELDS``, or its
    self-calibration sampling from ``CalibrationSampling()`` (an index from
    an older release). Otherwise a full training has nothing to advise (its numbers
    are its own baseline). After incremental updates: the share of images added or
    removed since the last full training against ``RETRAIN_CHANGED_SHARE``, and the ratio of the added
    descriptors' mean quantization distance to the training descriptors' against
    ``RETRAIN_DISTANCE_RATIO`` (judged from ``MIN_ADVICE_DESCRIPTORS`` added ones).
    """
    update = config.get("update") or {}
    train_distance = (config.get("quantization") or {}).get("train_mean_distance")
    numbers: dict[str, Any] = {"mode": config.get("mode", "full"), "train_mean_distance": train_distance}
    reasons = _localizer_reasons(config.get("localizer"), numbers)
    reasons += _sampling_reasons(config, numbers)
    if update.get("mode") == "incremental":
        reasons += _update_reasons(update, train_distance, numbers)
    if not reasons:
        return False, None, numbers
    return True, "; ".join(reasons) + '; a full training (mode "full") is advisable', numbers


def _changed_fields(recorded: dict[str, Any], current: dict[str, Any], keys: Any) -> dict[str, list[Any]]:
    """``{key: [recorded value, current value]}`` for the ``keys`` whose values differ."""
    return {k: [recorded.get(k), current[k]] for k in keys if recorded.get(k) != current[k]}


def _fitted_otherwise(what: str, changes: dict[str, list[Any]]) -> list[str]:
    """The reason, if any, that the confidence model was fitted ``what`` (its ``changes``)."""
    if not changes:
        return []
    return [
        f"the confidence model was fitted {what} ("
        + ", ".join(f"{k} {old!r} -> {new!r}" for k, (old, new) in changes.items())
        + ")"
    ]


def _localizer_reasons(recorded: Any, numbers: dict[str, Any]) -> list[str]:
    """Why the index's calibration no longer matches today's localizer (``numbers``
    gains ``localizer_changes`` when the index recorded its localizer)."""
    if not isinstance(recorded, dict):
        return []
    changes = _changed_fields(recorded, localizer.PRESETS["default"].to_dict(), CALIBRATED_LOCALIZER_FIELDS)
    numbers["localizer_changes"] = changes
    return _fitted_otherwise("with an older localizer", changes)


def _sampling_reasons(config: dict[str, Any], numbers: dict[str, Any]) -> list[str]:
    """Why the index's confidence model was fitted on other self-calibration samples than
    today's (``numbers`` gains ``calibration_sampling_changes``). An index that recorded its
    localizer but not its sampling predates the record and used
    ``UNRECORDED_CALIBRATION_SAMPLING``."""
    recorded = config.get("calibration_sampling")
    if not isinstance(recorded, dict):
        if not isinstance(config.get("localizer"), dict):
            return []
        recorded = UNRECORDED_CALIBRATION_SAMPLING.to_dict()
    current = CalibrationSampling().to_dict()
    changes = _changed_fields(recorded, current, current)
    numbers["calibration_sampling_changes"] = changes
    return _fitted_otherwise("on other self-calibration samples", changes)


def _update_reasons(update: dict[str, Any], train_distance: float | None, numbers: dict[str, Any]) -> list[str]:
    """Why the incremental updates since the last full training call for a new one
    (``numbers`` gains the figures behind it)."""
    at_full = int(update.get("images_at_full") or 0)
    changed = int(update.get("added_since_full", 0)) + int(update.get("removed_since_full", 0))
    share = changed / at_full if at_full else None
    added_descriptors = int(update.get("added_descriptors_since_full", 0))
    added_distance = update.get("added_mean_distance_since_full")
    ratio = (
        added_distance / train_distance
        if added_distance is not None and train_distance and added_descriptors >= MIN_ADVICE_DESCRIPTORS
        else None
    )
    numbers.update(
        full_index_id=update.get("full_index_id"),
        images_at_full=at_full,
        added_since_full=update.get("added_since_full", 0),
        removed_since_full=update.get("removed_since_full", 0),
        changed_share=None if share is None else round(share, 4),
        added_descriptors_since_full=added_descriptors,
        added_mean_distance=added_distance,
        distance_ratio=None if ratio is None else round(ratio, 4),
    )
    reasons = []
    if share is not None and share > RETRAIN_CHANGED_SHARE:
        reasons.append(
            f"{changed} images were added or removed since the last full training, "
            f"{share:.0%} of its {at_full} (over {RETRAIN_CHANGED_SHARE:.0%})"
        )
    if ratio is not None and ratio > RETRAIN_DISTANCE_RATIO:
        reasons.append(
            f"the added descriptors fit the vocabulary poorly: mean quantization distance "
            f"{added_distance:.4f} against {train_distance:.4f} for the training descriptors "
            f"(x{ratio:.2f}, over x{RETRAIN_DISTANCE_RATIO:.2f})"
        )
    return reasons


def confidence_state(calibration: dict[str, Any] | None) -> dict[str, Any]:
    """Whether the confidence of a photo checked by the homography test (the default
    tests) comes from a model fitted on this map (``self_calibrate``), and
    when it does not, why and what to do: ``{"fitted", "answered", "right", "note"}``,
    the counts of the verified self-calibration answers (None for an index from before
    they were recorded)."""
    calibration = calibration or {}
    answered = (calibration.get("answered") or {}).get("verified")
    right = (calibration.get("right") or {}).get("verified")
    if "verified" in calibration:
        return {"fitted": True, "answered": answered, "right": right, "note": None}
    if answered is None:
        why = "this index records no self-calibration answers (an older release made it); train it again"
    elif answered < confidence.MIN_FIT_SAMPLES:
        why = (
            f"its self-calibration had {answered} verified answers and a fit needs {confidence.MIN_FIT_SAMPLES}; "
            "map more images and train again"
        )
    elif right == 0:
        why = (
            f"none of its {answered} verified self-calibration answers was right, as on a map with one image of "
            "each place (the image asked is hidden, and its place with it); map more images of each place "
            "(the coverage report lists the places with too few) and train again"
        )
    elif right == answered:
        why = (
            f"all {answered} of its verified self-calibration answers were right, so nothing told a right "
            "answer from a wrong one; map more images and train again"
        )
    else:
        why = f"its self-calibration fitted no model on {answered} verified answers, {right} of them right"
    return {
        "fitted": False,
        "answered": answered,
        "right": right,
        "note": f"confidences come from a built-in model, not from this map: {why}",
    }


def index_state(building: Building, registry: IndexRegistry, present_ids: set[int] | None = None) -> dict[str, Any]:
    """``{"state": "none"|"ready"|"unavailable", "version", "trained_at", ...}``.

    ``present_ids``: the building's stored image ids, to report serving images that
    were deleted since (omitted: not checked).
    """
    state: dict[str, Any] = {
        "state": "none",
        "version": None,
        "trained_at": None,
        "vocabulary_size": None,
        "n_images": None,
        "reason": None,
        "mode": None,
        "retrain_advisable": None,
        "advice": None,
        "advice_numbers": None,
        "confidence": None,
    }
    serving, reason = registry.peek(building.id)
    if serving is not None:
        advisable, advice, numbers = retrain_advice(serving.map_index.config)
        state.update(
            state="ready",
            version=serving.version,
            trained_at=serving.trained_at,
            vocabulary_size=int(serving.map_index.quantizer.size),
            n_images=serving.map_index.size,
            mode=numbers["mode"],
            retrain_advisable=advisable,
            advice=advice,
            advice_numbers=numbers,
            confidence=confidence_state(serving.map_index.calibration),
        )
        notes = []
        if building.serving_index_id not in (None, serving.index_id):
            notes.append(
                f"a newer index (id {building.serving_index_id}) was stored by another process; "
                "it serves from the next localize request (WAYFINDER_INDEX_POLL_S)"
            )
        if serving.dropped_images:
            notes.append(
                f"{len(serving.dropped_images)} images of stored index {serving.index_id} were deleted "
                "before it was loaded and are left out in memory; an incremental training stores that"
            )
        if present_ids is not None:
            deleted = [i for i in serving.map_index.image_ids.tolist() if int(i) not in present_ids]
            if deleted:
                notes.append(
                    f"{len(deleted)} images of the serving index were deleted (e.g. {deleted[0]}); it "
                    'still matches them until an incremental training (mode "incremental") drops them'
                )
        state["reason"] = "; ".join(notes) or None
    elif reason is not None:
        state.update(state="unavailable", reason=reason)
    elif building.serving_index_id is not None:
        # Not in this process's memory (never used yet, or evicted): it loads on first use.
        state.update(
            state="ready",
            reason=f"stored index {building.serving_index_id} is not in memory in this "
            "process; it loads on the next localize request",
        )
    return state


def describe(session: Session, building: Building, registry: IndexRegistry) -> BuildingInfo:
    image_count = session.scalar(select(func.count(Image.id)).where(Image.building_id == building.id)) or 0
    node_count = session.scalar(select(func.count(Node.id)).where(Node.building_id == building.id)) or 0
    present = set(session.scalars(select(Image.id).where(Image.building_id == building.id)))
    return BuildingInfo(building, int(image_count), int(node_count), index_state(building, registry, present))


def delete_building(session: Session, building_id: int) -> None:
    """Delete the building and everything in it. Images go first: their node link is RESTRICT.

    Allowed while it trains: the job's row goes with the building, and the job stops when
    it finds the building gone. Statements rather than the ORM's delete, so that of two
    deletes at once the second is a ``NotFound``, not a stale-row error (a 500)."""
    get_building(session, building_id)
    session.execute(update(Building).where(Building.id == building_id).values(serving_index_id=None))
    session.execute(delete(Image).where(Image.building_id == building_id))
    if rowcount(session, delete(Building).where(Building.id == building_id)) == 0:
        raise NotFound(f"building {building_id} does not exist")
