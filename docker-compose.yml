# `docker compose up`: the pipeline on the simulator, one container per program: the six services
# and the referee (VBT-MPC follows the S-shaped contour) talk over Zenoh through the router, and
# the logger records the run to ./runs/compose on the host. There is no multicast scouting
# between containers: the graph, config/compose.toml, has every service connect to
# tcp/router:7447 (the port is the compose network's, not the host's: nothing is published).
# One image (deploy/Dockerfile) runs every program; ENTRYPOINT is `vbt`.
#
# It ends by itself: once the referee reports, every container stops (config/compose.toml's
# end_with_referee; the logger closes the recording), the referee first, with the verdict as its
# exit status: `docker compose up --exit-code-from referee` returns it (0: the contour completed).
# Ctrl-C (or `docker compose down`) stops it earlier. docs/deploy.md has the details.
#
# Build arguments, from the environment: BASE (the base image), TORCH_INDEX_URL or TORCH_WHEELS
# (where torch comes from), VBT_GIT_COMMIT (for the recording's metadata; tools/compose_smoke.sh
# sets it from git).

x-vbt: &vbt
  build:
    context: .
    dockerfile: deploy/Dockerfile
    args:
      BASE: ${BASE:-python:3.11-slim}
      TORCH_INDEX_URL: ${TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}
      TORCH_WHEELS: ${TORCH_WHEELS:-}
      VBT_GIT_COMMIT: ${VBT_GIT_COMMIT:-unknown}
  image: vbt-mpc:latest
  init: true  # a real PID 1, so that `docker compose stop` reaches vbt with SIGTERM at once
  secrets: [vbt_credentials]  # the bus's passwords (config/compose.toml's bus.credentials)

# Healthy while the heartbeat file the service rewrites each second is fresh and says ready or
# degraded (deploy/healthcheck.sh: the shell, date and stat; no Python, no bus session). The
# script takes milliseconds; the timeout is for docker's own exec, which a loaded machine slows.
x-health: &health
  test: ["CMD", "vbt-healthcheck", "5"]
  interval: 5s
  timeout: 10s
  retries: 3
  start_period: 60s  # importing torch and CasADi and joining the bus take a while

x-service: &service
  <<: *vbt
  depends_on:
    router:
      condition: service_healthy
  # A service that ends cleanly (the run is over) stays down; one that keeps failing is given up
  # after 3 tries.
  restart: on-failure:3
  healthcheck: *health

services:
  router:
    <<: *vbt
    command: ["router", "--config", "config/compose.toml"]
    restart: on-failure:3
    healthcheck: *health

  bridge:
    <<: *service
    command: ["service", "bridge", "--config", "config/compose.toml"]

  sensor:
    <<: *service
    command: ["service", "sensor", "--config", "config/compose.toml"]

  segmenter:
    <<: *service
    command: ["service", "segmenter", "--config", "config/compose.toml"]

  estimator:
    <<: *service
    command: ["service", "estimator", "--config", "config/compose.toml"]

  controller:
    <<: *service
    command: ["service", "controller", "--config", "config/compose.toml"]

  logger:
    <<: *service
    command: ["service", "logger", "--config", "config/compose.toml"]
    volumes:
      - ./runs:/opt/vbt/runs  # the recording

  referee:  # simulation only: scores the run and says when the contour is done
    <<: *service
    command: ["service", "referee", "--config", "config/compose.toml"]
    restart: "no"  # its exit status is the verdict (1: not completed), not a failure to retry

# Access control: each container authenticates to the router with its user's password. Make the
# file once: vbt credentials create deploy/credentials --config config/compose.toml
secrets:
  vbt_credentials:
    file: ./deploy/credentials
