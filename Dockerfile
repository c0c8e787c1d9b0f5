# The base is any Debian-like image with Python 3.11 and its venv module; the default
# comes from Docker Hub, deploy/bases/build.sh makes a stand-in from Debian's packages.
# Needs BuildKit (RUN --mount): docker-compose 1.x uses it with COMPOSE_DOCKER_CLI_BUILD=1 DOCKER_BUILDKIT=1.
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS build
# An index other than PyPI, if the builder's pip uses one.
ARG PIP_INDEX_URL=
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python3 -m venv /opt/venv
WORKDIR /src
# Dependencies first, from pyproject.toml alone, so a change to the code reuses this layer.
# A CA bundle for pip can be passed as the BuildKit secret pip_ca (a TLS-inspecting proxy).
COPY pyproject.toml ./
RUN --mount=type=secret,id=pip_ca \
    if [ -s /run/secrets/pip_ca ]; then export PIP_CERT=/run/secrets/pip_ca; fi \
    && /opt/venv/bin/python -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; \
print('\n'.join(p['dependencies'] + p['optional-dependencies']['postgres']))" > requirements.txt \
    && /opt/venv/bin/pip install ${PIP_INDEX_URL:+--index-url "$PIP_INDEX_URL"} -r requirements.txt
COPY README.md ./
COPY migrations ./migrations
COPY app ./app
RUN --mount=type=secret,id=pip_ca \
    if [ -s /run/secrets/pip_ca ]; then export PIP_CERT=/run/secrets/pip_ca; fi \
    && /opt/venv/bin/pip install ${PIP_INDEX_URL:+--index-url "$PIP_INDEX_URL"} --no-deps . \
    && /opt/venv/bin/pip uninstall -y -q pip setuptools \
    && find /opt/venv/lib -depth -type d -name tests -path "*/site-packages/*" -exec rm -rf {} +

FROM ${BASE_IMAGE}
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/venv/bin:$PATH \
    WAYFINDER_DATABASE_URL=sqlite:////data/wayfinder.db
RUN useradd --system --uid 10001 --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin wayfinder \
    && mkdir -p /data && chown wayfinder /data
COPY --from=build /opt/venv /opt/venv
USER 10001
WORKDIR /data
VOLUME ["/data"]
EXPOSE 8000
# Liveness of `wayfinder serve` on its default port; docker-compose.yml turns it off for the worker.
HEALTHCHECK --interval=10s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=4)"]
CMD ["wayfinder", "serve", "--host", "0.0.0.0", "--port", "8000"]
