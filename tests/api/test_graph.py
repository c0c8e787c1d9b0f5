import json
from pathlib import Path

import pytest

from app.services.graph import MAX_EDGES, MAX_NODES
from tests.utils import scenes

DATASET_GRAPH = Path(__file__).resolve().parents[3] / "shared" / "datasets" / "ie-tower-dev" / "graph.json"


@pytest.fixture
def building(app_client, admin_headers):
    return app_client.post("/v1/buildings", json={"name": "G"}, headers=admin_headers).json()["id"]


def graph(*tags, edges=()):
    return {"nodes": [{"tag": t, "name": t.upper()} for t in tags], "edges": list(edges)}


def test_put_and_get_round_trip(app_client, admin_headers, building):
    body = {
        "nodes": [{"tag": "a", "name": "A", "floor": 1, "x": 1.5, "y": 2.0}, {"tag": "b", "name": "B"}],
        "edges": [{"from": "a", "to": "b", "steps": 12, "via": "stairs", "bidirectional": False}],
    }
    response = app_client.put(f"/v1/buildings/{building}/graph", json=body, headers=admin_headers)
    assert response.status_code == 200, response.text
    got = app_client.get(f"/v1/buildings/{building}/graph", headers=admin_headers).json()
    assert got == {
        "nodes": [
            {"tag": "a", "name": "A", "floor": 1, "x": 1.5, "y": 2.0},
            {"tag": "b", "name": "B", "floor": None, "x": None, "y": None},
        ],
        "edges": [{"from": "a", "to": "b", "steps": 12, "via": "stairs", "bidirectional": False}],
    }
    info = app_client.get(f"/v1/buildings/{building}", headers=admin_headers).json()
    assert info["node_count"] == 2


@pytest.mark.skipif(not DATASET_GRAPH.exists(), reason="shared dataset not mounted")
def test_the_real_example_graph_is_accepted(app_client, admin_headers, building):
    document = json.loads(DATASET_GRAPH.read_text())
    response = app_client.put(f"/v1/buildings/{building}/graph", json=document, headers=admin_headers)
    assert response.status_code == 200, response.text
    assert len(response.json()["nodes"]) == len(document["nodes"])


@pytest.mark.parametrize(
    "document,named",
    [
        (graph("a", "a"), "'a'"),
        (graph("a", "b", edges=[{"from": "a", "to": "zz", "steps": 3}]), "'zz'"),
        (
            graph("a", "b", edges=[{"from": "a", "to": "b", "steps": 3}, {"from": "b", "to": "a", "steps": 0}]),
            "edges[1]",
        ),
        (graph("a", "b", edges=[{"from": "a", "to": "b", "steps": -4}]), "edges[0]"),
        (graph("a", edges=[{"from": "a", "to": "a", "steps": 4}]), "edges[0]"),
        (graph("a", "b\x00"), "nodes[1]: the tag 'b\\x00' contains the control character U+0000 (NUL)"),
        (graph("a", "\x1b[2Jb"), "U+001B"),
        (
            graph("caf\u00e9", "cafe\u0301"),
            "nodes[1]: the tag 'cafe\\u0301' is the tag 'caf\\xe9' in another Unicode form",
        ),
    ],
)
def test_invalid_graphs_are_422_naming_the_entry(app_client, admin_headers, building, document, named):
    response = app_client.put(f"/v1/buildings/{building}/graph", json=document, headers=admin_headers)
    assert response.status_code == 422
    body = response.json()
    assert body["error"] == "invalid_graph"
    assert named in body["detail"]


def test_schema_errors_are_422(app_client, admin_headers, building):
    bad_via = graph("a", "b", edges=[{"from": "a", "to": "b", "steps": 3, "via": "teleport"}])
    response = app_client.put(f"/v1/buildings/{building}/graph", json=bad_via, headers=admin_headers)
    assert response.status_code == 422
    assert "via" in response.json()["detail"]
    assert (
        app_client.put(
            f"/v1/buildings/{building}/graph", json={"nodes": [{"tag": "a"}]}, headers=admin_headers
        ).status_code
        == 422
    )


