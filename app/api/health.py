from __future__ import annotations

from fastapi import APIRouter

router = APIRouter(tags=["health"])


@router.get("/health")
async def health() -> dict[str, str]:
    """Liveness: answers at once, touches neither the database nor the CPU pool."""
    return {"status": "ok"}
