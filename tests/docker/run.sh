#!/usr/bin/env bash
# Builds the image and runs docker-compose.yml's stacks for real, on this machine only:
#   1. Docker (Debian's docker.io, docker-compose, debootstrap) installed when missing,
#      dockerd started when none runs; skipped (exit 0) when neither can be done.
#   2. Stand-ins for the bases from Debian's packages (deploy/bases/build.sh; kept between runs).
#   3. The image built; its size, user and health check reported.
#   4. The default profile (SQLite): healthy, a building made, kept across a restart.
#   5. The cluster profile (PostgreSQL, migrate, 2 replicas behind nginx, 1 worker): a building
#      imported and trained through the proxy, localized through both replicas, the worker
#      killed mid-training and the job finished by its restart, the stack taken down and
#      brought back up with the same data and answers.
# Ports are published on 127.0.0.1 only. Every wait is bounded; the stacks, their volumes
# and a dockerd this script started are removed on exit, whatever the outcome.
# The traffic is tests/docker/scenario.py, run with WAYFINDER_TEST_PYTHON (default .venv/bin/python).
set -euo pipefail
cd "$(dirname "$0")/../.."
root=$PWD
py="${WAYFINDER_TEST_PYTHON:-$root/.venv/bin/python}"
# Debian's client, of the daemon's own version, before any other docker on PATH.
export PATH="/usr/sbin:/usr/bin:$PATH"

log() { echo "[docker-test +${SECONDS}s] $*"; }
skip() {
    echo "[docker-test] SKIPPED: $*"
    exit 0
}

if ! command -v dockerd >/dev/null || ! command -v docker-compose >/dev/null || ! command -v debootstrap >/dev/null; then
    if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
        skip "Docker is not installed, and installing it needs root and apt-get"
    fi
    log "installing docker.io, docker-compose and debootstrap"
    if ! { timeout 600 apt-get update -qq && DEBIAN_FRONTEND=noninteractive timeout 900 \
        apt-get install -y -qq --no-install-recommends docker.io docker-compose debootstrap; } >/dev/null 2>&1; then
        skip "apt-get could not install docker.io, docker-compose and debootstrap"
    fi
fi

work=$(mktemp -d /var/tmp/wayfinder-docker-test.XXXXXX)
dockerd_pid=""
made_bridge=""
projects=()
status=1

compose() {
    local project=$1
    shift
    timeout 900 docker-compose -p "$project" -f docker-compose.yml -f tests/docker/compose.test.yml "$@"
}

