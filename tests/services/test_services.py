"""Services without HTTP: the synchronous training use case, the registry, session_scope."""

import pytest
from sqlalchemy import func, select

from app.db import create_engine_from_settings, create_session_factory, session_scope
from app.errors import IndexUnavailable, NotFound, NotTrained, TooFewImages
from app.models import Building, Image
from app.services import buildings, graph, images, localization, training
from app.serving import IndexRegistry, load_serving_index
from tests.utils import scenes


@pytest.fixture
def factory(settings_factory):
    settings = settings_factory()
    engine = create_engine_from_settings(settings)
    yield settings, create_session_factory(engine)
    engine.dispose()


def test_session_scope_rolls_back_on_error(factory):
    _, session_factory = factory
    with pytest.raises(RuntimeError):
        with session_scope(session_factory) as session:
            buildings.create_building(session, "Rolled back")
            raise RuntimeError("boom")
    with session_factory() as session:
        assert session.scalar(select(func.count(Building.id))) == 0


def test_train_building_synchronously_then_reload(factory):
    settings, session_factory = factory
    with session_scope(session_factory) as session:
        building_id = buildings.create_building(session, "Sync").id
        graph.replace_graph(session, building_id, [graph.NodeSpec("a", "A"), graph.NodeSpec("b", "B")], [])
        items = [images.IngestItem(f"{tag}{i}.jpg", scenes.encode_jpeg(view), tag, "w", i)
                 for p, tag in enumerate("ab")
                 for i, view in enumerate(scenes.sequence(scenes.place_texture(p), 10 * p, 2))]
        results = images.ingest(session, settings, building_id, items)
        assert [r.duplicate for r in results] == [False] * 4

    reports: list[float] = []
    result, serving = training.train_building(session_factory, settings, building_id, 30,
                                              lambda fraction, message: reports.append(fraction))
    assert reports == sorted(reports) and reports[0] == 0.0 and reports[-1] >= 0.95
    assert (result.version, result.n_images, result.vocabulary_size) == (1, 4, 30)
    assert serving.map_index.config["features"]["long_side"] == settings.feature_long_side

    registry = IndexRegistry()
    with pytest.raises(NotTrained):
        registry.get(building_id)
    registry.load_all(session_factory)
    loaded = registry.get(building_id)
    assert loaded.version == 1 and loaded.map_index.image_ids.tolist() == serving.map_index.image_ids.tolist()
    registry.mark_unavailable(building_id, "disk on fire")
    with pytest.raises(IndexUnavailable, match="disk on fire"):
        registry.get(building_id)
    registry.drop(building_id)
    with pytest.raises(NotTrained):
        registry.get(building_id)
    with session_factory() as session:
        with pytest.raises(LookupError):
            load_serving_index(session, building_id, 999)


def test_training_refuses_too_few_images_and_unknown_buildings(factory):
    settings, session_factory = factory
    with session_scope(session_factory) as session:
        building_id = buildings.create_building(session, "Small").id
    with pytest.raises(TooFewImages):
        training.train_building(session_factory, settings, building_id)
    with pytest.raises(NotFound):
        training.train_building(session_factory, settings, 999)
    with session_factory() as session:
        assert session.scalar(select(func.count(Image.id))) == 0


def test_training_counts_the_images_described_on_the_grid(factory):
    """Tiny frames are described on the dense grid, and the index records how many, for
    the localizer's order of verified images; an incremental update counts again."""
    settings, session_factory = factory

    def tiny(place: int, view: int) -> bytes:
        frame = scenes.view(scenes.place_texture(40 + place, (160, 120)), 100 * place + view)[0]
        return scenes.encode_png(frame)

    with session_scope(session_factory) as session:
        building_id = buildings.create_building(session, "Tiny frames").id
        graph.replace_graph(session, building_id, [graph.NodeSpec("a", "A"), graph.NodeSpec("b", "B")], [])
        big = [images.IngestItem(f"b{i}.jpg", scenes.encode_jpeg(view), "b", "wb", i)
               for i, view in enumerate(scenes.sequence(scenes.place_texture(7), 70, 2))]
        small = [images.IngestItem(f"a{i}.png", tiny(0, i), "a", "wa", i) for i in range(3)]
        images.ingest(session, settings, building_id, big + small)
    _, serving = training.train_building(session_factory, settings, building_id, 30)
    assert serving.map_index.config["grid_images"] == 3
    assert serving.map_index.grid_share == pytest.approx(3 / 5)
    # Most are on the grid, so every photo asked of this map is described on it too.
    assert serving.map_index.on_grid and localization.photo_recipe(serving, settings).on_grid

    with session_scope(session_factory) as session:
        images.ingest(session, settings, building_id, [images.IngestItem("a9.png", tiny(0, 9), "a", "wa", 9)])
    _, updated = training.update_building(session_factory, settings, building_id, base=serving)
    assert updated.map_index.config["grid_images"] == 4 and updated.map_index.size == 6
