"""Server mode (``--url``): the admin HTTP API of a running server, with the admin token."""

from __future__ import annotations

import os
import sys
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, Any

from app.cli.common import CliError, follow_job, progress_bar
from app.client import checked, connect

if TYPE_CHECKING:
    from app.cli.inputs import WalkInputs
    from app.evaluation.manifest import ManifestRow
    from app.schemas.graph import GraphIn

__all__ = ["RemoteBackend", "admin_token"]


def admin_token(token: str | None) -> str:
    """``--token``, else ``$WAYFINDER_ADMIN_TOKEN``; a ``CliError`` when neither is given."""
    token = token or os.environ.get("WAYFINDER_ADMIN_TOKEN")
    if not token:
        raise CliError("--url needs --token or WAYFINDER_ADMIN_TOKEN")
    return token


class RemoteBackend:
    """The admin HTTP API of a running server; the methods of ``LocalBackend``."""

    def __init__(self, url: str, token: str | None) -> None:
        self.http = connect(url, admin_token(token))

    def close(self) -> None:
        self.http.close()

    def check(self, response) -> Any:
        """The JSON body of ``response``, or ``HttpError`` for an error answer."""
        return checked(response)

    def _named(self, name: str) -> int | None:
        for building in self.check(self.http.get("/v1/buildings"))["buildings"]:
            if building["name"] == name:
                return building["id"]
        return None

    def building(self, ref: str, create: bool) -> int:
        if ref.isascii() and ref.isdigit():  # as LocalBackend.building
            response = self.http.get(f"/v1/buildings/{ref}")
            if response.status_code == 404 and (named := self._named(ref)) is not None:
                return named
            return self.check(response)["id"]
        if (named := self._named(ref)) is not None:
            return named
        if not create:
            raise CliError(f"no building named {ref!r}")
        building = self.check(self.http.post("/v1/buildings", json={"name": ref}))
        print(f"created building {building['id']} ({ref})", file=sys.stderr)
        return building["id"]

    def put_graph(self, building_id: int, body: GraphIn) -> None:
        document = body.model_dump(mode="json", by_alias=True)
        self.check(self.http.put(f"/v1/buildings/{building_id}/graph", json=document))

    def tags(self, building_id: int) -> set[str]:
        return {node["tag"] for node in self.check(self.http.get(f"/v1/buildings/{building_id}/graph"))["nodes"]}

    def upload(self, building_id: int, rows: list[ManifestRow], pool: ThreadPoolExecutor) -> list[bool]:
        first = rows[0]
        data: dict[str, str] = {"tag": first.tag}
        if first.walk is not None:
            data["walk"] = first.walk
        if first.frame is not None:
            data["order"] = str(first.frame)
        files = [("files", (r.path.name, r.path.read_bytes(), "application/octet-stream")) for r in rows]
        body = self.check(self.http.post(f"/v1/buildings/{building_id}/images", data=data, files=files))
        return [image["duplicate"] for image in body["images"]]

    def train(self, building_id: int, vocabulary_size: int | None, mode: str = "full") -> dict:
        body: dict[str, Any] = {"mode": mode} if mode != "full" else {"vocabulary_size": vocabulary_size}
        job_id = self.check(self.http.post(f"/v1/buildings/{building_id}/train", json=body))["job_id"]
        return self.follow_job(job_id, f"training (job {job_id})", f"training job {job_id}", 1.0)

    def walk(self, building_id: int, inputs: WalkInputs) -> dict:
        """POST the walk and follow its job; its result."""
        data: dict[str, str] = {}
        for key, value in (
            ("tag", inputs.tag),
            ("segments", inputs.segments),
            ("walk", inputs.name),
            ("learn", "propose" if inputs.propose else None),
            ("steps", None if inputs.steps is None else str(inputs.steps)),
            ("step_length_m", None if inputs.step_length_m is None else str(inputs.step_length_m)),
        ):
            if value is not None:
                data[key] = value
        parts = (
            [("video", (inputs.video[0], inputs.video[1], "application/octet-stream"))]
            if inputs.video
            else [("files", (name, content, "application/octet-stream")) for name, content in inputs.frames or []]
        )
        created = self.check(self.http.post(f"/v1/buildings/{building_id}/walks", data=data, files=parts))
        job_id, walk_id = created["job_id"], created["walk_id"]
        return self.follow_job(job_id, f"walk {walk_id} (job {job_id})", f"walk job {job_id}", 0.5)

    def coverage(self, building_id: int, params: dict[str, int]) -> dict:
        return self.check(self.http.get(f"/v1/buildings/{building_id}/coverage", params=params))

    def follow_job(self, job_id: int, label: str, name: str, poll_s: float) -> dict:
        """Follow a job under a progress bar ``label``; see ``follow_job``."""
        with progress_bar(100, "%", label) as bar:
            return follow_job(lambda: self.check(self.http.get(f"/v1/jobs/{job_id}")), bar, name, poll_s)
