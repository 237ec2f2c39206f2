# pide over several hosts, plants host (deploy/README.md): a Zenoh router that the controllers
# host connects to, and the plants in client mode to it. Run from the repository root:
#
#   ROUTER_BIND=10.0.0.5 docker compose -f deploy/plants.yml up                 # a fleet of plants
#   ROUTER_BIND=10.0.0.5 PLANTS=100 RATE=100 T=60 docker compose -f deploy/plants.yml up
#   ROUTER_BIND=10.0.0.5 docker compose -f deploy/plants.yml --profile single up router plant recorder
#   docker compose -f deploy/plants.yml down
#
# ROUTER_BIND is the address of this host on the network that the controllers host reaches; the
# router's port 7447 is published there only (default 127.0.0.1: this host alone, where no
# controllers host reaches it). The bus is unauthenticated: keep that network private
# (docs/SECURITY.md). Runs are <PREFIX>/p000, <PREFIX>/p001, ... for the fleet and <PREFIX>/<RUN>
# for the single plant, so the controllers' default pattern <PREFIX>/* serves both.
# The recorder of the single profile writes runs/<PREFIX>.<RUN>.mcap into ./runs of the repository
# (PIDE_RUNS), as PIDE_UID:PIDE_GID (default 1000:1000), like docker-compose.yml; a recording is
# never replaced, so give each single run its own RUN.
# Each service's command is a one-line JSON list (tests/test_deploy_compose.py runs them locally).

x-node: &node
  image: pide:latest
  pull_policy: never        # built by the router service: never pulled from a registry
  init: true                # signals reach the node (not PID 1)
  user: "${PIDE_UID:-1000}:${PIDE_GID:-1000}"

services:
  router:
    build: ..
    image: pide:latest
    pull_policy: build
    init: true
    environment:
      PIDE_UID: "${PIDE_UID:-1000}"
      PIDE_GID: "${PIDE_GID:-1000}"
    volumes:
      - ${PIDE_RUNS:-../runs}:/app/runs
    command: ["pide-compose-init", "--runs", "/app/runs", "--", "pide", "router", "--listen", "tcp/0.0.0.0:7447"]
    ports:
      - "${ROUTER_BIND:-127.0.0.1}:7447:7447"
    restart: unless-stopped
    healthcheck:  # healthy once the router's port is in LISTEN state (read from /proc: no connection is opened)
      test: ["CMD", "grep", "-qsE", ":1D17 [0-9A-F]+:0000 0A", "/proc/net/tcp", "/proc/net/tcp6"]
      interval: 1s
      timeout: 2s
      retries: 120

  fleet:
    <<: *node
    depends_on:
      router:
        condition: service_healthy
    environment:
      PIDE_ZENOH_MODE: client
      PIDE_CONNECT: tcp/router:7447
    command: ["pide", "fleet", "--plants", "${PLANTS:-20}", "--rate", "${RATE:-100}", "--T", "${T:-15}", "--family", "${FAMILY:-both}", "--seed", "${SEED:-0}", "--prefix", "${PREFIX:-plants}", "--hold", "${HOLD:-0.25}", "--miss-budget", "${MISS_BUDGET:-1}", "--wait-timeout", "120"]

  recorder:
    <<: *node
    profiles: ["single"]
    depends_on:
      router:
        condition: service_healthy
    environment:
      PIDE_ZENOH_MODE: client
      PIDE_CONNECT: tcp/router:7447
    volumes:
      - ${PIDE_RUNS:-../runs}:/app/runs
    command: ["pide", "recorder", "--run", "${PREFIX:-plants}/${RUN:-single}", "--out", "/app/runs/", "--exit-on-end"]

  plant:
    <<: *node
    profiles: ["single"]
    depends_on:
      router:
        condition: service_healthy
      recorder:
        condition: service_started
    environment:
      PIDE_ZENOH_MODE: client
      PIDE_CONNECT: tcp/router:7447
    command: ["pide", "plant", "--run", "${PREFIX:-plants}/${RUN:-single}", "--scenario", "${SCENARIO:-paper-d2}", "--T", "${T:-16}", "--mode", "${MODE:-lockstep}", "--rate", "${PLANT_RATE:-200}", "--wait-for", "controller,recorder", "--wait-timeout", "120"]
