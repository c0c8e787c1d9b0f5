"""SQLAlchemy 2 tables. The schema itself is created only by the Alembic migrations."""

from app.models.audit import AuditLog
from app.models.base import Base, utcnow
from app.models.building import Building
from app.models.graph import VIA_VALUES, Edge, Node
from app.models.image import MAX_WALK_ORDER, Image, ImageFeatures
from app.models.index import MapIndexRecord, Vocabulary
from app.models.job import JOB_STATES, Job
from app.models.journey import JOURNEY_STATES, Journey
from app.models.walk import WALK_MODES, WALK_SOURCES, WALK_STATES, Walk, WalkKeyframe, WalkUpload

__all__ = [
    "Base",
    "utcnow",
    "Building",
    "Node",
    "Edge",
    "VIA_VALUES",
    "Image",
    "ImageFeatures",
    "MAX_WALK_ORDER",
    "Vocabulary",
    "MapIndexRecord",
    "Job",
    "JOB_STATES",
    "AuditLog",
    "Journey",
    "JOURNEY_STATES",
    "Walk",
    "WalkUpload",
    "WalkKeyframe",
    "WALK_STATES",
    "WALK_MODES",
    "WALK_SOURCES",
]
