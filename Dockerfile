FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    WAYFINDER_DATABASE_URL=sqlite:////data/wayfinder.db

WORKDIR /srv/wayfinder
COPY pyproject.toml README.md ./
COPY app ./app
COPY migrations ./migrations
RUN pip install ".[postgres]" \
    && useradd --system --uid 10001 --home /srv/wayfinder wayfinder \
    && mkdir -p /data && chown wayfinder /data

USER wayfinder
VOLUME ["/data"]
EXPOSE 8000
CMD ["wayfinder", "serve", "--host", "0.0.0.0", "--port", "8000"]
