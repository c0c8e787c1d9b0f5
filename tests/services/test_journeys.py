"""The journeys use cases without HTTP: the photo's likelihood, the version check, expiry."""

from __future__ import annotations

from datetime import timedelta

import numpy as np
import pytest
from sqlalchemy import event, func, select, update

from app.db import session_scope
from app.errors import Conflict, InvalidInput, NotFound
from app.models import Journey, utcnow
from app.navigation import journey as belief_filter
from app.navigation.graph import BuildingGraph
from app.navigation.journey import PlaceSpace
from app.services import graph, journeys
from app.services.buildings import create_building, get_building
from app.services.jobs import JobContext, JobRunner, periodic_sweeps
from app.services.localization import GraphCache
from app.services.serving import IndexRegistry


def _space(n: int = 6) -> PlaceSpace:
    nodes = [{"tag": f"p{i}", "name": f"P{i}", "floor": 0} for i in range(n)]
    edges = [{"from": f"p{i}", "to": f"p{i + 1}", "steps": 10} for i in range(n - 1)]
    return PlaceSpace(BuildingGraph.from_spec(nodes, edges))


@pytest.mark.parametrize("confidence", [0.3, 0.62, 0.9, 0.99])
def test_from_an_even_belief_a_photo_gives_its_place_the_photos_confidence(confidence):
    space = _space()
    even = np.append(np.full(len(space.tags), 1.0 / len(space.tags)), 0.0)
    answer = {
        "status": "uncertain",
        "tag": "p2",
        "confidence": confidence,
        "candidates": [{"tag": "p2", "score": 0.6}, {"tag": "p3", "score": 0.3}, {"tag": "p5", "score": 0.1}],
        "photo": {"problems": []},
    }
    posterior = belief_filter.observe(even, journeys.photo_likelihood(space, answer))
    assert posterior[space.state("p2")] == pytest.approx(confidence, abs=1e-12)
    # The other places share the rest alike: the ranked candidates add nothing (docs/decisions/0039).
    assert posterior[space.state("p3")] == pytest.approx(posterior[space.state("p0")], abs=1e-12)


def test_the_graph_tests_vote_in_the_answer_reaches_the_likelihood():
    space = _space()
    answer = {
        "status": "not_found",
        "tag": None,
        "confidence": 0.05,
        "candidates": [],
        "photo": {"problems": []},
        "tests": {"graph": {"kept_tags": ["p4"], "rejected_tags": ["p0", "p1", "elsewhere"]}},
    }
    config = belief_filter.DEFAULT_CONFIG
    likelihood = journeys.photo_likelihood(space, answer)
    assert likelihood[space.state("p4")] == config.vote_kept_ratio
    assert likelihood[space.state("p0")] == likelihood[space.state("p1")] == config.vote_rejected_ratio
    assert likelihood[space.state("p2")] == 1.0
    # A vote the graph test skipped (no verified image) says nothing.
    answer["tests"] = {"graph": {"skipped": "no verified image to vote"}}
    assert np.all(journeys.photo_likelihood(space, answer)[: space.unmapped] == 1.0)


def test_a_certain_photo_never_rules_the_other_places_out_and_a_bad_photo_says_nothing():
    space = _space()
    answer = {"status": "localized", "tag": "p1", "confidence": 1.0, "candidates": [], "photo": {"problems": []}}
    assert np.all(journeys.photo_likelihood(space, answer) > 0)
    assert journeys.photo_likelihood(space, {"tag": None, "photo": {"problems": ["dark"]}}) is None
    nowhere = journeys.photo_likelihood(space, {"status": "not_found", "tag": None, "photo": {"problems": []}})
    assert nowhere[space.unmapped] == belief_filter.DEFAULT_CONFIG.not_found_ratio
    assert np.all(nowhere[: space.unmapped] == 1)


@pytest.fixture
def building(database):
    settings, factory = database
    with session_scope(factory) as session:
        building_id = create_building(session, "Journey Hall").id
        graph.replace_graph(
            session,
            building_id,
            [graph.NodeSpec("a", "A", 0), graph.NodeSpec("b", "B", 0), graph.NodeSpec("c", "C", 1)],
            [graph.EdgeSpec("a", "b", 10), graph.EdgeSpec("b", "c", 4, "elevator")],
        )
    return settings, factory, building_id


