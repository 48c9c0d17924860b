# `docker compose up` is the README's demo, one container per program: the six services and the
# referee on the simulator (VBT-MPC follows the S-shaped contour) talk over Zenoh through the
# router, and the logger records the run to ./runs on the host. There is no multicast scouting
# between containers: the graph, config/compose.toml, has every service connect to
# tcp/router:7447. One image (deploy/Dockerfile) runs every program; ENTRYPOINT is `vbt`.
# The referee says when the contour is done; Ctrl-C (or `docker compose down`) then stops it all.

# What every service shares. Each one names the build too, so that `up` builds the image rather
# than trying to pull vbt-mpc:latest from a registry; the build's cache makes the repeats free.
x-vbt: &vbt
  build:
    context: .
    dockerfile: deploy/Dockerfile
  image: vbt-mpc:latest
  init: true  # a real PID 1, so that `docker compose stop` reaches vbt with SIGTERM at once
  secrets: [vbt_credentials]  # the bus's passwords (config/compose.toml's bus.credentials)

x-service: &service
  <<: *vbt
  depends_on:
    router:
      condition: service_healthy
  restart: unless-stopped

# A service is healthy while `vbt status` sees it alive on the bus.
x-health: &health
  interval: 5s
  timeout: 5s
  retries: 3
  start_period: 30s  # importing torch and CasADi and joining the bus take a while

services:
  router:
    <<: *vbt
    command: ["router", "--config", "config/compose.toml"]
    restart: unless-stopped
    healthcheck:
      # The router is up once it accepts TCP on Zenoh's port (it is not a service of the graph).
      # By its name, as the services reach it (so a listener on loopback only would fail too).
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('router', 7447), 2)"]
      <<: *health

  bridge:
    <<: *service
    command: ["service", "bridge", "--config", "config/compose.toml"]
    # The bridge drives the (simulated) arm: one that ends cleanly stays down, and one that keeps
    # failing is given up after 3 tries rather than set moving the arm again and again.
    restart: on-failure:3
    healthcheck:
      test: ["CMD", "vbt", "status", "--config", "config/compose.toml", "--require", "bridge"]
      <<: *health

  sensor:
    <<: *service
    command: ["service", "sensor", "--config", "config/compose.toml"]
    healthcheck:
      test: ["CMD", "vbt", "status", "--config", "config/compose.toml", "--require", "sensor"]
      <<: *health

  segmenter:
    <<: *service
    command: ["service", "segmenter", "--config", "config/compose.toml"]
    healthcheck:
      test: ["CMD", "vbt", "status", "--config", "config/compose.toml", "--require", "segmenter"]
      <<: *health

  estimator:
    <<: *service
    command: ["service", "estimator", "--config", "config/compose.toml"]
    healthcheck:
      test: ["CMD", "vbt", "status", "--config", "config/compose.toml", "--require", "estimator"]
      <<: *health

  controller:
    <<: *service
    command: ["service", "controller", "--config", "config/compose.toml"]
    healthcheck:
      test: ["CMD", "vbt", "status", "--config", "config/compose.toml", "--require", "controller"]
      <<: *health

  logger:
    <<: *service
    command: ["service", "logger", "--config", "config/compose.toml"]
    volumes:
      - ./runs:/opt/vbt/runs  # the recording
    healthcheck:
      test: ["CMD", "vbt", "status", "--config", "config/compose.toml", "--require", "logger"]
      <<: *health

  referee:  # simulation only: scores the run and says when the contour is done
    <<: *service
    command: ["service", "referee", "--config", "config/compose.toml"]
    healthcheck:
      test: ["CMD", "vbt", "status", "--config", "config/compose.toml", "--require", "referee"]
      <<: *health

# Access control: each container authenticates to the router with its user's password. Make the
# file once: vbt credentials create deploy/credentials --config config/compose.toml
secrets:
  vbt_credentials:
    file: ./deploy/credentials
