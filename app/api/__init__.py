"""Thin routers: parse the request, call a service, shape the answer.

``ROUTERS`` is the list ``app.main.create_app`` mounts, in this order.
"""

from app.api import archive, buildings, coverage, directory, health, images, jobs, journeys, localize, walks

ROUTERS = [
    health.router,
    directory.router,
    buildings.router,
    images.router,
    jobs.router,
    localize.router,
    journeys.router,
    coverage.router,
    archive.router,
    walks.router,
]

__all__ = ["ROUTERS"]