def test_unknown_building_is_404(app_client, admin_headers):
    assert app_client.put("/v1/buildings/77/graph", json=graph("a"), headers=admin_headers).status_code == 404
    assert app_client.get("/v1/buildings/77/graph", headers=admin_headers).status_code == 404


def test_replacing_keeps_node_ids_and_refuses_to_orphan_images(app_client, admin_headers, building):
    url = f"/v1/buildings/{building}/graph"
    assert app_client.put(url, json=graph("a", "b", "c"), headers=admin_headers).status_code == 200
    jpeg = scenes.encode_jpeg(scenes.place_texture(1))
    uploaded = app_client.post(
        f"/v1/buildings/{building}/images",
        files=[("files", ("a.jpg", jpeg, "image/jpeg"))],
        data={"tag": "b"},
        headers=admin_headers,
    )
    assert uploaded.status_code == 201
    image_id = uploaded.json()["images"][0]["id"]

    refused = app_client.put(url, json=graph("a", "c"), headers=admin_headers)
    assert refused.status_code == 422
    assert "'b'" in refused.json()["detail"] and "images" in refused.json()["detail"]
    assert len(app_client.get(url, headers=admin_headers).json()["nodes"]) == 3  # nothing changed

    renamed = {
        "nodes": [{"tag": "b", "name": "Bee"}, {"tag": "d", "name": "D"}],
        "edges": [{"from": "b", "to": "d", "steps": 5}],
    }
    assert app_client.put(url, json=renamed, headers=admin_headers).status_code == 200
    listed = app_client.get(f"/v1/buildings/{building}/images?tag=b", headers=admin_headers).json()["images"]
    assert [image["id"] for image in listed] == [image_id]


@pytest.mark.parametrize(
    "node,message",
    [
        ({"tag": "a", "name": "   "}, "nodes[0]: name must be a non-empty string"),
        ({"tag": "a", "name": "A", "x": 1.0}, "nodes[0]: x and y must be given together"),
        ({"tag": "a", "name": "A\x00"}, "nodes[0]: the name 'A\\x00' contains the control character U+0000 (NUL)"),
        ({"tag": "a", "name": "Line\nbreak"}, "control character U+000A"),
    ],
)
def test_a_graph_the_readers_would_refuse_is_not_stored(app_client, admin_headers, building, node, message):
    """The upload is checked as the graph is read back (route, localize, training): once
    such a graph was stored with a 200, every one of those answered invalid_graph."""
    url = f"/v1/buildings/{building}/graph"
    edges = [{"from": "a", "to": "b", "steps": 3}]
    assert (
        app_client.put(
            url,
            json={"nodes": [{"tag": "a", "name": "A"}, {"tag": "b", "name": "B"}], "edges": edges},
            headers=admin_headers,
        ).status_code
        == 200
    )
    response = app_client.put(
        url, json={"nodes": [node, {"tag": "b", "name": "B"}], "edges": edges}, headers=admin_headers
    )
    assert response.status_code == 422
    assert response.json()["error"] == "invalid_graph"
    assert message in response.json()["detail"]
    route = app_client.get(f"/v1/buildings/{building}/route", params={"from": "a", "to": "b"})
    assert route.status_code == 200, route.text  # the graph before still serves


def _one_edge(edge=None, node=None):
    return {
        "nodes": [{"tag": "a", "name": "A", **(node or {})}, {"tag": "b", "name": "B"}],
        "edges": [{"from": "a", "to": "b", "steps": 3, **(edge or {})}],
    }


