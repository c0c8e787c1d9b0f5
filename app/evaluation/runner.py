"""``wayfinder eval``: run a manifest's questions through the localizer and write the report.

The pure pieces live beside this module (manifest, protocols, metrics, plots, report); this is
the glue that builds a map and asks the questions, in one of two places:

- ``InProcess`` (the default): a temporary SQLite building, migrated, mapped through
  ``services.images.ingest`` and trained with ``services.training.train_building``, thrown
  away at the end. Every question is described (decode + SIFT) once; each test subset then
  only re-runs ``services.localization.answer`` on the same features, so ``--tests ablation``
  costs one feature extraction per photo, not sixteen.
- ``OverHttp`` (``--url``): the same steps through a running server's admin and client API
  (create a building, PUT the graph, upload, train, poll the job, localize, delete).
  Any ``httpx.Client`` can be passed in, so tests drive it with FastAPI's ``TestClient``.

``run_eval(EvalOptions(...))`` returns an ``EvalResult`` (answers per subset, the report's
metrics and the paths written). ``ablation_subsets`` is the list of test subsets of an
ablation, the baseline (no tests) first.

``--scorers tfidf,fabmap`` asks every question of both scorers on the same map and the
same features. A FAB-MAP subset is written with a leading ``"fabmap"`` (``("fabmap",
"homography")``: FAB-MAP ranking, then the homography test); FAB-MAP subsets use only the
homography and sequence tests. ``fabmap_image`` and ``fabmap_tag`` (in process only)
are FAB-MAP with one place per mapped image or one per tag, whatever the index was
trained with (the other kind is built from the same words before the first question). The report then has one summary per scorer and a PR curve each
(``pr_<scorer>.png``).
"""

from __future__ import annotations

import itertools
import json
import math
import shutil
import subprocess
import sys
import tempfile
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from app.client import connect, error_detail
from app.config import Settings
from app.db import create_engine_from_url, create_session_factory, migrate_to_head, session_scope
from app.evaluation.journeys import JOURNEY
from app.evaluation.manifest import ManifestRow, read_manifest
from app.evaluation.metrics import METRIC_KEYS, Answer, summarize
from app.evaluation.protocols import PROTOCOLS, Question, Split
from app.evaluation.report import ablation_rows, markdown_table, write_report
from app.navigation.graph import BuildingGraph
from app.runtime import prepare_compute_process
from app.schemas.graph import GraphIn
from app.services import localization
from app.services.buildings import create_building
from app.services.graph import replace_graph, specs_of
from app.services.images import IngestItem, feature_config, ingest, walk_batches
from app.services.serving import ServingIndex
from app.services.training import train_building
from app.vision.map_index import build_fabmap

__all__ = [
    "EvalOptions",
    "EvalResult",
    "run_eval",
    "ablation_subsets",
    "synthesize_graph",
    "to_answer",
    "InProcess",
    "OverHttp",
    "IMAGE_SUFFIXES",
]

ALL_TESTS = ("homography", "query_expansion", "graph", "sequence")
FABMAP = "fabmap"
FABMAP_IMAGE = "fabmap_image"
FABMAP_TAG = "fabmap_tag"
FABMAP_VARIANTS = {FABMAP_IMAGE: "image", FABMAP_TAG: "tag"}
EVAL_SCORERS = ("tfidf", FABMAP, FABMAP_IMAGE, FABMAP_TAG)
FABMAP_TESTS = ("homography", "sequence")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
DISTRACTOR = "(out of map)"
Subset = tuple[str, ...]


@dataclass
class EvalOptions:
    """What ``wayfinder eval`` was asked. ``tests``: ``None`` (every test that applies), a
    comma-separated list, ``"none"`` or ``"ablation"``. ``client``: an ``httpx.Client`` to use
    instead of opening one on ``url`` (tests pass a ``TestClient``). ``settings``: the
    in-process ``Settings`` (default: from the environment, on a temporary database)."""

    manifest: Path
    graph: Path | None = None
    protocol: str = "stride"
    tests: str | None = None
    sequence: int = 1
    distractors: Path | None = None
    url: str | None = None
    token: str | None = None
    out: Path = Path("eval-out")
    vocabulary_size: int | None = None
    limit: int | None = None
    batch: int = 16
    progress: bool = True
    settings: Any = None
    client: Any = None
    scorers: str = "tfidf"
    journeys: int = 60
    seed: int = 0
    journey_variant: str = "stride"
    known: str = "start"
    off_route_share: float = 0.25
    frames_per_place: int = 3


