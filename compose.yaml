# The handover system: a Zenoh router and one container per service, all from one image.
# `docker compose -p handover up` builds the image and starts everything; the panel is on
# http://localhost:${PANEL_HOST_PORT:-8080}. Services join the bus through the router
# (Docker networks carry no multicast, so scouting is off and the endpoint is explicit).
#
# Access control (docs/architecture.md, "Who may say what"): the one-shot `bus-keys` job
# generates one password per service on first use (kept in volumes across restarts) and the
# router's configuration with the ACL generated from shared/topics.py. zenohd refuses every
# connection without valid credentials; each service joins as a client, as its own user, and
# sees only its own password (its own volume). TLS: bus-keys also generates a private CA and
# zenohd's certificate (for zenohd, localhost and 127.0.0.1); zenohd listens on tls/ only, and
# every service verifies it with the CA in its own volume (HANDOVER_BUS__ROOT_CA_FILE), so no
# other process on the network can pose as the router, and the bus is encrypted on the wire.
#
# Hardening (issue 16): every container has a read-only root (a small /tmp in memory; the
# panel's ledger and token on their own volume), drops every capability (bus-keys keeps CHOWN
# to hand the password files over), may not gain privileges, and has memory, CPU and process
# limits. Memory limits are at least twice the peak RSS each service reached under
# `handover demo --no-telemetry --loop` (tests/test_deploy.py, MEASURED_PEAK_MIB); CPU: each
# service is one busy thread (one BLAS thread, handover.shared.cpu), the classifier two (its
# onnxruntime intra-op thread), so a cap costs a healthy service nothing and keeps a runaway
# one from starving the others.
#
# Images: the router comes from ${ZENOH_IMAGE}, the services' base from ${PYTHON_IMAGE} (a
# build argument). Both default to a tag; set them to `name:tag@sha256:<digest>` to pin one image.
#
# Telemetry: the image leaves rerun out (about 660 MB); WITH_TELEMETRY=true builds it in.
#
# A real Franka arm (docs/franka.md): the `franka` profile runs the Franka driver in robot_sim's
# place, on the same messages, from its own image (built with franky):
#   ROBOT_SERVICE=franka FRANKA_HOST=172.16.0.2 docker compose -p handover --profile franka up --scale robot_sim=0
# (--scale robot_sim=0: two robots must never publish one cell's robot/state; ROBOT_SERVICE: the
# robot the panel's /readyz waits for). FRANKA_MODEL=fr3 for an FR3 (or franky-sim), and
# FRANKA_DYNAMICS_FACTOR below 1 to slow the arm: the planner plans to the same model and factor
# as the driver checks against.

x-build: &build
  context: .
  args:
    PYTHON_IMAGE: ${PYTHON_IMAGE:-python:3.11-slim}
    TELEMETRY: ${WITH_TELEMETRY:-false}

x-hardened: &hardened
  read_only: true
  tmpfs:
    - /tmp:size=16m
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]
  # Threads count too: a service runs 11 on 2 cores, but numpy's and scipy's OpenBLAS each
  # start one per host core at import (before handover.shared.cpu limits them), so room for big hosts.
  pids_limit: 1024

# Healthy: this container's own service (HANDOVER_BUS__USER) published its heartbeat
# (`status/<user>`, every HANDOVER_HEARTBEAT_S) through the router within three periods. Its
# first one follows the service's setup (model loaded, planner built), so it also says "up";
# it joins as the service's own user with the password the container already holds. A router
# that is down turns every service unhealthy, which is the router's health check too.
x-heartbeat-probe: &heartbeat-probe
  test:
    - CMD
    - python
    - -c
    - |
      import sys
      from handover.shared import topics
      from handover.shared.bus import Bus
      from handover.shared.settings import Settings
      s = Settings()
      with Bus(s, s.bus.user) as bus:
          sys.exit(0 if bus.latest(topics.STATUS, s.bus.user).take(3 * s.heartbeat_s) else 1)
  interval: 30s
  timeout: 10s
  start_period: 60s
  retries: 3

