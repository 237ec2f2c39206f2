# pide over several hosts, plants host (deploy/README.md): a Zenoh router that the controllers
# host connects to, and the plants in client mode to it. Run from the repository root:
#
#   ROUTER_BIND=10.0.0.5 docker compose -f deploy/plants.yml up                 # a fleet of plants
#   ROUTER_BIND=10.0.0.5 PLANTS=100 RATE=100 T=60 docker compose -f deploy/plants.yml up
#   ROUTER_BIND=10.0.0.5 docker compose -f deploy/plants.yml --profile single up router plant recorder
#
# ROUTER_BIND (required) is the address of this host on the network that the controllers host
# reaches; the router's port 7447 is published there only. The bus is unauthenticated: keep that
# network private (docs/SECURITY.md). Runs are <PREFIX>/p000, <PREFIX>/p001, ... for the fleet and
# <PREFIX>/<RUN> for the single plant, so the controllers' default pattern <PREFIX>/* serves both.
# The recorder of the single profile writes runs/<PREFIX>.<RUN>.mcap into ./runs of the repository.
# Each service's command is a one-line JSON list (tests/test_deploy_compose.py runs them locally).

services:
  router:
    build: ..
    image: pide:latest
    command: ["pide", "router", "--listen", "tcp/0.0.0.0:7447"]
    ports:
      - "${ROUTER_BIND:?set ROUTER_BIND to the address of this host that the controllers host reaches}:7447:7447"
    restart: unless-stopped
    healthcheck:  # healthy once the router accepts connections (a client node cannot start before that)
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 1)"]
      interval: 1s
      timeout: 2s
      retries: 60

  fleet:
    image: pide:latest
    depends_on:
      router:
        condition: service_healthy
    environment:
      PIDE_ZENOH_MODE: client
      PIDE_CONNECT: tcp/router:7447
    command: ["pide", "fleet", "--plants", "${PLANTS:-20}", "--rate", "${RATE:-100}", "--T", "${T:-15}", "--family", "${FAMILY:-both}", "--seed", "${SEED:-0}", "--prefix", "${PREFIX:-plants}", "--hold", "${HOLD:-0.25}", "--wait-timeout", "120"]

  recorder:
    profiles: ["single"]
    image: pide:latest
    depends_on:
      router:
        condition: service_healthy
    environment:
      PIDE_ZENOH_MODE: client
      PIDE_CONNECT: tcp/router:7447
    volumes:
      - ../runs:/app/runs
    command: ["pide", "recorder", "--run", "${PREFIX:-plants}/${RUN:-single}", "--out", "/app/runs/", "--exit-on-end"]

  plant:
    profiles: ["single"]
    image: pide:latest
    depends_on:
      router:
        condition: service_healthy
      recorder:
        condition: service_started
    environment:
      PIDE_ZENOH_MODE: client
      PIDE_CONNECT: tcp/router:7447
    command: ["pide", "plant", "--run", "${PREFIX:-plants}/${RUN:-single}", "--scenario", "${SCENARIO:-paper-d2}", "--T", "${T:-16}", "--mode", "${MODE:-lockstep}", "--rate", "${PLANT_RATE:-200}", "--wait-for", "controller,recorder", "--wait-timeout", "120"]