@pytest.mark.parametrize(
    "document,field",
    [
        (_one_edge(edge={"steps": True}), "edges.0.steps"),
        (_one_edge(edge={"steps": "12"}), "edges.0.steps"),
        (_one_edge(edge={"steps": 12.0}), "edges.0.steps"),
        (_one_edge(edge={"bidirectional": "yes"}), "edges.0.bidirectional"),
        (_one_edge(edge={"bidirectional": 1}), "edges.0.bidirectional"),
        (_one_edge(node={"floor": True}), "nodes.0.floor"),
        (_one_edge(node={"floor": "2"}), "nodes.0.floor"),
        (_one_edge(node={"x": "1", "y": 1}), "nodes.0.x"),
        (_one_edge(node={"x": 1, "y": True}), "nodes.0.y"),
        (_one_edge(node={"x": 1e308, "y": 1}), "nodes.0.x"),
        (_one_edge(node={"x": 0, "y": -1.5e9}), "nodes.0.y"),
    ],
)
def test_values_of_the_wrong_type_or_too_large_are_refused(app_client, admin_headers, building, document, field):
    """Not coerced: true, "12" and "yes" were stored as 1, 12 and true."""
    response = app_client.put(f"/v1/buildings/{building}/graph", json=document, headers=admin_headers)
    assert response.status_code == 422, response.text
    assert response.json()["detail"].startswith(f"{field}: ")


def test_integer_coordinates_are_numbers(app_client, admin_headers, building):
    document = _one_edge(node={"x": 3, "y": -1_000_000_000, "floor": -2})
    response = app_client.put(f"/v1/buildings/{building}/graph", json=document, headers=admin_headers)
    assert response.status_code == 200, response.text
    assert response.json()["nodes"][0] == {"tag": "a", "name": "A", "floor": -2, "x": 3.0, "y": -1e9}


@pytest.mark.parametrize(
    "nodes,edges,limit", [(MAX_NODES + 1, 0, f"at most {MAX_NODES}"), (3, MAX_EDGES + 1, f"at most {MAX_EDGES}")]
)
def test_graph_size_is_bounded(app_client, admin_headers, building, nodes, edges, limit):
    document = {
        "nodes": [{"tag": f"n{i}", "name": f"N{i}"} for i in range(nodes)],
        "edges": [{"from": "n0", "to": "n1", "steps": 1}] * edges,
    }
    response = app_client.put(f"/v1/buildings/{building}/graph", json=document, headers=admin_headers)
    assert response.status_code == 422
    assert limit in response.json()["detail"]


def test_the_same_graph_saved_three_times_at_once(settings_factory, admin_headers):
    import httpx

    from tests.utils.live import at_once, live_server

    document = {
        "nodes": [{"tag": "a", "name": "A"}, {"tag": "z", "name": "Z"}],
        "edges": [{"from": "a", "to": "z", "steps": 3}],
    }
    with live_server(settings_factory()) as (url, _app), httpx.Client(base_url=url, timeout=60) as admin:
        building_id = admin.post("/v1/buildings", json={"name": "Saved"}, headers=admin_headers).json()["id"]
        assert (
            admin.put(f"/v1/buildings/{building_id}/graph", json=graph("a"), headers=admin_headers).status_code == 200
        )
        answers = at_once(
            url,
            3,
            lambda client: client.put(f"/v1/buildings/{building_id}/graph", json=document, headers=admin_headers),
        )
        # Each read the nodes before the others inserted "z", and two of three were 500s.
        assert [a.status_code for a in answers] == [200] * 3, [a.text for a in answers]
        stored = admin.get(f"/v1/buildings/{building_id}/graph", headers=admin_headers).json()
        assert sorted(n["tag"] for n in stored["nodes"]) == ["a", "z"] and len(stored["edges"]) == 1
    from app.models import Building

    with _app.state.session_factory() as session:
        assert session.get(Building, building_id).graph_version == 4  # each replacement counted


def test_steps_past_max_steps_are_a_422_naming_the_edge(app_client, admin_headers, building):
    """The schema leaves the range of steps to the service; without its bound a huge value
    would be stored (more than PostgreSQL's INTEGER column holds: a 500 there)."""
    from app.services.graph import MAX_STEPS

    url = f"/v1/buildings/{building}/graph"
    refused = app_client.put(url, json=_one_edge(edge={"steps": MAX_STEPS + 1}), headers=admin_headers)
    assert refused.status_code == 422, refused.text
    assert refused.json()["error"] == "invalid_graph"
    assert refused.json()["detail"].startswith(f"edges[0] ('a' -> 'b'): steps must be at most {MAX_STEPS}")
    assert app_client.put(url, json=_one_edge(edge={"steps": MAX_STEPS}), headers=admin_headers).status_code == 200