@dataclass
class EvalResult:
    metrics: dict[str, float]
    ablation: list[dict[str, Any]] | None
    answers: dict[Subset, list[Answer]]
    meta: dict[str, Any]
    paths: dict[str, Path]
    table: str
    extra: dict[str, Any] = field(default_factory=dict)


# ---------------------------------------------------------------- pure helpers


def ablation_subsets(sequence: int) -> list[Subset]:
    """Every subset of the tests, in ``ALL_TESTS`` order, by size: 16 with sequences
    (``sequence >= 2``), else the 8 subsets of the three single-view tests. Baseline first."""
    tests = ALL_TESTS if sequence >= 2 else tuple(t for t in ALL_TESTS if t != "sequence")
    return [combo for size in range(len(tests) + 1) for combo in itertools.combinations(tests, size)]


def _subset_name(subset: Subset) -> str:
    return ",".join(subset) if subset else "none"


def split_scorer(subset: Subset) -> tuple[str, Subset]:
    """("fabmap", tests...) -> ("fabmap", tests); a plain subset is tf-idf's."""
    if subset and (subset[0] == FABMAP or subset[0] in FABMAP_VARIANTS):
        return subset[0], subset[1:]
    return "tfidf", subset


def fabmap_subsets(subsets: Sequence[Subset], marker: str = FABMAP) -> list[Subset]:
    """The FAB-MAP counterparts of tf-idf ``subsets``: only the tests FAB-MAP uses, once each."""
    seen: dict[Subset, None] = {}
    for subset in subsets:
        seen.setdefault((marker, *(t for t in subset if t in FABMAP_TESTS)), None)
    return list(seen)


def synthesize_graph(rows: Sequence[ManifestRow]) -> dict[str, Any]:
    """A graph with one node per manifest tag (floor from the manifest when given), no edges."""
    floors: dict[str, int | None] = {}
    for row in rows:
        if floors.get(row.tag) is None:
            floors[row.tag] = row.floor
    return {"nodes": [{"tag": tag, "name": tag, "floor": floor} for tag, floor in sorted(floors.items())], "edges": []}


def to_answer(
    row: ManifestRow | None, body: dict[str, Any], floor_of: dict[str, int], latency_ms: dict[str, float] | None = None
) -> Answer:
    """A localize response body -> ``Answer`` for the question whose current frame is ``row``
    (``None``: a distractor). The candidate ranking counts even when ``not_found``."""
    status = body["status"]
    predicted = body.get("tag") if status != "not_found" else None
    confidence = float(body.get("confidence") or 0.0)
    timings = dict(latency_ms if latency_ms is not None else body.get("timings_ms") or {})
    answer = Answer(
        question_tag=row.tag if row is not None else DISTRACTOR,
        accepted=row.accepted if row is not None else frozenset(),
        status=status,
        predicted_tag=predicted,
        confidence=min(max(confidence, 0.0), 1.0) if math.isfinite(confidence) else 0.0,
        ranked_tags=tuple(c["tag"] for c in body.get("candidates") or [] if c.get("tag")),
        ranked_image_tags=tuple(m["tag"] for m in body.get("matches") or [] if m.get("tag")),
        true_floor=(floor_of.get(row.tag, row.floor) if row is not None else None),
        latency_ms=timings,
    )
    return answer.with_floors(floor_of)


def _spread(items: list, limit: int | None) -> list:
    """At most ``limit`` items, evenly spaced (deterministic)."""
    if limit is None or limit >= len(items):
        return items
    if limit <= 0:
        return []
    step = len(items) / limit
    return [items[int(i * step)] for i in range(limit)]


