from __future__ import annotations

from fastapi import APIRouter

from app.deps import RegistryDep

router = APIRouter(tags=["health"])


@router.get("/health")
async def health(registry: RegistryDep) -> dict[str, object]:
    """Liveness: answers at once, without touching the database. Needs no token.

    `status` is `ok`, or `degraded` (still 200) with `unavailable_buildings` naming the buildings
    whose stored index could not be loaded; `GET /v1/buildings/{building_id}` says why."""
    unavailable = registry.unavailable_ids()
    return {"status": "degraded" if unavailable else "ok", "unavailable_buildings": unavailable}
