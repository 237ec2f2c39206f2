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
# Each service's command is a one-line JSON list (tests/test_deploy_compose.py runs them locally).

services:
  router:
    build: ..
    image: pide:latest
    command: ["pide", "router", "--listen", "tcp/0.0.0.0:7447", "--connect", "tcp/${PLANTS_HOST:?set PLANTS_HOST to the address of the plants host}:${PLANTS_PORT:-7447}"]
    restart: unless-stopped
    healthcheck:  # healthy once the router accepts connections (a client node cannot start before that)
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 1)"]
      interval: 1s
      timeout: 2s
      retries: 60

  replica-a:
    image: pide:latest
    depends_on:
      router:
        condition: service_healthy
    environment:
      PIDE_ZENOH_MODE: client
      PIDE_CONNECT: tcp/router:7447
    command: ["pide", "controller", "--runs", "${RUNS:-plants/*}", "--backend", "${BACKEND:-exact}", "--replica", "${REPLICA_PREFIX:-c1}-a", "--replica-group", "${GROUP:-default}"]
    restart: unless-stopped

  replica-b:
    image: pide:latest
    depends_on:
      router:
        condition: service_healthy
    environment:
      PIDE_ZENOH_MODE: client
      PIDE_CONNECT: tcp/router:7447
    command: ["pide", "controller", "--runs", "${RUNS:-plants/*}", "--backend", "${BACKEND:-exact}", "--replica", "${REPLICA_PREFIX:-c1}-b", "--replica-group", "${GROUP:-default}"]
    restart: unless-stopped
