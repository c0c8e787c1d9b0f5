"""One building's serving index, loaded in a bench process as a server loads it.

Shared by the in-process benches that run the request path on a trained database
(``quantize``, ``match_codes``, ``photo_sizes``, ``photo_quality``), with the
building's graph where they answer as the endpoint does.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from bench.common import DATASET

if TYPE_CHECKING:
    from app.config import Settings
    from app.evaluation.manifest import ManifestRow
    from app.navigation.graph import BuildingGraph
    from app.services.serving import ServingIndex

DEFAULT_MANIFEST = DATASET / "manifest.csv"


def add_index_arguments(parser: argparse.ArgumentParser) -> None:
    """``--database-url``, ``--building`` and ``--manifest`` (whose query frames are asked)."""
    parser.add_argument("--database-url", required=True)
    parser.add_argument("--building", default="ie-tower-dev", help="building name or id")
    parser.add_argument("--manifest", type=Path, default=DEFAULT_MANIFEST)


def query_rows(manifest: Path, frames: int) -> list[ManifestRow]:
    """Up to ``frames`` rows of ``split=query``, evenly spread over the manifest."""
    from app.evaluation.manifest import read_manifest

    questions = [row for row in read_manifest(manifest) if row.split == "query"]
    step = max(1, len(questions) // max(1, frames))
    return questions[::step][:frames]


def open_serving_index(database_url: str, building: str) -> tuple[str, ServingIndex, Settings]:
    """``(building name, ServingIndex, Settings)`` for ``building`` (a name or an id).

    Applies the server's process settings first: glibc keeps freed memory and numpy's
    BLAS runs its configured threads (one by default); faiss keeps its own threads.
    """
    from sqlalchemy import select

    from app.config import Settings
    from app.db import create_engine_from_url, create_session_factory
    from app.models import Building
    from app.runtime import prepare_compute_process
    from app.services.serving import load_serving_index

    settings = Settings(admin_token="bench-" + "x" * 20, database_url=database_url)
    prepare_compute_process(settings)
    engine = create_engine_from_url(database_url)
    try:
        with create_session_factory(engine)() as session:
            where = Building.id == int(building) if building.isdigit() else Building.name == building
            found = session.scalars(select(Building).where(where)).one()
            serving = load_serving_index(session, found.id, found.serving_index_id)
            name = found.name
    finally:
        engine.dispose()
    return name, serving, settings


def open_building_graph(database_url: str, name: str) -> BuildingGraph:
    """The graph of the building named ``name``, as the endpoint reads it."""
    from sqlalchemy import select

    from app.db import create_engine_from_url, create_session_factory
    from app.models import Building
    from app.services.localization import load_graph

    engine = create_engine_from_url(database_url)
    try:
        with create_session_factory(engine)() as session:
            return load_graph(session, session.scalars(select(Building.id).where(Building.name == name)).one())
    finally:
        engine.dispose()
