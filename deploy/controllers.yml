# pide over several hosts, controllers host (deploy/README.md): a Zenoh router connected to the
# plants host's router, and two controller replicas in client mode to it that share the runs by
# rendezvous hashing; when one dies, the other takes its runs over. Run from the repository root:
#
#   PLANTS_HOST=10.0.0.5 docker compose -f deploy/controllers.yml up
#   PLANTS_HOST=10.0.0.5 BACKEND=gain-operator docker compose -f deploy/controllers.yml up
#
# PLANTS_HOST (required) is the plants host's address (its ROUTER_BIND). Nothing on this host is
# published: its router connects out to the plants host, and the link carries both directions.
# The same file on a second controllers host adds two more replicas to the group: give it another
# REPLICA_PREFIX (replica names must differ across the group).
# Stop it with `PLANTS_HOST=x docker compose -f deploy/controllers.yml down` (compose checks the variable
# for every command).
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
    user: "${PIDE_UID:-1000}:${PIDE_GID:-1000}"
    command: ["pide", "router", "--listen", "tcp/0.0.0.0:7447", "--connect", "tcp/${PLANTS_HOST:?set PLANTS_HOST to the address of the plants host}:${PLANTS_PORT:-7447}"]
    restart: unless-stopped
    healthcheck:  # healthy once the router's port is in LISTEN state (read from /proc: no connection is opened)
      test: ["CMD", "grep", "-qsE", ":1D17 [0-9A-F]+:0000 0A", "/proc/net/tcp", "/proc/net/tcp6"]
      interval: 1s
      timeout: 2s
      retries: 120

  replica-a:
    <<: *node
    depends_on:
      router:
        condition: service_healthy
    environment:
      PIDE_ZENOH_MODE: client
      PIDE_CONNECT: tcp/router:7447
    command: ["pide", "controller", "--runs", "${RUNS:-plants/*}", "--backend", "${BACKEND:-exact}", "--replica", "${REPLICA_PREFIX:-c1}-a", "--replica-group", "${GROUP:-default}"]
    restart: unless-stopped

  replica-b:
    <<: *node
    depends_on:
      router:
        condition: service_healthy
    environment:
      PIDE_ZENOH_MODE: client
      PIDE_CONNECT: tcp/router:7447
    command: ["pide", "controller", "--runs", "${RUNS:-plants/*}", "--backend", "${BACKEND:-exact}", "--replica", "${REPLICA_PREFIX:-c1}-b", "--replica-group", "${GROUP:-default}"]
    restart: unless-stopped
