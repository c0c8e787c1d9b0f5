from __future__ import annotations

from fastapi import APIRouter

from app.deps import RegistryDep

router = APIRouter(tags=["health"])


@router.get("/health")
async def health(registry: RegistryDep) -> dict[str, object]:
    """Liveness: answers at once, touches neither the database nor the CPU pool.

    ``degraded`` (still 200) names the buildings whose stored index could not be
    loaded; the reasons are on the admin route ``GET /v1/buildings/{id}``, not here,
    because this route needs no token.
    """
    unavailable = registry.unavailable_ids()
    return {"status": "degraded" if unavailable else "ok", "unavailable_buildings": unavailable}