def test_an_observation_made_on_a_version_already_replaced_is_a_conflict(building):
    settings, factory, building_id = building
    graphs, registry = GraphCache(), IndexRegistry()
    with session_scope(factory) as session:
        journey_id = journeys.create_journey(session, settings, graphs, building_id, start="a")["id"]
    # Another observation commits just after this one read the journey.
    with pytest.raises(Conflict, match="another observation"):
        with session_scope(factory) as session:
            event.listen(session, "loaded_as_persistent", lambda _, row: _bump(factory, row))
            journeys.observe_journey(
                session, settings, registry, graphs, building_id, journey_id, journeys.Observation(steps=10)
            )
    with session_scope(factory) as session:
        row = session.get(Journey, journey_id)
        assert (row.version, row.observations, row.belief) == (1, 0, {"a": 1.0})
        body = journeys.observe_journey(
            session, settings, registry, graphs, building_id, journey_id, journeys.Observation(steps=10)
        )
    assert body["tag"] == "b"
    with session_scope(factory) as session:
        assert session.get(Journey, journey_id).version == 2


def _bump(factory, row: object) -> None:
    """Another transaction moves the journey's version on."""
    if isinstance(row, Journey):
        with session_scope(factory) as other:
            other.execute(update(Journey).where(Journey.id == row.id).values(version=Journey.version + 1))


def test_expired_journeys_are_not_found_and_the_runners_sweep_deletes_them(building):
    settings, factory, building_id = building
    graphs = GraphCache()
    with session_scope(factory) as session:
        old = journeys.create_journey(session, settings, graphs, building_id)["id"]
        kept = journeys.create_journey(session, settings, graphs, building_id)["id"]
        session.execute(update(Journey).where(Journey.id == old).values(expires_at=utcnow() - timedelta(seconds=1)))
    with session_scope(factory) as session:
        with pytest.raises(NotFound):
            journeys.journey_state(session, building_id, old)
        assert journeys.journey_state(session, building_id, kept)["state"] == "active"
    runner = JobRunner(factory, JobContext(factory, settings, IndexRegistry()), {}, sweeps=periodic_sweeps())
    assert runner.sweep() == 1
    assert runner.sweep() == 0  # not again before sweep_s
    with session_scope(factory) as session:
        assert session.scalar(select(func.count()).select_from(Journey)) == 1


def test_a_floor_change_past_the_buildings_floors_and_an_empty_observation_are_refused(building):
    settings, factory, building_id = building
    graphs, registry = GraphCache(), IndexRegistry()
    with session_scope(factory) as session:
        journey_id = journeys.create_journey(session, settings, graphs, building_id, start="b")["id"]
    for observation, field in [
        (journeys.Observation(floor_change=2), "floor_change"),
        (journeys.Observation(floor=3), "floor"),
        (journeys.Observation(), "at least one"),
    ]:
        with pytest.raises(InvalidInput, match=field):
            with session_scope(factory) as session:
                journeys.observe_journey(session, settings, registry, graphs, building_id, journey_id, observation)
    with session_scope(factory) as session:
        body = journeys.observe_journey(
            session, settings, registry, graphs, building_id, journey_id, journeys.Observation(floor_change=1)
        )
    assert (body["tag"], body["floor"], body["status"]) == ("c", 1, "localized")


def test_the_maps_probe_confusions_are_learned_once_per_space_and_map(building):
    settings, factory, building_id = building
    graphs, config = GraphCache(), belief_filter.DEFAULT_CONFIG
    with session_scope(factory) as session:
        space = graphs.space(session, get_building(session, building_id))
    confusions = {"a": {"c": 1}}
    learned = graphs.look_alikes(building_id, space, confusions, config)
    assert learned is not None and list(learned[space.state("a")]) == [space.state("c")]
    # Kept while the space and the map's confusions are the same objects; none without them.
    assert graphs.look_alikes(building_id, space, confusions, config) is learned
    assert graphs.look_alikes(building_id, space, {"a": {"c": 1}}, config) is not learned
    assert graphs.look_alikes(building_id, space, None, config) is None
    assert graphs.look_alikes(building_id, space, {}, config) is None
    # An uncertain photo naming a now counts for c too; an empty registry has no confusions.
    answer = {"status": "uncertain", "tag": "a", "confidence": 0.9, "candidates": [], "photo": {"problems": []}}
    likelihood = journeys.photo_likelihood(space, answer, look_alikes=learned)
    assert likelihood[space.state("c")] > 1.0 and likelihood[space.state("b")] == 1.0
    assert journeys._probe_confusions(IndexRegistry(), building_id) is None