def _distractor_rows(source: Path) -> list[ManifestRow]:
    """A folder of images (recursively, sorted) or a manifest (every row) as distractor rows."""
    if source.is_dir():
        paths = sorted(p for p in source.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        return [ManifestRow(path=p.resolve(), tag=DISTRACTOR, line=i + 1) for i, p in enumerate(paths)]
    return read_manifest(source)


def _bar(total: int, unit: str, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, desc=desc, file=sys.stderr, dynamic_ncols=True, disable=not enabled)


def _git_commit() -> str | None:
    try:
        done = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    commit = done.stdout.strip() if done.returncode == 0 else ""
    if not commit:
        return None
    try:
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return commit
    return f"{commit}+dirty" if status.stdout.strip() else commit


# ---------------------------------------------------------------- backends


class InProcess:
    """A throw-away building in a temporary SQLite file, driven through the services."""

    def __init__(self, settings: Any = None, progress: bool = True, batch: int = 16) -> None:
        self.folder = Path(tempfile.mkdtemp(prefix="wayfinder-eval-"))
        url = f"sqlite:///{self.folder / 'eval.db'}"
        base = settings if settings is not None else Settings(database_url=url)
        self.settings = base.model_copy(update={"database_url": url})
        # The map is trained and asked here, so this process computes as the server does.
        prepare_compute_process(self.settings)
        migrate_to_head(url)
        self.engine = create_engine_from_url(url)
        self.session_factory = create_session_factory(self.engine)
        self.progress, self.batch = progress, batch
        self.building_id: int | None = None
        self.serving: ServingIndex | None = None
        self.graph: BuildingGraph | None = None
        self.train_result: dict[str, Any] = {}
        self._views: OrderedDict[tuple[Path, str], Any] = OrderedDict()

    def close(self) -> None:
        self.engine.dispose()
        shutil.rmtree(self.folder, ignore_errors=True)

    def build(self, graph_doc: dict[str, Any], gallery: Sequence[ManifestRow], vocabulary_size: int | None) -> None:
        body = GraphIn.model_validate(graph_doc)
        with session_scope(self.session_factory) as session:
            self.building_id = create_building(session, f"eval-{uuid.uuid4().hex[:8]}").id
            replace_graph(session, self.building_id, *specs_of(body))
        workers = max(1, self.settings.cpu_workers)
        with ThreadPoolExecutor(max_workers=workers) as pool, _bar(len(gallery), "img", "ingest", self.progress) as bar:
            for part in walk_batches(gallery, self.batch, lambda row: row.frame):
                items = [IngestItem(str(r.path), r.path.read_bytes(), r.tag, r.walk, r.frame) for r in part]
                with session_scope(self.session_factory) as session:
                    ingest(session, self.settings, self.building_id, items, map_fn=pool.map)
                bar.update(len(part))
        with _bar(100, "%", "train", self.progress) as bar:

            def report(fraction: float, message: str) -> None:
                bar.n = round(100 * fraction)
                bar.set_postfix_str(message[:50])
                bar.refresh()

            result, self.serving = train_building(
                self.session_factory, self.settings, self.building_id, vocabulary_size, report
            )
            bar.n = 100
            bar.refresh()
        self.train_result = result.to_dict()
        with self.session_factory() as session:
            self.graph = localization.load_graph(session, self.building_id)

    def _built(self) -> tuple[ServingIndex, BuildingGraph]:
        """The serving index and graph that ``build`` made."""
        if self.serving is None or self.graph is None:
            raise RuntimeError("InProcess.build() must run first")
        return self.serving, self.graph

    def index_config(self) -> dict[str, Any]:
        serving, _ = self._built()
        return {
            "train": self.train_result,
            "config": dict(serving.map_index.config),
            "calibration_samples": (serving.map_index.calibration or {}).get("samples"),
        }

    def _view(self, row: ManifestRow, scorer: str = "tfidf") -> localization.View:
        key = (row.path, scorer)
        view = self._views.get(key)
        if view is None:
            serving, _ = self._built()
            view = localization.describe(serving, self.settings, [(row.path.name, row.path.read_bytes())], scorer)[0]
            self._views[key] = view
            while len(self._views) > 32:  # questions come walk by walk: a short memory suffices
                self._views.popitem(last=False)
        else:
            self._views.move_to_end(key)
        return view

    def ask(self, rows: Sequence[ManifestRow], subsets: Sequence[Subset]) -> list[dict[str, Any]]:
        """One response body per subset; features are extracted once per photo and scorer
        (FAB-MAP's photos keep every keypoint). ``total`` in ``timings_ms`` is decode +
        features of every view plus that subset's answer time."""
        bodies = []
        for subset in subsets:
            scorer, tests = split_scorer(subset)
            # The endpoint's scorer: the FAB-MAP variants differ only in their places.
            engine = FABMAP if scorer in FABMAP_VARIANTS else scorer
            views = [self._view(row, engine) for row in rows]
            describe_ms = sum(v.decode_ms + v.features_ms for v in views)
            chosen = localization.parse_tests(_subset_name(tests), len(views))
            serving, graph = self._built()
            if scorer in FABMAP_VARIANTS:
                serving = self._fabmap_serving(FABMAP_VARIANTS[scorer])
            started = time.perf_counter()
            body = localization.answer(serving, graph, self.settings, views, chosen, scorer=engine)
            body["timings_ms"]["total"] = round(describe_ms + (time.perf_counter() - started) * 1000, 2)
            bodies.append(body)
        return bodies

    def _fabmap_serving(self, places: str) -> ServingIndex:
        """The serving index with FAB-MAP places per image or per tag (same words, tree and samples)."""
        serving, _ = self._built()
        index = serving.map_index
        if index.fabmap_places == places:
            return serving
        cache = self.__dict__.setdefault("_fabmap_variants", {})
        if places not in cache:
            if index.fabmap is None:
                raise RuntimeError("the index was trained without FAB-MAP")
            model, labels = build_fabmap(index.words, index.tags, index.quantizer.size, index.fabmap.config, places)
            config = {**index.config, "fabmap": {**(index.config.get("fabmap") or {}), "places": places}}
            cache[places] = replace(serving, map_index=replace(index, fabmap=model, fabmap_tags=labels, config=config))
        return cache[places]


class OverHttp:
    """The same steps through a running server's HTTP API (admin token required)."""

    def __init__(
        self,
        url: str | None,
        token: str | None,
        client: Any = None,
        progress: bool = True,
        batch: int = 16,
        poll_s: float = 1.0,
    ) -> None:
        self.own = client is None
        if client is None:
            if not url:
                raise ValueError("an HTTP evaluation needs --url")
            client = connect(url)
        self.http = client
        self.headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.progress, self.batch, self.poll_s = progress, batch, poll_s
        self.building_id: int | None = None
        self.train_result: dict[str, Any] = {}

    def _check(self, response) -> Any:
        if response.status_code >= 400:
            detail = error_detail(response)
            raise RuntimeError(
                f"{response.request.method} {response.request.url.path}: HTTP {response.status_code}: {detail}"
            )
        return response.json() if response.content else None

    def close(self) -> None:
        try:
            if self.building_id is not None:
                self._check(self.http.delete(f"/v1/buildings/{self.building_id}", headers=self.headers))
        finally:
            if self.own:
                self.http.close()

    def build(self, graph_doc: dict[str, Any], gallery: Sequence[ManifestRow], vocabulary_size: int | None) -> None:
        created = self._check(
            self.http.post("/v1/buildings", json={"name": f"eval-{uuid.uuid4().hex[:8]}"}, headers=self.headers)
        )
        self.building_id = created["id"]
        base = f"/v1/buildings/{self.building_id}"
        self._check(self.http.put(f"{base}/graph", json=graph_doc, headers=self.headers))
        with _bar(len(gallery), "img", "upload", self.progress) as bar:
            for part in walk_batches(gallery, self.batch, lambda row: row.frame):
                data = {"tag": part[0].tag}
                if part[0].walk is not None:
                    data["walk"] = part[0].walk
                if part[0].frame is not None:
                    data["order"] = str(part[0].frame)
                files = [("files", (r.path.name, r.path.read_bytes(), "application/octet-stream")) for r in part]
                self._check(self.http.post(f"{base}/images", data=data, files=files, headers=self.headers))
                bar.update(len(part))
        job_id = self._check(
            self.http.post(f"{base}/train", json={"vocabulary_size": vocabulary_size}, headers=self.headers)
        )["job_id"]
        with _bar(100, "%", f"train (job {job_id})", self.progress) as bar:
            while True:
                job = self._check(self.http.get(f"/v1/jobs/{job_id}", headers=self.headers))
                bar.n = round(100 * (job.get("progress") or 0))
                bar.refresh()
                if job["state"] == "succeeded":
                    self.train_result = job.get("result") or {}
                    break
                if job["state"] == "failed":
                    raise RuntimeError(f"training job {job_id} failed: {job.get('error')}")
                time.sleep(self.poll_s)

    def index_config(self) -> dict[str, Any]:
        return {"train": self.train_result, "url": str(self.http.base_url)}

    def ask(self, rows: Sequence[ManifestRow], subsets: Sequence[Subset]) -> list[dict[str, Any]]:
        """One localize request per subset (the server extracts features each time)."""
        payload = [(row.path.name, row.path.read_bytes()) for row in rows]
        bodies = []
        for subset in subsets:
            scorer, tests = split_scorer(subset)
            if scorer in FABMAP_VARIANTS:
                raise ValueError(f"the {scorer} scorer is an in-process comparison; drop --url")
            files = [("images", (name, data, "image/jpeg")) for name, data in payload]
            started = time.perf_counter()
            body = self._check(
                self.http.post(
                    f"/v1/buildings/{self.building_id}/localize",
                    files=files,
                    data={"tests": _subset_name(tests), "scorer": scorer},
                    headers=self.headers,
                )
            )
            body.setdefault("timings_ms", {})["round_trip"] = round((time.perf_counter() - started) * 1000, 2)
            bodies.append(body)
        return bodies


# ---------------------------------------------------------------- the run


def _subsets(tests: str | None, sequence: int, scorers: str = "tfidf") -> tuple[list[Subset], Subset, bool]:
    """(subsets to ask, the headline subset, is an ablation). With several scorers the
    headline is tf-idf's; it is an ablation whenever more than one subset is asked."""
    wanted = [s.strip().lower() for s in scorers.split(",") if s.strip()]
    unknown = [s for s in wanted if s not in EVAL_SCORERS]
    if unknown or not wanted:
        raise ValueError(f"unknown scorer(s) {', '.join(unknown) or '(none)'}; choose from {', '.join(EVAL_SCORERS)}")
    if tests is not None and tests.strip().lower() == "ablation":
        plain = ablation_subsets(sequence)
    else:
        plain = [localization.parse_tests(tests, max(sequence, 1))]
    subsets = (plain if "tfidf" in wanted else []) + [
        subset for marker in (FABMAP, *FABMAP_VARIANTS) if marker in wanted for subset in fabmap_subsets(plain, marker)
    ]
    return subsets, subsets[len(plain) - 1] if "tfidf" in wanted else subsets[-1], len(subsets) > 1


def _scorer_headlines(subsets: Sequence[Subset], headline: Subset) -> dict[str, Subset]:
    """Per scorer, its fullest subset: the headline for tf-idf, the last one for FAB-MAP."""
    heads: dict[str, Subset] = {}
    for subset in subsets:
        heads[split_scorer(subset)[0]] = subset
    if split_scorer(headline)[0] == "tfidf":
        heads["tfidf"] = headline
    return heads


def _floors(graph_doc: dict[str, Any], rows: Sequence[ManifestRow]) -> dict[str, int]:
    floor_of = {n["tag"]: n["floor"] for n in graph_doc.get("nodes", []) if n.get("floor") is not None}
    for row in rows:
        if row.floor is not None:
            floor_of.setdefault(row.tag, row.floor)
    return floor_of


def _settings_meta(backend: Any) -> dict[str, Any]:
    """The settings and thresholds the in-process answers were made with."""
    settings = getattr(backend, "settings", None)
    if settings is None:
        return {}
    config = localization.localizer_config(settings)
    thresholds = config.status
    return {
        "feature_long_side": feature_config().long_side,
        "query_max_keypoints": settings.query_max_keypoints,
        "top_k": config.top_k,
        "verify_top_n": config.verify_top_n,
        "min_inliers": config.min_inliers,
        "localized_confidence": thresholds.localized_confidence,
        "localized_min_inliers": thresholds.localized_min_inliers,
        "look_alike_percentile": thresholds.look_alike_percentile,
        "unprobed_min_inliers": thresholds.unprobed_min_inliers,
        "unverified_localized_confidence": thresholds.unverified_localized_confidence,
        "not_found_confidence": thresholds.not_found_confidence,
        "cpu_workers": settings.cpu_workers,
    }


def _ask_all(
    backend: Any,
    questions: list[Question],
    distractors: list[ManifestRow],
    subsets: list[Subset],
    floor_of: dict[str, int],
    progress: bool,
) -> tuple[dict[Subset, list[Answer]], list[int]]:
    """Every question, then every distractor, asked of ``backend`` with every subset: the
    answers per subset, and each question's number of photos."""
    answers: dict[Subset, list[Answer]] = {s: [] for s in subsets}
    lengths: list[int] = []
    asked = [(q.rows, q.current) for q in questions] + [([row], None) for row in distractors]
    with _bar(len(asked), "q", f"questions x {len(subsets)} subsets", progress) as bar:
        for question_rows, current in asked:
            for subset, body in zip(subsets, backend.ask(question_rows, subsets), strict=True):
                answers[subset].append(to_answer(current, body, floor_of))
            if current is not None:
                lengths.append(len(question_rows))
            bar.update(1)
    return answers, lengths


def _extra_summaries(
    sequence: int,
    answers: dict[Subset, list[Answer]],
    lengths: list[int],
    subsets: list[Subset],
    headline: Subset,
    ablation: list[dict[str, Any]] | None,
    with_distractors: bool,
) -> dict[str, Any]:
    """The report's extra figures: of the full-length sequences (also into each ``ablation``
    item), of the distractors, and of each scorer's headline subset."""
    headline_answers = answers[headline]
    extra: dict[str, Any] = {}
    if sequence >= 2:
        in_map = [a for a in headline_answers if not a.is_distractor]
        full = [a for a, n in zip(in_map, lengths, strict=True) if n == sequence]
        extra["metrics_full_length"] = {"questions": len(full), **summarize(full)["metrics"]}
        if ablation is not None:
            for item, subset in zip(ablation, subsets, strict=True):
                chosen = [
                    a
                    for a, n in zip([a for a in answers[subset] if not a.is_distractor], lengths, strict=True)
                    if n == sequence
                ]
                item["metrics_full_length"] = summarize(chosen)["metrics"]
    if with_distractors:
        extra["distractor_summary"] = summarize(headline_answers)["distractors"]
    scorer_heads = _scorer_headlines(subsets, headline)
    if len(scorer_heads) > 1:
        extra["scorers"] = {}
        for scorer, subset in scorer_heads.items():
            summary = summarize(answers[subset])
            extra["scorers"][scorer] = {
                "tests": list(subset),
                "metrics": summary["metrics"],
                "pr_curve": summary["pr_curve"],
                "distractors": summary["distractors"],
            }
    return extra


def run_eval(options: EvalOptions, out: Callable[[str], None] = print) -> EvalResult:
    """Build the map, ask every question (every subset), write the report; see the module
    docstring. Raises ``ValueError`` for a bad protocol, sequence or manifest."""
    if options.protocol == JOURNEY:
        from app.evaluation.replay import run_journey_eval  # it builds on this module

        return run_journey_eval(options, out)
    if options.protocol not in PROTOCOLS:
        choices = ", ".join([*PROTOCOLS, JOURNEY])
        raise ValueError(f"unknown protocol {options.protocol!r}; choose from {choices}")
    started = time.perf_counter()
    commit = _git_commit()  # at the start: the code the run imports
    rows = read_manifest(options.manifest)
    split: Split = PROTOCOLS[options.protocol](rows, sequence=options.sequence)
    if not split.gallery:
        raise ValueError(f"{options.manifest}: the {options.protocol} protocol leaves no gallery image")
    questions: list[Question] = _spread(split.questions, options.limit)
    if not questions:
        raise ValueError(f"{options.manifest}: the {options.protocol} protocol gives no question")
    graph_doc = json.loads(Path(options.graph).read_text(encoding="utf-8")) if options.graph else synthesize_graph(rows)
    floor_of = _floors(graph_doc, rows)
    distractors = _distractor_rows(Path(options.distractors)) if options.distractors else []
    distractors = _spread(distractors, options.limit)
    subsets, headline, is_ablation = _subsets(options.tests, options.sequence, options.scorers)

    if options.url or options.client is not None:
        backend: Any = OverHttp(options.url, options.token, options.client, options.progress, options.batch)
    else:
        backend = InProcess(options.settings, options.progress, options.batch)
    try:
        build_started = time.perf_counter()
        backend.build(graph_doc, split.gallery, options.vocabulary_size)
        build_s = time.perf_counter() - build_started
        ask_started = time.perf_counter()
        answers, lengths = _ask_all(backend, questions, distractors, subsets, floor_of, options.progress)
        ask_s = time.perf_counter() - ask_started
        index_meta = backend.index_config()
    finally:
        backend.close()

    headline_answers = answers[headline]
    metrics = summarize(headline_answers)["metrics"]
    ablation = (
        [{"tests": list(s), "metrics": summarize(answers[s])["metrics"]} for s in subsets] if is_ablation else None
    )
    extra = _extra_summaries(options.sequence, answers, lengths, subsets, headline, ablation, bool(distractors))
    meta: dict[str, Any] = {
        "manifest": str(Path(options.manifest).resolve()),
        "protocol": options.protocol,
        "mode": "http" if isinstance(backend, OverHttp) else "in-process",
        "tests": "ablation" if is_ablation else _subset_name(headline),
        "headline_tests": _subset_name(headline),
        "sequence": options.sequence,
        "counts": {
            **split.counts(),
            "asked": len(questions),
            "distractors": len(distractors),
            "sequence_lengths": dict(sorted({n: lengths.count(n) for n in set(lengths)}.items())),
        },
        "settings": _settings_meta(backend),
        "index": index_meta,
        "seconds": {
            "build": round(build_s, 1),
            "questions": round(ask_s, 1),
            "total": round(time.perf_counter() - started, 1),
        },
        "git_commit": commit,
    }
    meta["scorers"] = options.scorers
    paths = write_report(options.out, metrics, ablation, meta, headline_answers)
    for scorer, item in extra.get("scorers", {}).items():
        from app.evaluation.plots import plot_pr

        paths[f"pr_{scorer}"] = plot_pr(item["pr_curve"], Path(options.out) / f"pr_{scorer}.png")
    if extra:
        report = json.loads(paths["json"].read_text(encoding="utf-8"))
        report.update(json.loads(json.dumps(extra, default=str, allow_nan=False)))
        paths["json"].write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    table = _table(metrics, ablation, extra, headline)
    out(table)
    out(f"report: {paths['json']}  summary: {paths['summary']}")
    return EvalResult(metrics, ablation, answers, meta, paths, table, extra)


def _table(
    metrics: dict[str, float], ablation: list[dict[str, Any]] | None, extra: dict[str, Any], headline: Subset
) -> str:
    if ablation is not None:
        rows = ablation_rows(ablation)
        present = [k for k in METRIC_KEYS if any(k in row for row in rows)]
        text = markdown_table(rows, ["tests", *present])
    else:
        text = markdown_table(
            [{"tests": " + ".join(headline) or "baseline", **metrics}],
            ["tests", *[k for k in METRIC_KEYS if k in metrics]],
        )
    full = extra.get("metrics_full_length")
    if full:
        keys = [k for k in METRIC_KEYS if k in full]
        text += f"\nQuestions with the full sequence ({full['questions']}):\n"
        text += markdown_table([{"tests": " + ".join(headline) or "baseline", **full}], ["tests", *keys])
    distractors = extra.get("distractor_summary")
    if distractors:
        text += "\nOut-of-map photos:\n"
        text += markdown_table(
            [distractors],
            [("count", "photos"), "share_not_found", "share_uncertain", ("share_localized", "localized %")],
        )
    return text
