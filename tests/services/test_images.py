"""services.images without HTTP: upload batches of a walk, the order of a batch's
errors, the size limit's boundary, and which building an image belongs to."""

from __future__ import annotations

import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.db import session_scope
from app.errors import Conflict, InvalidImage, NotFound, PayloadTooLarge
from app.models import Image
from app.services import buildings, graph, images, jobs
from app.services.images import IngestItem, walk_batches
from app.services.serving import IndexRegistry
from tests.utils import scenes

Factory = tuple[Settings, sessionmaker[Session]]


def _building(session_factory: sessionmaker[Session], name: str) -> int:
    with session_scope(session_factory) as session:
        building_id = buildings.create_building(session, name).id
        graph.replace_graph(session, building_id, [graph.NodeSpec("lobby", "Lobby")], [])
    return building_id


def _row(order: int | None, tag: str = "lobby", walk: str | None = "w") -> IngestItem:
    return IngestItem(f"{tag}-{walk}-{order}.jpg", b"", tag, walk, order)


def _orders(batches: list[list[IngestItem]]) -> list[list[int | None]]:
    return [[row.order for row in batch] for batch in batches]


def test_a_walks_batches_are_runs_of_consecutive_positions_of_at_most_size() -> None:
    """Each batch is one upload whose file i is stored at ``order + i``: a gap in the
    positions must start a new batch (else frame 5 would be stored at 4), and no batch
    may hold more files than a request takes."""
    rows = [_row(o) for o in (1, 2, 3, 5, 6, 6, 7)]
    assert _orders(list(walk_batches(rows, 10, lambda r: r.order))) == [[1, 2, 3], [5, 6], [6, 7]]
    assert _orders(list(walk_batches(rows, 2, lambda r: r.order))) == [[1, 2], [3], [5, 6], [6, 7]]
    one_each = walk_batches([_row(o) for o in range(1, 6)], 1, lambda r: r.order)
    assert _orders(list(one_each)) == [[1], [2], [3], [4], [5]]
    # Rows without positions go together; a tag or a walk of its own starts a batch.
    unordered = [
        _row(None),
        _row(None),
        _row(None, tag="cafe"),
        _row(None, tag="cafe", walk="v"),
        _row(1, tag="cafe", walk="v"),
    ]
    assert [(b[0].tag, b[0].walk, len(b)) for b in walk_batches(unordered, 10, lambda r: r.order)] == [
        ("lobby", "w", 2),
        ("cafe", "w", 1),
        ("cafe", "v", 1),
        ("cafe", "v", 1),
    ]
    assert list(walk_batches([], 3, lambda r: r.order)) == []


def test_of_several_bad_files_the_first_in_upload_order_is_named(database: Factory) -> None:
    settings, session_factory = database
    building_id = _building(session_factory, "Two bad")
    good = scenes.encode_jpeg(scenes.place_texture(1))
    items = [
        IngestItem("good.jpg", good, "lobby"),
        IngestItem("first-bad.jpg", b"nope", "lobby"),
        IngestItem("second-bad.jpg", b"", "lobby"),
    ]
    with pytest.raises(InvalidImage) as refused, session_scope(session_factory) as session:
        images.ingest(session, settings, building_id, items)
    assert "first-bad.jpg" in refused.value.detail and "second-bad.jpg" not in refused.value.detail
    with session_factory() as session:
        assert session.scalar(select(func.count(Image.id))) == 0


def test_a_file_of_exactly_the_upload_limit_is_stored(database: Factory, settings_factory) -> None:
    """``WAYFINDER_MAX_UPLOAD_BYTES`` is the largest size allowed, not the first refused."""
    _, session_factory = database
    building_id = _building(session_factory, "Limit")
    data = scenes.encode_jpeg(scenes.place_texture(2, (160, 120)), quality=50)
    tight = settings_factory(max_upload_bytes=len(data) - 1)
    with pytest.raises(PayloadTooLarge, match="edge.jpg"), session_scope(session_factory) as session:
        images.ingest(session, tight, building_id, [IngestItem("edge.jpg", data, "lobby")])
    exact = settings_factory(max_upload_bytes=len(data))
    with session_scope(session_factory) as session:
        stored = images.ingest(session, exact, building_id, [IngestItem("edge.jpg", data, "lobby")])
    assert [r.duplicate for r in stored] == [False]


def test_an_image_is_found_and_deleted_only_through_its_own_building(database: Factory) -> None:
    """Image ids are global: building A's URL with building B's image id must be a 404,
    neither B's photo nor a delete of it."""
    settings, session_factory = database
    a, b = _building(session_factory, "A"), _building(session_factory, "B")
    with session_scope(session_factory) as session:
        image_id = images.ingest(
            session, settings, b, [IngestItem("b.jpg", scenes.encode_jpeg(scenes.place_texture(3)), "lobby")]
        )[0].image.id
    with session_factory() as session:
        with pytest.raises(NotFound, match=f"image {image_id} does not exist in building {a}"):
            images.get_image(session, a, image_id)
        assert images.get_image(session, b, image_id).id == image_id
    with pytest.raises(NotFound), session_scope(session_factory) as session:
        images.delete_image(session, IndexRegistry(), a, image_id)
    with session_factory() as session:
        assert session.get(Image, image_id) is not None


def test_an_image_is_not_deleted_while_its_building_trains(database: Factory) -> None:
    """The training job reads the building's images; deleting one under it is a 409."""
    settings, session_factory = database
    building_id = _building(session_factory, "Training")
    with session_scope(session_factory) as session:
        photo = IngestItem("a.jpg", scenes.encode_jpeg(scenes.place_texture(4)), "lobby")
        image_id = images.ingest(session, settings, building_id, [photo])[0].image.id
        job_id = jobs.create_job(session, "train", building_id, {}).id
    with pytest.raises(Conflict, match=f"is training \\(job {job_id}\\)"), session_scope(session_factory) as session:
        images.delete_image(session, IndexRegistry(), building_id, image_id)
    with session_factory() as session:
        assert session.get(Image, image_id) is not None