def test_a_tag_with_a_zero_width_space_is_a_422_naming_tag_and_code_point(app_client, admin_headers, building):
    # "a\u200bb" and "ab" look and sound alike: they would be two places.
    response = app_client.put(f"/v1/buildings/{building}/graph", json=graph("ab", "a\u200bb"), headers=admin_headers)
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert "'a\\u200bb'" in detail and "U+200B (ZERO WIDTH SPACE)" in detail
    response = app_client.put(f"/v1/buildings/{building}/graph", json=graph("exit\u202e"), headers=admin_headers)
    assert response.status_code == 422 and "U+202E (RIGHT-TO-LEFT OVERRIDE)" in response.json()["detail"]
    assert app_client.get(f"/v1/buildings/{building}/graph", headers=admin_headers).json()["nodes"] == []


def test_two_edges_between_the_same_places_are_a_422_naming_both(app_client, admin_headers, building):
    # Stored silently before, and routing took the smaller count.
    edges = [{"from": "a", "to": "b", "steps": 10}, {"from": "a", "to": "b", "steps": 12}]
    response = app_client.put(
        f"/v1/buildings/{building}/graph", json=graph("a", "b", edges=edges), headers=admin_headers
    )
    assert response.status_code == 422, response.text
    body = response.json()
    assert "edges[0] ('a' <-> 'b', 10 steps, walk) and edges[1] ('a' <-> 'b', 12 steps, walk)" in body["detail"]
    assert body["edges"] == [0, 1]


def test_route_takes_names_and_misspellings_for_from_and_to(app_client, admin_headers, building):
    """`from` and `to` go through one resolver: tag, name, words, a misspelling; several or no
    places get a 422 listing the candidates (`from`'s says it is the start)."""
    body = {
        "nodes": [
            {"tag": "b4/cateferia", "name": "Basement 4 cateferia belowview"},  # the real dataset's spelling
            {"tag": "b4/post_office", "name": "Basement 4 post office"},
            {"tag": "f1/lift", "name": "Floor 1 lift"},
        ],
        "edges": [
            {"from": "b4/cateferia", "to": "b4/post_office", "steps": 20},
            {"from": "b4/post_office", "to": "f1/lift", "steps": 5},
        ],
    }
    assert app_client.put(f"/v1/buildings/{building}/graph", json=body, headers=admin_headers).status_code == 200
    url = f"/v1/buildings/{building}/route"
    for source, target in [("cafeteria", "Floor 1 lift"), ("b4/cateferia", "lift"), ("Cafetería", "f1/lift")]:
        response = app_client.get(url, params={"from": source, "to": target})
        assert response.status_code == 200, (source, target, response.text)
        assert (response.json()["from"], response.json()["to"], response.json()["total_steps"]) == (
            "b4/cateferia",
            "f1/lift",
            25,
        )
    back = app_client.get(url, params={"from": "post ofice", "to": "cafeteria"}).json()
    assert (back["from"], back["to"]) == ("b4/post_office", "b4/cateferia")

    ambiguous = app_client.get(url, params={"from": "basement 4", "to": "f1/lift"})
    assert ambiguous.status_code == 422
    assert ambiguous.json() == {
        "error": "unknown_place",
        "detail": "start: 'basement 4' matches 2 places",
        "candidates": [
            {"tag": "b4/cateferia", "name": "Basement 4 cateferia belowview"},
            {"tag": "b4/post_office", "name": "Basement 4 post office"},
        ],
    }
    missing = app_client.get(url, params={"from": "f1/lift", "to": "attic"})
    assert missing.status_code == 422
    assert missing.json() == {"error": "unknown_destination", "detail": "no place matches 'attic'", "candidates": []}
    start = app_client.get(url, params={"from": "attic", "to": "f1/lift"})
    assert start.status_code == 422 and start.json()["error"] == "unknown_place"
    assert start.json()["detail"] == "start: no place matches 'attic'"
