"""Service settings, read once at start-up from ``WAYFINDER_*`` environment variables.

A bad value stops start-up with a message naming the variable (pydantic's
validation error), rather than failing on the first request.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from app.vision.features import MAX_KEYPOINTS

__all__ = ["Settings", "MULTIPART_MAX_PARTS"]


#: Parts the multipart parser (Starlette's) accepts in one request; more get 413.
MULTIPART_MAX_PARTS = 1000


class Settings(BaseSettings):
    # No inf or nan anywhere: "inf" parses as a float, and an infinite timeout or interval
    # overflows the first date computed from it.
    model_config = SettingsConfigDict(env_prefix="WAYFINDER_", extra="ignore", frozen=True, allow_inf_nan=False)

    database_url: str = "sqlite:///./wayfinder.db"
    admin_token: str | None = Field(default=None, repr=False)
    client_token: str | None = Field(default=None, repr=False)

    # Upload bounds, checked before an image is decoded.
    max_upload_bytes: int = Field(default=25 * 1024 * 1024, gt=0)
    max_request_bytes: int = Field(default=200 * 1024 * 1024, gt=0)
    max_files_per_request: int = Field(default=64, gt=0, le=MULTIPART_MAX_PARTS)
    max_image_pixels: int = Field(default=50_000_000, gt=0)

    # Fewer images than this: training is refused (409).
    min_training_images: int = Field(default=2, ge=1)

    # Tuned (700 measured no loss on ie-tower-dev; README, "Localization speed") but a setting:
    # it bounds a photo's SIFT and quantization CPU, which an operator on a slow CPU may lower.
    # A photo keeps at most this many SIFT keypoints, strongest first (0 = as many as the
    # map's images, which keep up to 2000).
    query_max_keypoints: int = Field(default=700, ge=0, le=MAX_KEYPOINTS)

    # Concurrency: at most cpu_workers localize requests compute at once and
    # max_queue_depth more wait; past that the answer is 503 with Retry-After. One
    # request's photos, and a single photo's verified candidates, are shared among
    # cpu_workers threads too (the cores one request can use alone).
    cpu_workers: int = Field(default=2, ge=1, le=64)
    max_queue_depth: int = Field(default=8, ge=0, le=1000)
    # Threads numpy's BLAS may use (0 = its own default, one a core); see app/runtime.py.
    numpy_blas_threads: int = Field(default=1, ge=0, le=64)
    # Free memory glibc keeps at each heap's top instead of returning it (MB; 0 = glibc's
    # defaults); without it every SIFT pyramid page faults again, see app/runtime.py.
    malloc_trim_threshold_mb: int = Field(default=256, ge=0, le=2047)
    # Optional per-client (address) localize rate; 0 turns it off.
    localize_rate_per_minute: float = Field(default=0.0, ge=0.0)
    localize_rate_burst: int = Field(default=10, ge=1)

    # Walk-through uploads (POST /v1/buildings/{id}/walks); the key-frame threshold and
    # video sampling rate are tuned constants (app.services.walks.KEYFRAMES).
    # A setting, not tuned: how the operator's capture clients film a ``files`` sequence
    # (1: one still a second, as ie-tower-dev's frames); it turns segment times into frame indices.
    walk_frames_fps: float = Field(default=1.0, gt=0.0, le=240.0)
    walk_max_duration_s: float = Field(default=600.0, gt=0.0, le=86_400.0)
    # Sampled video frames, or files of a sequence, per walk.
    walk_max_frames: int = Field(default=1200, gt=0, le=100_000)

    # Jobs: whether `wayfinder serve` runs them itself (off for API replicas that leave
    # them to `wayfinder worker`), the heartbeat of a running job, and after how long
    # without one a job counts as abandoned by a dead worker and is queued again.
    run_jobs: bool = True
    job_heartbeat_s: float = Field(default=5.0, gt=0.0, le=3600.0)
    job_stale_s: float = Field(default=60.0, gt=0.0, le=7 * 86_400.0)

    # Serving indexes: at most this many in memory per process (0: no bound; least
    # recently used evicted, loaded again on use), and how often a building's stored
    # serving index is checked for a newer version (another process trained it).
    max_loaded_indexes: int = Field(default=0, ge=0)
    index_poll_s: float = Field(default=2.0, ge=0.0, le=3600.0)

    # Journeys (POST /v1/buildings/{id}/journeys): deleted this long after they start.
    journey_ttl_s: float = Field(default=4 * 3600.0, gt=0.0, le=7 * 86_400.0)

    cors_origins: list[str] = Field(default_factory=list)
    log_level: str = "info"

    @field_validator("database_url")
    @classmethod
    def _known_scheme(cls, value: str) -> str:
        from sqlalchemy.engine import make_url
        from sqlalchemy.exc import ArgumentError

        try:
            url = make_url(value)
        except ArgumentError:
            raise ValueError(
                "WAYFINDER_DATABASE_URL is not a database URL; give sqlite:///path/to/file.db "
                "or postgresql+psycopg://user:password@host/database"
            ) from None
        backend = url.get_backend_name()
        if backend not in ("sqlite", "postgresql"):
            raise ValueError("WAYFINDER_DATABASE_URL must be a sqlite:// or postgresql:// URL")
        if backend == "sqlite" and url.database and url.database != ":memory:" and not url.query.get("uri"):
            # SQLite creates the file, not its folder. A read-only folder is left alone: the
            # service then serves what it holds and answers writes 503.
            folder = Path(url.database).expanduser().absolute().parent
            if not folder.is_dir():
                raise ValueError(f"WAYFINDER_DATABASE_URL: the SQLite file's folder {folder} does not exist")
        return value

    @field_validator("log_level")
    @classmethod
    def _known_level(cls, value: str) -> str:
        if value.lower() not in {"critical", "error", "warning", "info", "debug"}:
            raise ValueError("WAYFINDER_LOG_LEVEL must be one of critical, error, warning, info, debug")
        return value.lower()

    @model_validator(mode="after")
    def _consistent_thresholds(self) -> Settings:
        if self.job_stale_s <= 2 * self.job_heartbeat_s:
            raise ValueError("WAYFINDER_JOB_STALE_S must exceed twice WAYFINDER_JOB_HEARTBEAT_S")
        return self
