# tests/docker/run.sh's additions to docker-compose.yml: a shared machine's settings
# (one localize worker each), job and index timings short enough that a killed worker's
# training is taken over, and new versions are followed, within seconds.
x-test-env: &test-env
  WAYFINDER_CPU_WORKERS: "1"
  WAYFINDER_LOG_LEVEL: info
  WAYFINDER_JOB_HEARTBEAT_S: "1"
  WAYFINDER_JOB_STALE_S: "6"
  WAYFINDER_INDEX_POLL_S: "1"

services:
  wayfinder:
    environment: *test-env
  api-1:
    environment: *test-env
  api-2:
    environment: *test-env
  worker:
    environment: *test-env
