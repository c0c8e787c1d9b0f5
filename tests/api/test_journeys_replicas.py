"""Two replicas (two apps, each with its own lifespan, graph cache and index registry) on one
database take turns at one journey: the belief carries over as if one replica took them all.
Runs on SQLite files, and on PostgreSQL with ``WAYFINDER_TEST_DATABASE_URL``."""

from __future__ import annotations

import threading

import pytest

from tests.api.test_journeys import _graph, _jpeg, _observe, _start
from tests.conftest import build_trained
from tests.utils import scenes

#: The answer's fields that say where the user is, compared between the replicas' runs.
WHERE = ("status", "tag", "floor", "advice", "off_route", "rerouted", "arrived", "state", "observations")


@pytest.fixture
def replicas(settings_factory, make_client, admin_headers):
    """(replica A, replica B, building id, info): A runs the jobs, B none, as a second API server."""
    settings = settings_factory()
    with make_client(settings) as first, make_client(settings.model_copy(update={"run_jobs": False})) as second:
        building_id, info = build_trained(first, admin_headers)
        response = first.put(f"/v1/buildings/{building_id}/graph", json=_graph(), headers=admin_headers)
        assert response.status_code == 200, response.text
        yield first, second, building_id, info


def _steps(info) -> list[dict]:
    """One journey's observations: steps, photos, a floor said, a ride, a confirmed place."""

    def photo(tag: str, seed: int) -> dict:
        return {"files": {"image": _jpeg(scenes.view(info.textures[tag], seed=seed)[0])}}

    return [
        {"data": {"steps": "10"}},
        photo("place-1", 51),
        {"data": {"steps": "11"}, **photo("place-2", 52)},
        {"data": {"steps": "11", "heading": "90"}},
        {"data": {"floor": "0"}},
        {"data": {"at": "place-1"}},
        {"data": {"floor_change": "1"}},
        {"data": {"steps": "40"}, **photo("place-0", 53)},
    ]


def _same(one: dict, other: dict) -> None:
    assert {k: one[k] for k in WHERE} == {k: other[k] for k in WHERE}
    assert one["confidence"] == pytest.approx(other["confidence"], abs=1e-4)
    assert one["unmapped"] == pytest.approx(other["unmapped"], abs=1e-4)
    assert [c["tag"] for c in one["candidates"]] == [c["tag"] for c in other["candidates"]]
    for mine, theirs in zip(one["candidates"], other["candidates"], strict=True):
        assert mine["probability"] == pytest.approx(theirs["probability"], abs=1e-4)
    assert (one["route"] or {}).get("legs") == (other["route"] or {}).get("legs")


def test_two_replicas_taking_turns_carry_the_belief_as_one_does(replicas):
    first, second, building_id, info = replicas
    alone = _start(first, building_id, start="place-0", destination="place-2")
    shared = _start(second, building_id, start="place-0", destination="place-2")
    answers = []
    for i, observation in enumerate(_steps(info)):
        files, data = observation.get("files"), observation.get("data", {})
        by_one = _observe(first, building_id, alone["id"], files, **data)
        by_turns = _observe((first, second)[i % 2], building_id, shared["id"], files, **data)
        assert by_one.status_code == by_turns.status_code == 200, (by_one.text, by_turns.text)
        _same(by_one.json(), by_turns.json())
        answers.append(by_turns.json())
    # The sequence went somewhere: it was not a belief that nothing moved.
    assert answers[0]["tag"] == "place-1" and answers[5]["tag"] == "place-1"
    assert answers[6]["floor"] == 1 and any(a["evidence"]["photo"] for a in answers)
    # Each replica reads the state the other wrote.
    for client in (first, second):
        state = client.get(f"/v1/buildings/{building_id}/journeys/{shared['id']}").json()
        assert state["observations"] == len(answers) and state["photos"] == 3 and state["steps"] == 72
        _same(state["last_answer"], answers[-1])
    assert second.delete(f"/v1/buildings/{building_id}/journeys/{shared['id']}").status_code == 204
    assert first.get(f"/v1/buildings/{building_id}/journeys/{shared['id']}").status_code == 404


def test_observations_sent_to_both_replicas_at_once_are_serialized_or_refused(replicas):
    first, second, building_id, info = replicas
    query, _ = scenes.view(info.textures["place-1"], seed=54)
    for _ in range(3):
        journey = _start(first, building_id, start="place-0")
        barrier = threading.Barrier(2)
        responses: dict[int, object] = {}

        def send(k: int, client, journey_id=journey["id"]) -> None:
            barrier.wait()
            responses[k] = _observe(client, building_id, journey_id, files={"image": _jpeg(query)}, steps="10")

        threads = [threading.Thread(target=send, args=(k, c)) for k, c in enumerate((first, second))]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(120)
        codes = sorted(r.status_code for r in responses.values())
        assert codes in ([200, 200], [200, 409]), [r.text for r in responses.values()]
        state = second.get(f"/v1/buildings/{building_id}/journeys/{journey['id']}").json()
        assert state["observations"] == codes.count(200) and state["steps"] == 10 * codes.count(200)
        assert state["photos"] == codes.count(200)
