"""A short schemathesis fuzz of every route of the in-process app: no server errors, answers
as documented, and nothing internal (tracebacks, file paths) in any answer.

The app runs on a real migrated SQLite file holding a small trained building; schema hooks swap
about half of the generated ids for that building's (and its images', and its training job's), so
the cases get past "unknown building" into the routes' own handling. The fuzzed app refuses
training (``min_training_images`` far above the map's size): the route is still exercised up to
its 409, without k-means in the test. ``bench/fuzz.py`` is the long run against a live server.
"""

from __future__ import annotations

import copy
import re
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import response_schema_conformance

from app.main import create_app
from tests.conftest import build_trained
from tests.utils import scenes
from tests.utils.openapi import files_as_files

# About this many cases in all, shared evenly by the operations (more routes: fewer cases each).
TARGET_CASES = 200

# What must never reach a client: a Python traceback, a source file, a filesystem path of the
# server, or the text of an internal exception.
LEAKS = re.compile(
    r"Traceback \(most recent call last\)|File \"[^\"]+\", line \d+|site-packages|/work/|/tmp/|/home/|"
    r"sqlalchemy|sqlite3\.|OverflowError|IntegrityError|KeyError|TypeError|AttributeError",
    re.IGNORECASE,
)


@pytest.fixture
def seeded(settings_factory, make_client, admin_headers) -> dict[str, Any]:
    with make_client(settings_factory()) as client:
        building_id, info = build_trained(client, admin_headers)
        extra = client.post(
            f"/v1/buildings/{building_id}/images",
            headers=admin_headers,
            data={"tag": info.tags[0]},
            files=[
                (
                    "files",
                    ("extra.jpg", scenes.encode_jpeg(scenes.view(info.textures[info.tags[0]], 99)[0]), "image/jpeg"),
                )
            ],
        ).json()["images"][0]["id"]
        spare = client.post("/v1/buildings", json={"name": "Spare"}, headers=admin_headers).json()["id"]
    jpeg = scenes.encode_jpeg(scenes.view(info.textures[info.tags[1]], 7)[0])
    return {
        "building": building_id,
        "spare": spare,
        "image": info.images[info.tags[0]][0],
        "extra": extra,
        "job": info.job["id"],
        "tags": info.tags,
        "jpeg": jpeg,
    }


@pytest.fixture
def fuzz_schema(seeded, settings_factory):
    jpeg = seeded["jpeg"]
    app = create_app(settings_factory(min_training_images=10_000))
    schema = schemathesis.openapi.from_dict(files_as_files(copy.deepcopy(app.openapi())))
    schema.app = app  # calls go to the app in-process (ASGI), its lifespan run by schemathesis

    @schema.hook
    def flatmap_path_parameters(context, path_parameters: Any):
        if not isinstance(path_parameters, dict):
            return st.just(path_parameters)
        operation = context.operation
        real = dict(path_parameters)
        deleting = operation is not None and operation.method.upper() == "DELETE"
        if "building_id" in real:
            # Only the spare building may be deleted: the trained one serves the rest of the run.
            building_delete = deleting and operation.path == "/v1/buildings/{building_id}"
            real["building_id"] = seeded["spare"] if building_delete else seeded["building"]
        if "image_id" in real:
            real["image_id"] = seeded["extra"] if deleting else seeded["image"]
        if "job_id" in real:
            real["job_id"] = seeded["job"]
        return st.sampled_from([path_parameters, real])

    @schema.hook
    def flatmap_query(context, query: Any):
        if context.operation is None or not context.operation.path.endswith("/route") or not isinstance(query, dict):
            return st.just(query)
        return st.sampled_from([query, {**query, "from": seeded["tags"][0], "to": seeded["tags"][-1]}])

    @schema.hook
    def flatmap_body(context, body: Any):
        operation = context.operation
        if operation is None or not isinstance(body, dict):
            return st.just(body)
        variants = [body]
        if operation.path.endswith("/localize"):
            variants += [
                {**body, key: [jpeg] if key == "images" else jpeg} for key in ("images", "image") if key in body
            ]
        elif operation.path.endswith("/images") and "files" in body:
            variants.append({**body, "files": [jpeg], "tag": seeded["tags"][1]})
        return st.sampled_from(variants)

    return schema


def _strategy(operation) -> st.SearchStrategy:
    """Valid and invalid cases of ``operation`` (only valid ones where nothing can be made invalid)."""
    strategies = [operation.as_strategy(generation_mode=GenerationMode.POSITIVE)]
    try:
        negative = operation.as_strategy(generation_mode=GenerationMode.NEGATIVE)
        negative.validate()
        strategies.append(negative)
    except Exception:  # e.g. GET /health: no parameter to get wrong
        pass
    return st.one_of(strategies)


# Schemathesis's own pytest integration (schema.parametrize) does not run under pytest 9.2 (it
# sets Function._nodeid), so each operation's cases are drawn from its strategy with Hypothesis.
@pytest.mark.timeout(240)
def test_fuzz_no_server_error(fuzz_schema, seeded, admin_headers):
    failures: list[str] = []
    calls: list[tuple[str, int]] = []
    operations = [result.ok() for result in fuzz_schema.get_all_operations()]
    assert len(operations) >= 16
    max_examples = max(4, round(TARGET_CASES / len(operations)))
    for operation in operations:

        @settings(
            max_examples=max_examples,
            deadline=None,
            derandomize=True,
            database=None,
            suppress_health_check=list(HealthCheck),
            phases=[Phase.explicit, Phase.generate],
        )
        @given(case=_strategy(operation))
        def fuzz(case) -> None:
            params = case.path_parameters
            if (
                case.operation.method.upper() == "DELETE"
                and case.operation.path == "/v1/buildings/{building_id}"
                and params
                and str(params.get("building_id")) == str(seeded["building"])
            ):
                # The trained building must serve the rest of the run.
                params["building_id"] = seeded["spare"]
            response = case.call(headers=admin_headers)
            calls.append((operation.label, response.status_code))
            case.validate_response(
                response, checks=[not_a_server_error, response_schema_conformance], headers=admin_headers
            )
            # Schemathesis's response headers are lists of values.
            if any(v.startswith("application/json") for v in response.headers.get("content-type", [])):
                leak = LEAKS.search(response.text)
                assert leak is None, f"{response.status_code} leaks {leak.group(0)!r}: {response.text[:500]}"

        try:
            fuzz()
        except (Exception, BaseExceptionGroup) as exc:  # every operation's failure, reported together
            failures.append(f"{operation.label}: {exc}")
    assert not failures, "\n\n".join(failures)
    documented = {
        f"{method.upper()} {path}" for path, item in fuzz_schema.raw_schema["paths"].items() for method in item
    }
    assert documented <= {label for label, _ in calls}, sorted(documented - {label for label, _ in calls})
    by_operation: dict[str, set[int]] = {}
    for label, status in calls:
        by_operation.setdefault(label, set()).add(status)
    print(
        f"fuzzed {len(calls)} cases over {len(operations)} operations:",
        "; ".join(f"{label} {sorted(statuses)}" for label, statuses in by_operation.items()),
    )
    assert 150 <= len(calls) <= 400, len(calls)