x-handover: &handover
  <<: *hardened
  image: handover:latest
  build: *build
  restart: unless-stopped
  init: true
  stop_grace_period: 5s
  mem_limit: 512m
  cpus: 1.0
  healthcheck: *heartbeat-probe
  depends_on:
    zenohd:
      condition: service_started
    bus-keys:
      condition: service_completed_successfully
  environment: &handover-env
    HANDOVER_CELL: ${HANDOVER_CELL:-cell0}
    HANDOVER_LOG_LEVEL: ${HANDOVER_LOG_LEVEL:-INFO}
    HANDOVER_BUS__MODE: client
    HANDOVER_BUS__CONNECT: '["tls/zenohd:7447"]'
    HANDOVER_BUS__MULTICAST_SCOUTING: "false"
    HANDOVER_BUS__PASSWORD_FILE: /run/handover-bus/password
    HANDOVER_BUS__ROOT_CA_FILE: /run/handover-bus/ca.pem

services:
  bus-keys:
    <<: *hardened
    image: handover:latest
    build: *build
    restart: "no"
    user: "0:0"  # fresh volumes belong to root; the password files are handed to the image's user
    cap_add: [CHOWN]  # ... which takes chown; every other capability stays dropped
    mem_limit: 256m
    cpus: 1.0
    command: ["python", "-m", "handover.shared.access", "compose", "--out", "/keys", "--owner", "1000:1000"]
    environment:
      HANDOVER_CELL: ${HANDOVER_CELL:-cell0}
    volumes:
      - bus-router:/keys/router
      - bus-camera_replay:/keys/camera_replay
      - bus-classifier:/keys/classifier
      - bus-planner:/keys/planner
      - bus-tasker:/keys/tasker
      - bus-robot_sim:/keys/robot_sim
      - bus-franka:/keys/franka
      - bus-ros_bridge:/keys/ros_bridge
      - bus-panel:/keys/panel

  zenohd:
    <<: *hardened
    image: ${ZENOH_IMAGE:-eclipse/zenoh:1.10.2}
    restart: unless-stopped
    mem_limit: 256m
    cpus: 1.0
    depends_on:
      bus-keys:
        condition: service_completed_successfully
    command: ["-c", "/keys/router.json5", "--listen", "tls/0.0.0.0:7447", "--no-multicast-scouting"]
    volumes:
      - bus-router:/keys:ro
    # Host tools (`handover status`, a recorder) join here as the `cli` user, over TLS with the
    # CA of the bus-router volume (ca.pem); loopback only all the same.
    ports:
      - "127.0.0.1:${ZENOH_HOST_PORT:-7447}:7447"

  camera_replay:
    <<: *handover
    mem_limit: 256m
    command: ["python", "-m", "handover.services.camera_replay"]
    environment:
      <<: *handover-env
      HANDOVER_BUS__USER: camera_replay
      HANDOVER_REPLAY__FILE: ${HANDOVER_REPLAY__FILE:-/app/data/hold-pinch-side.mcap}
      HANDOVER_REPLAY__LOOP: "true"
    volumes:
      - bus-camera_replay:/run/handover-bus:ro

  classifier:
    <<: *handover
    cpus: 2.0
    command: ["python", "-m", "handover.services.classifier"]
    environment:
      <<: *handover-env
      HANDOVER_BUS__USER: classifier
      HANDOVER_CLASSIFIER__MODEL: /app/models/grasp_pointnet2.onnx
    volumes:
      - bus-classifier:/run/handover-bus:ro

  planner:
    <<: *handover
    # numba (the compiled sphere kernel) and its compile at every start, into the /tmp cache:
    # peak 436 MiB under the demo, against 248 before it
    mem_limit: 896m
    command: ["python", "-m", "handover.services.planner"]
    environment:
      <<: *handover-env
      HANDOVER_BUS__USER: planner
      # plans for the arm the franka driver checks them against (the Panda under robot_sim)
      HANDOVER_PLANNER__ROBOT_MODEL: ${FRANKA_MODEL:-panda}
      HANDOVER_PLANNER__DYNAMICS_FACTOR: ${FRANKA_DYNAMICS_FACTOR:-1.0}
    volumes:
      - bus-planner:/run/handover-bus:ro

  tasker:
    <<: *handover
    command: ["python", "-m", "handover.services.tasker"]
    environment:
      <<: *handover-env
      HANDOVER_BUS__USER: tasker
      HANDOVER_CACHE_DIR: /var/lib/handover  # the trial journal (runs/): a restarted tasker publishes a killed one's trial
    volumes:
      - bus-tasker:/run/handover-bus:ro
      - tasker-data:/var/lib/handover

  robot_sim:
    <<: *handover
    mem_limit: 320m
    command: ["python", "-m", "handover.services.robot_sim"]
    environment:
      <<: *handover-env
      HANDOVER_BUS__USER: robot_sim
    volumes:
      - bus-robot_sim:/run/handover-bus:ro

  # libfranka needs the host's network: the robot streams its state by UDP to the address and
  # port the client connected from, which Docker's NAT would not forward. So this container
  # reaches the router through its published port on the host's loopback. Real-time scheduling
  # (HANDOVER_FRANKA__REALTIME) needs capabilities every container here drops: on a real arm,
  # run the driver on the real-time host itself for best results (docs/franka.md).
  franka:
    <<: *handover
    profiles: ["franka"]
    image: handover-franka:latest
    build:
      <<: *build
      args:
        PYTHON_IMAGE: ${PYTHON_IMAGE:-python:3.11-slim}
        TELEMETRY: ${WITH_TELEMETRY:-false}
        FRANKA: "true"
    network_mode: host
    mem_limit: 512m
    command: ["python", "-m", "handover.services.franka"]
    environment:
      <<: *handover-env
      HANDOVER_BUS__CONNECT: '["tls/127.0.0.1:${ZENOH_HOST_PORT:-7447}"]'
      HANDOVER_BUS__USER: franka
      HANDOVER_FRANKA__HOST: ${FRANKA_HOST:-172.16.0.2}
      HANDOVER_FRANKA__MODEL: ${FRANKA_MODEL:-panda}
      HANDOVER_FRANKA__DYNAMICS_FACTOR: ${FRANKA_DYNAMICS_FACTOR:-1.0}
    volumes:
      - bus-franka:/run/handover-bus:ro

  # ROS 2 and Foxglove (docs/ros2.md): the `ros` profile adds the bridge, which republishes the
  # cell as rmw_zenoh topics through zenohd and serves Foxglove on
  # ws://localhost:${FOXGLOVE_HOST_PORT:-8765}:
  #   docker compose -p handover --profile ros up
  ros_bridge:
    <<: *handover
    profiles: ["ros"]
    image: handover-ros:latest
    build:
      <<: *build
      args:
        PYTHON_IMAGE: ${PYTHON_IMAGE:-python:3.11-slim}
        TELEMETRY: ${WITH_TELEMETRY:-false}
        ROS_BRIDGE: "true"
    mem_limit: 384m  # peak 168 MiB bridging the bundled feed at 30 fps with Foxglove on
    command: ["python", "-m", "handover.services.ros_bridge"]
    environment:
      <<: *handover-env
      HANDOVER_BUS__USER: ros_bridge
      HANDOVER_ROS_BRIDGE__DOMAIN_ID: ${ROS_DOMAIN_ID:-0}
      HANDOVER_ROS_BRIDGE__FOXGLOVE_PORT: "8765"
      HANDOVER_ROS_BRIDGE__FOXGLOVE_HOST: 0.0.0.0
    volumes:
      - bus-ros_bridge:/run/handover-bus:ro
    ports:
      - "127.0.0.1:${FOXGLOVE_HOST_PORT:-8765}:8765"

  panel:
    <<: *handover
    mem_limit: 320m
    command: ["python", "-m", "handover.services.panel"]
    # The panel answers /healthz itself (the process serves HTTP). Not /readyz: that waits for
    # the other services, and a panel is no less alive while the planner restarts.
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - |
          import os, urllib.request
          urllib.request.urlopen(f"http://127.0.0.1:{os.environ['HANDOVER_PANEL__PORT']}/healthz", timeout=5)
      interval: 30s
      timeout: 10s
      start_period: 60s
      retries: 3
    environment:
      <<: *handover-env
      HANDOVER_BUS__USER: panel
      HANDOVER_PANEL__REQUIRED: '["camera_replay", "classifier", "planner", "tasker", "${ROBOT_SERVICE:-robot_sim}"]'
      HANDOVER_PANEL__HOST: 0.0.0.0
      HANDOVER_PANEL__PORT: "8080"
      HANDOVER_CACHE_DIR: /var/lib/handover  # the trial ledger and the token file (runs/)
    volumes:
      - bus-panel:/run/handover-bus:ro
      - panel-data:/var/lib/handover
    ports:
      - "127.0.0.1:${PANEL_HOST_PORT:-8080}:8080"

volumes:
  bus-router:
  bus-camera_replay:
  bus-classifier:
  bus-planner:
  bus-tasker:
  bus-robot_sim:
  bus-franka:
  bus-ros_bridge:
  bus-panel:
  panel-data:
  tasker-data:
