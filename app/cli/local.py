"""Local mode: the services on ``WAYFINDER_DATABASE_URL`` in this process, migrated first."""

from __future__ import annotations

import sys
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, Any

from app.cli.common import CliError, follow_job, progress_bar, show_progress

if TYPE_CHECKING:
    from app.cli.inputs import WalkInputs
    from app.evaluation.manifest import ManifestRow
    from app.schemas.graph import GraphIn
    from app.services.jobs import JobContext, JobSpec, Progress

__all__ = ["LocalBackend"]


class LocalBackend:
    """The services on ``WAYFINDER_DATABASE_URL``, migrated first. ``RemoteBackend``
    (``app/cli/remote.py``) has the same methods over HTTP."""

    def __init__(self) -> None:
        from app.config import Settings
        from app.db import create_engine_from_settings, create_session_factory, migrate_to_head
        from app.runtime import prepare_compute_process

        self.settings = Settings()
        # Training and walks compute here, in this process, as they would in the server.
        prepare_compute_process(self.settings)
        migrate_to_head(self.settings.database_url)
        self.engine = create_engine_from_settings(self.settings)
        self.session_factory = create_session_factory(self.engine)

    def close(self) -> None:
        self.engine.dispose()

    def building(self, ref: str, create: bool) -> int:
        from app.db import session_scope
        from app.errors import NotFound
        from app.services import buildings

        with session_scope(self.session_factory) as session:
            # isascii too: "²" is a digit to isdigit that int() refuses.
            if ref.isascii() and ref.isdigit():
                try:
                    return buildings.get_building(session, int(ref)).id
                except NotFound:
                    # No building has that id: it may be a building's name ("2024").
                    if (named := buildings.find_building(session, ref)) is None:
                        raise
                    return named.id
            found = buildings.find_building(session, ref)
            if found is not None:
                return found.id
            if not create:
                raise CliError(f"no building named {ref!r}")
            building = buildings.create_building(session, ref)
            print(f"created building {building.id} ({ref})", file=sys.stderr)
            return building.id

    def put_graph(self, building_id: int, body: GraphIn) -> None:
        from app.db import session_scope
        from app.services import graph

        with session_scope(self.session_factory) as session:
            graph.replace_graph(session, building_id, *graph.specs_of(body))

    def tags(self, building_id: int) -> set[str]:
        from app.services import graph

        with self.session_factory() as session:
            return set(graph.nodes_by_tag(session, building_id))

    def upload(self, building_id: int, rows: list[ManifestRow], pool: ThreadPoolExecutor) -> list[bool]:
        """Store one batch; returns ``duplicate`` per row."""
        from app.db import session_scope
        from app.services import images

        items = [images.IngestItem(str(r.path), r.path.read_bytes(), r.tag, r.walk, r.frame) for r in rows]
        with session_scope(self.session_factory) as session:
            return [r.duplicate for r in images.ingest(session, self.settings, building_id, items, map_fn=pool.map)]

    def train(self, building_id: int, vocabulary_size: int | None, mode: str = "full") -> dict:
        from app.services.training import train_building, update_building

        with progress_bar(100, "%", "training") as bar:

            def report(fraction: float, message: str) -> None:
                show_progress(bar, fraction, message)

            if mode == "incremental":
                result, _ = update_building(self.session_factory, self.settings, building_id, report)
            else:
                result, _ = train_building(self.session_factory, self.settings, building_id, vocabulary_size, report)
            bar.n = 100
            bar.refresh()
        return result.to_dict()

    def coverage(self, building_id: int, params: dict[str, int]) -> dict:
        from app.services.coverage import coverage_report_local

        return coverage_report_local(self.session_factory, self.settings, building_id, **params)

    def walk(self, building_id: int, inputs: WalkInputs) -> dict:
        """Create the walk (the request's validation) and run its job here through a job
        runner, which claims it and beats its heartbeat, so a server on the same database
        leaves it alone; its result."""
        from app.db import session_scope
        from app.services import jobs, walk_job, walks
        from app.services.serving import IndexRegistry

        registry = IndexRegistry()
        if inputs.propose:
            registry.load_all(self.session_factory)
        with session_scope(self.session_factory) as session:
            request = walks.WalkRequest(
                mode="propose" if inputs.propose else "map",
                tag=inputs.tag,
                segments=walks.parse_segments(inputs.segments),
                name=inputs.name,
                video=walks.Upload(*inputs.video) if inputs.video else None,
                files=[walks.Upload(*f) for f in inputs.frames] if inputs.frames else None,
                odometry=walks.OdometryOptions(inputs.steps, inputs.step_length_m),
            )
            walk = walks.create_walk(session, self.settings, registry, building_id, request)
            assert walk.job_id is not None  # create_walk queues the walk's job with it
            job_id, walk_id = walk.job_id, walk.id
        context = jobs.JobContext(self.session_factory, self.settings, registry)
        with progress_bar(100, "%", f"walk {walk_id}") as bar:

            def walk_on_bar(context: JobContext, spec: JobSpec, progress: Progress) -> dict[str, Any]:
                def report(fraction: float, message: str) -> None:
                    progress(fraction, message)
                    show_progress(bar, fraction, message)

                return walk_job.run_walk_job(context, spec, report)

            handlers = {**jobs.job_handlers(), walks.WALK: walk_on_bar}
            runner = jobs.make_runner(self.session_factory, context, handlers, self.settings, in_server=False)
            # False when a server's runner claimed it first: then it is followed as it runs there.
            runner.run_job(job_id)
            return follow_job(lambda: self._job(job_id), bar, f"walk job {job_id}", 0.5)

    def _job(self, job_id: int) -> dict[str, Any]:
        from app.services import jobs

        with self.session_factory() as session:
            job = jobs.get_job(session, job_id)
            return {
                "state": job.state,
                "progress": job.progress,
                "message": job.message,
                "result": job.result,
                "error": job.error,
            }