cleanup() {
    local rc=$?
    set +e
    trap - EXIT INT TERM
    for project in "${projects[@]}"; do
        if [ "$status" != 0 ]; then
            echo "----- logs of $project -----"
            compose "$project" --profile cluster logs --no-color --tail 60 2>&1 | tail -n 300
        fi
        compose "$project" --profile cluster --profile postgres down -v --remove-orphans --timeout 20 >/dev/null 2>&1
    done
    if [ -n "$dockerd_pid" ]; then
        kill -TERM "$dockerd_pid" 2>/dev/null
        for _ in $(seq 60); do kill -0 "$dockerd_pid" 2>/dev/null || break; sleep 0.5; done
        kill -KILL "$dockerd_pid" 2>/dev/null
        [ "$status" = 0 ] || tail -n 20 "$work/dockerd.log"
        # The bridge outlives the daemon that made it.
        [ -z "$made_bridge" ] || ip link delete docker0 2>/dev/null
    fi
    rm -rf "$work"
    exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

if ! timeout 20 docker info >/dev/null 2>&1; then
    log "starting dockerd"
    ip link show docker0 >/dev/null 2>&1 || made_bridge=1
    dockerd >"$work/dockerd.log" 2>&1 &
    dockerd_pid=$!
    for _ in $(seq 60); do
        timeout 5 docker info >/dev/null 2>&1 && break
        kill -0 "$dockerd_pid" 2>/dev/null || break
        sleep 1
    done
    if ! timeout 5 docker info >/dev/null 2>&1; then
        tail -n 20 "$work/dockerd.log"
        status=0
        skip "dockerd could not be started"
    fi
fi
docker info --format 'dockerd {{.ServerVersion}}, {{.Driver}}, cgroup v{{.CgroupVersion}}' || true

# wait_healthy CONTAINER SECONDS: until the image's HEALTHCHECK passes.
wait_healthy() {
    local state=""
    for _ in $(seq "$2"); do
        state=$(docker inspect -f '{{.State.Health.Status}}' "$1")
        [ "$state" = healthy ] && return 0
        sleep 1
    done
    echo "container $1 is $state after $2 s" >&2
    return 1
}

# wait_http URL SECONDS: until GET URL answers 200.
wait_http() {
    for _ in $(seq "$2"); do
        curl -fsS -m 5 -o /dev/null "$1" 2>/dev/null && return 0
        sleep 1
    done
    echo "$1 did not answer in $2 s" >&2
    return 1
}

scenario() { PYTHONPATH="$root" timeout 1200 "$py" -m tests.docker.scenario "$@"; }

log "stand-in base images"
bases=$(timeout 1500 bash deploy/bases/build.sh)
eval "$bases"
export WAYFINDER_BASE_IMAGE POSTGRES_IMAGE NGINX_IMAGE

# pip inside the build uses the builder's CA bundle (for a TLS-inspecting proxy) and its index.
ca="${PIP_CERT:-$("$py" -m pip config get global.cert 2>/dev/null || true)}"
[ -s "$ca" ] || ca=/etc/ssl/certs/ca-certificates.crt
index="${PIP_INDEX_URL:-$("$py" -m pip config get global.index-url 2>/dev/null || true)}"
[[ "$index" =~ ^https?:// ]] || index=""
export WAYFINDER_IMAGE=wayfinder:docker-test
log "building $WAYFINDER_IMAGE on $WAYFINDER_BASE_IMAGE"
started=$SECONDS
if ! DOCKER_BUILDKIT=1 timeout 1800 docker build --progress=plain --secret "id=pip_ca,src=$ca" \
    --build-arg "BASE_IMAGE=$WAYFINDER_BASE_IMAGE" --build-arg "PIP_INDEX_URL=$index" \
    -t "$WAYFINDER_IMAGE" . >"$work/build.log" 2>&1; then
    tail -n 60 "$work/build.log"
    exit 1
fi
size=$(docker image inspect -f '{{.Size}}' "$WAYFINDER_IMAGE")
user=$(docker image inspect -f '{{.Config.User}}' "$WAYFINDER_IMAGE")
log "built in $((SECONDS - started)) s: $((size / 1000000)) MB, user $user"
[ -n "$user" ] && [ "$user" != 0 ] && [ "$user" != root ] || { echo "the image runs as root" >&2; exit 1; }
[ -n "$(docker image inspect -f '{{.Config.Healthcheck}}' "$WAYFINDER_IMAGE")" ] || exit 1

export WAYFINDER_ADMIN_TOKEN WAYFINDER_PORT WAYFINDER_PROXY_PORT WAYFINDER_PUBLISH_ADDRESS=127.0.0.1
WAYFINDER_ADMIN_TOKEN=$(od -An -N24 -tx1 /dev/urandom | tr -d ' \n')
WAYFINDER_PORT=$(PYTHONPATH="$root" "$py" -c "from tests.utils.live import free_port; print(free_port())")
WAYFINDER_PROXY_PORT=$(PYTHONPATH="$root" "$py" -c "from tests.utils.live import free_port; print(free_port())")

log "default profile (SQLite) on 127.0.0.1:$WAYFINDER_PORT"
default="wfdt-default-$$"
projects+=("$default")
compose "$default" up -d wayfinder
container=$(compose "$default" ps -q wayfinder)
wait_healthy "$container" 180
[ "$(docker exec "$container" id -u)" = 10001 ] || { echo "the service does not run as uid 10001" >&2; exit 1; }
scenario default "http://127.0.0.1:$WAYFINDER_PORT"
compose "$default" restart -t 20 wayfinder
wait_healthy "$container" 180
scenario default-check "http://127.0.0.1:$WAYFINDER_PORT"
compose "$default" down -v --timeout 20

cluster="wfdt-cluster-$$"
projects+=("$cluster")
proxy="http://127.0.0.1:$WAYFINDER_PROXY_PORT"
log "cluster profile, proxy on $proxy"
started=$SECONDS
compose "$cluster" --profile cluster up -d proxy worker
wait_http "$proxy/health" 300
log "cluster up in $((SECONDS - started)) s"
mkdir "$work/building"
scenario map "$proxy" "$work/building"
for replica in api-1 api-2; do
    served=$(compose "$cluster" --profile cluster logs --no-color "$replica" | grep -c '/localize HTTP' || true)
    log "$replica answered $served localize requests"
    [ "$served" -gt 0 ] || { echo "$replica answered no localize request through the proxy" >&2; exit 1; }
done
worker=$(compose "$cluster" --profile cluster ps -q worker)
scenario retrain "$proxy" "$work/building" "$worker"
restarts=$(docker inspect -f '{{.RestartCount}}' "$worker")
log "the worker was restarted $restarts time(s)"
[ "$restarts" -ge 1 ] || { echo "the killed worker was not restarted" >&2; exit 1; }

log "restarting the cluster (down, then up; volumes kept)"
compose "$cluster" --profile cluster down --timeout 20
started=$SECONDS
compose "$cluster" --profile cluster up -d proxy worker
wait_http "$proxy/health" 300
log "cluster back up in $((SECONDS - started)) s"
scenario check "$proxy" "$work/building"

status=0
log "passed"
