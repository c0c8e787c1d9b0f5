"""Fuzz the live server with schemathesis: no request may get a server error (5xx).

    python -m bench.fuzz [--max-examples 80] [--seed 6] [--max-time 1200] [--out fuzz-report] [--json PATH]

Starts ``wayfinder serve`` on a free port of 127.0.0.1 with a temporary SQLite file (serve
migrates it) and a fresh admin token, seeds it over HTTP with a small trained building made of
synthetic images (so ``{building_id}``, ``{image_id}`` and ``{job_id}`` have real values to hit),
then runs ``st run`` against the server's own ``/openapi.json`` with the admin token. Every
operation is covered; ``--max-examples`` is per operation and per phase, so the total is well
over 1000 requests at the default. Prints the number of requests (cases) sent and the server
errors and check failures, and exits non-zero on any server error, failed check or hang.

This module is also the schemathesis hooks module of that run (``SCHEMATHESIS_HOOKS=bench.fuzz``): the
hooks below swap some generated path parameters for the seeded ids, and some uploaded file
contents for a real JPEG, because random integers and random bytes almost never reach past the
404 of an unknown building or the 422 of an undecodable image.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.common import ROOT, add_json_argument, stop_server, wait_healthy, wayfinder, write_json

HOOKS_MODULE = "bench.fuzz"
IDS_ENV = "WAYFINDER_FUZZ_IDS"  # JSON written by the seeding step, read by the hooks


# ---------------------------------------------------------------- schemathesis hooks (in the `st` process)


def _register_hooks() -> None:
    import schemathesis
    from hypothesis import strategies as st

    from tests.utils.openapi import files_as_files

    seeded: dict[str, Any] = json.loads(os.environ[IDS_ENV])
    jpeg = Path(seeded["jpeg"]).read_bytes()

    @schemathesis.hook
    def before_load_schema(context, raw_schema: dict[str, Any]) -> None:
        files_as_files(raw_schema)

    @schemathesis.hook
    def flatmap_path_parameters(context, path_parameters: dict[str, Any]):
        if not isinstance(path_parameters, dict):
            return st.just(path_parameters)
        operation = context.operation
        method, path = (operation.method.upper(), operation.path) if operation is not None else ("", "")
        real = dict(path_parameters)
        if "building_id" in real:
            # Deleting the trained building would turn the rest of the run into 404s: the DELETE
            # of a building only ever hits the spare one.
            deleting_building = method == "DELETE" and path == "/v1/buildings/{building_id}"
            real["building_id"] = seeded["spare_building"] if deleting_building else seeded["building"]
        if "image_id" in real:
            # The serving index protects its own images (409); the extra image can really be deleted.
            real["image_id"] = seeded["extra_image"] if method == "DELETE" else seeded["image"]
        if "job_id" in real:
            real["job_id"] = seeded["job"]
        return st.sampled_from([path_parameters, real])

    @schemathesis.hook
    def flatmap_body(context, body: Any):
        operation = context.operation
        if operation is None or not isinstance(body, dict):
            return st.just(body)
        variants = [body]
        if operation.path.endswith("/localize"):
            if "images" in body:
                variants.append({**body, "images": [jpeg]})
            if "image" in body:
                variants.append({**body, "image": jpeg})
        elif operation.path.endswith("/images") and operation.method.upper() == "POST" and "files" in body:
            variants.append({**body, "files": [jpeg], "tag": seeded["tag"]})
        return st.sampled_from(variants)

    @schemathesis.hook
    def flatmap_query(context, query: Any):
        operation = context.operation
        if operation is None or not operation.path.endswith("/route") or not isinstance(query, dict):
            return st.just(query)
        # Random tags are all unknown (404); real ones reach the routing and its answers.
        return st.sampled_from(
            [query, {**query, "from": seeded["tag"], "to": seeded["other_tag"]}, {**query, "from": seeded["tag"]}]
        )

    @schemathesis.hook
    def before_call(context, case, kwargs: dict[str, Any]) -> None:
        # The coverage and stateful phases make their own ids (small numbers such as 1 come up
        # on purpose): the trained building must survive the whole run all the same.
        params = case.path_parameters
        if (
            case.operation.method.upper() == "DELETE"
            and case.operation.path == "/v1/buildings/{building_id}"
            and params
            and str(params.get("building_id")) == str(seeded["building"])
        ):
            params["building_id"] = seeded["spare_building"]


if os.environ.get(IDS_ENV) and os.environ.get("SCHEMATHESIS_HOOKS") == HOOKS_MODULE:
    _register_hooks()


# ---------------------------------------------------------------- the run (in this process)


def _st() -> list[str]:
    script = Path(sys.executable).with_name("st")
    return [str(script)] if script.exists() else [sys.executable, "-m", "schemathesis.cli"]


def seed(url: str, token: str, workdir: Path) -> dict[str, Any]:
    """A trained building of 3 synthetic places (2 views each, 50 words), one extra image
    outside its index, and a spare empty building; returns the ids for the hooks."""
    import httpx

    from tests.utils import scenes

    headers = {"Authorization": f"Bearer {token}"}
    with httpx.Client(base_url=url, headers=headers, timeout=120) as http:

        def ok(response: httpx.Response, status: int) -> dict[str, Any]:
            if response.status_code != status:
                raise SystemExit(
                    f"seeding failed: {response.request.method} {response.request.url} -> "
                    f"{response.status_code} {response.text}"
                )
            return response.json() if response.content else {}

        building = ok(http.post("/v1/buildings", json={"name": "Fuzz Tower"}), 201)["id"]
        spare = ok(http.post("/v1/buildings", json={"name": "Fuzz Spare"}), 201)["id"]
        tags = [f"place-{i}" for i in range(3)]
        graph = {
            "nodes": [{"tag": t, "name": t.replace("-", " ").title(), "floor": 0} for t in tags],
            "edges": [{"from": a, "to": b, "steps": 10} for a, b in zip(tags, tags[1:])],
        }
        ok(http.put(f"/v1/buildings/{building}/graph", json=graph), 200)
        image_ids: list[int] = []
        for p, tag in enumerate(tags):
            texture = scenes.place_texture(100 + p)
            files = [
                ("files", (f"{tag}-{i}.jpg", scenes.encode_jpeg(view), "image/jpeg"))
                for i, view in enumerate(scenes.sequence(texture, 1000 * (p + 1), 2))
            ]
            body = ok(
                http.post(
                    f"/v1/buildings/{building}/images",
                    files=files,
                    data={"tag": tag, "walk": f"walk-{p}", "order": "1"},
                ),
                201,
            )
            image_ids += [image["id"] for image in body["images"]]
        job = ok(http.post(f"/v1/buildings/{building}/train", json={"vocabulary_size": 50}), 202)["job_id"]
        deadline = time.monotonic() + 300
        while True:
            state = ok(http.get(f"/v1/jobs/{job}"), 200)
            if state["state"] in ("succeeded", "failed"):
                break
            if time.monotonic() > deadline:
                raise SystemExit(f"training job {job} did not finish: {state}")
            time.sleep(0.2)
        if state["state"] != "succeeded":
            raise SystemExit(f"training failed: {state}")
        query = scenes.encode_jpeg(scenes.view(scenes.place_texture(100), 4242)[0])
        extra = ok(
            http.post(
                f"/v1/buildings/{building}/images",
                files=[("files", ("extra.jpg", query, "image/jpeg"))],
                data={"tag": tags[0]},
            ),
            201,
        )
    jpeg = workdir / "query.jpg"
    jpeg.write_bytes(scenes.encode_jpeg(scenes.view(scenes.place_texture(101), 777)[0]))
    return {
        "building": building,
        "spare_building": spare,
        "image": image_ids[0],
        "extra_image": extra["images"][0]["id"],
        "job": job,
        "tag": tags[0],
        "other_tag": tags[-1],
        "jpeg": str(jpeg),
    }


def summarise_har(path: Path) -> tuple[int, list[dict[str, Any]]]:
    """(requests sent, the entries answered with 5xx)."""
    entries = json.loads(path.read_text())["log"]["entries"]
    errors = [e for e in entries if int(e["response"]["status"]) >= 500]
    return len(entries), errors


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--max-examples", type=int, default=80, help="per operation and phase (default 80)")
    parser.add_argument("--seed", type=int, default=6)
    # Not st's --max-time: that one makes fuzzing repeat until the time is spent.
    parser.add_argument(
        "--max-time",
        type=int,
        default=1200,
        help="stop (and fail) if schemathesis runs longer than this (default 1200 s)",
    )
    parser.add_argument("--checks", default="not_a_server_error,response_schema_conformance")
    parser.add_argument("--phases", default="examples,coverage,fuzzing,stateful")
    parser.add_argument(
        "--out", type=Path, default=Path("fuzz-report"), help="folder for the HAR, the JSON report and the server log"
    )
    add_json_argument(parser)
    args = parser.parse_args(argv)
    # Here, not at the top: `st` imports this module as its hooks module too.
    from tests.utils.live import free_port

    args.out.mkdir(parents=True, exist_ok=True)
    workdir = Path(tempfile.mkdtemp(prefix="wayfinder-fuzz-"))
    token = secrets.token_urlsafe(24)
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    env = {
        **os.environ,
        "WAYFINDER_DATABASE_URL": f"sqlite:///{workdir / 'fuzz.db'}",
        "WAYFINDER_ADMIN_TOKEN": token,
        "WAYFINDER_LOG_LEVEL": "warning",
    }
    env.pop("WAYFINDER_CLIENT_TOKEN", None)
    server_log = args.out / "server.log"
    started = time.monotonic()
    with server_log.open("wb") as log:
        server = subprocess.Popen(
            [*wayfinder(), "serve", "--host", "127.0.0.1", "--port", str(port)],
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            cwd=ROOT,
        )
        try:
            wait_healthy(url, server, timeout_s=120.0)
            ids = seed(url, token, workdir)
            print(f"seeded {url}: {ids} ({time.monotonic() - started:.1f}s)", flush=True)
            har = args.out / "fuzz.har"
            har.unlink(missing_ok=True)
            command = [
                *_st(),
                "run",
                f"{url}/openapi.json",
                "--header",
                f"Authorization: Bearer {token}",
                "--checks",
                args.checks,
                "--phases",
                args.phases,
                "--max-examples",
                str(args.max_examples),
                "--seed",
                str(args.seed),
                "--workers",
                "1",
                # A request over this is a hang, reported as a failure rather than waited for.
                "--request-timeout",
                "30",
                "--suppress-health-check",
                "all",
                "--no-color",
                "--report",
                "har,junit",
                "--report-dir",
                str(args.out),
                "--report-har-path",
                str(har),
            ]
            st_env = {
                **env,
                "SCHEMATHESIS_HOOKS": HOOKS_MODULE,
                IDS_ENV: json.dumps(ids),
                "PYTHONPATH": str(ROOT),
            }
            fuzz_started = time.monotonic()
            try:
                run = subprocess.run(
                    command, env=st_env, cwd=ROOT, timeout=args.max_time, capture_output=True, text=True
                )
            except subprocess.TimeoutExpired:
                print("schemathesis did not stop in time", file=sys.stderr)
                return 3
            fuzz_seconds = time.monotonic() - fuzz_started
            (args.out / "st-output.txt").write_text(run.stdout + run.stderr)
            tail = run.stdout.strip().splitlines()[-40:]
            print("\n".join(tail))
            if run.returncode not in (0, 1) or not har.exists():
                print(run.stderr[-3000:], file=sys.stderr)
                print(f"schemathesis exited with {run.returncode}", file=sys.stderr)
                return 3
            cases, errors = summarise_har(har)
        finally:
            stop_server(server)
            shutil.rmtree(workdir, ignore_errors=True)
    for entry in errors[:20]:
        print(f"  5xx: {entry['request']['method']} {entry['request']['url']} -> {entry['response']['status']}")
    total_s = time.monotonic() - started
    write_json(
        args.json,
        "fuzz",
        {
            "cases": cases,
            "server_errors": len(errors),
            "server_error_requests": [
                {"method": e["request"]["method"], "url": e["request"]["url"], "status": e["response"]["status"]}
                for e in errors
            ],
            "schemathesis_exit": run.returncode,
            "fuzzing_s": fuzz_seconds,
            "total_s": total_s,
            "max_examples": args.max_examples,
            "seed": args.seed,
            "reports": str(args.out),
        },
    )
    print(
        f"cases: {cases} requests; server errors (5xx): {len(errors)}; schemathesis exit: {run.returncode} "
        f"({'check failures' if run.returncode else 'no check failures'}); fuzzing {fuzz_seconds:.0f}s, "
        f"total {total_s:.0f}s; reports in {args.out}"
    )
    if errors:
        return 1
    # Other failed checks (e.g. a response off its documented schema) fail the run too, distinctly.
    return 2 if run.returncode != 0 else 0


if __name__ == "__main__":
    raise SystemExit(main())
