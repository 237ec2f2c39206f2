# pide over a Zenoh router: plant, controller and recorder in client mode. One `up` is one experiment: it
# runs to the end of the run and returns by itself (the router exits once every node of the run is gone).
#
#   RUN=exp1 docker compose up --build                    # exact backend; recording runs/exp1.mcap
#   RUN=exp2 BACKEND=deeponet docker compose up           # swap the applied backend
#   RUN=exp3 SHADOW=deeponet docker compose up            # exact applied, DeepONet as shadow (never applied)
#   RUN=exp4 SCENARIO=paper-d1 T=30 docker compose up
#   RUN=exp5 docker compose up --exit-code-from router    # exit status 0 only if every node ended ok
#
# Recordings go to ./runs/<RUN>.mcap (PIDE_RUNS) and are never replaced (the same RUN again: the next free name,
# <RUN>-2.mcap, ...): give each experiment its own RUN (default "compose"). `docker-compose` (v1, 1.29) takes
# the same arguments as `docker compose` (v2). Exit status: a bare `up` returns 0 whatever the nodes did;
# `--exit-code-from router` gives the run's verdict (`--exit-code-from plant`: the plant's, but compose then
# stops the other nodes at once). `--build` rebuilds the image from this tree (v2 always does: pull_policy
# build; v1 only when the image is missing). Afterwards `docker compose down` removes the stopped containers.
#
# Secure profile (docs/SECURITY.md): the same run over mutual TLS with access control by role, on its own
# router and network. The router's container makes the certificates into ./certs (PIDE_CERTS) when there
# are none. Name the four services (with only the profile, the plain services would start too):
#
#   RUN=sexp1 docker compose --profile secure up --exit-code-from router-secure \
#       router-secure recorder-secure controller-secure plant-secure   # exit status 0 only if every node ended ok
#
# Who owns what: the nodes run as PIDE_UID:PIDE_GID (default 1000:1000; `export PIDE_UID=$(id -u)
# PIDE_GID=$(id -g)` for yours), so ./runs/*.mcap and ./certs belong to that user. The router's container
# starts as root only for that (deploy/compose-init.sh: a new ./runs made by Docker is given to the user,
# the certificates are made), then runs the router as the same user.
# Each node starts once its router listens (a healthcheck; depends_on: service_healthy).
# The routers are the project's own `pide router` (the Zenoh of the Python binding, eclipse-zenoh==1.10.2),
# published on the host's loopback only (127.0.0.1:PIDE_PORT, default 7447; secure 127.0.0.1:PIDE_SECURE_PORT,
# default 7448): an unauthenticated router reachable from other hosts would let anyone who reaches it publish
# states, controls and end-of-run messages.
# Each secure node mounts the CA certificate and only its own certificate and key from ./certs, read-only; the
# secure router loads the same access-control policy as the nodes (services/acl/pide.json5, in the image).
# Shared memory: all services share the router's IPC namespace and a 512 MiB /dev/shm.
# Each service's command is a one-line JSON list (tests/test_up_compose.py and tests/test_security_compose.py
# run them locally). deploy/README.md has the details and what was measured.

x-node: &node
  image: pide:latest
  pull_policy: never        # built by the router service: never pulled from a registry
  init: true                # signals reach the node (not PID 1)
  user: "${PIDE_UID:-1000}:${PIDE_GID:-1000}"

x-router-health: &router-health
  # healthy once the router's port is in LISTEN state (read from /proc: no connection is opened)
  test: ["CMD", "grep", "-qsE", ":1D17 [0-9A-F]+:0000 0A", "/proc/net/tcp", "/proc/net/tcp6"]
  interval: 1s
  timeout: 2s
  retries: 120

services:
  router:
    build: .
    image: pide:latest
    pull_policy: build
    init: true
    environment:
      PIDE_UID: "${PIDE_UID:-1000}"
      PIDE_GID: "${PIDE_GID:-1000}"
    volumes:
      - ${PIDE_RUNS:-./runs}:/app/runs
    command: ["pide-compose-init", "--runs", "/app/runs", "--", "pide", "router", "--listen", "tcp/0.0.0.0:7447", "--exit-after-run", "${RUN:-compose}"]
    ports:
      - "127.0.0.1:${PIDE_PORT:-7447}:7447"
    ipc: shareable
    shm_size: "512m"
    healthcheck: *router-health

  recorder:
    <<: *node
    depends_on:
      router:
        condition: service_healthy
    environment:
      PIDE_ZENOH_MODE: client
      PIDE_CONNECT: tcp/router:7447
    ipc: "service:router"
    volumes:
      - ${PIDE_RUNS:-./runs}:/app/runs
    command: ["pide", "recorder", "--run", "${RUN:-compose}", "--out", "/app/runs/", "--exit-on-end"]

  controller:
    <<: *node
    depends_on:
      router:
        condition: service_healthy
      recorder:
        condition: service_started
    environment:
      PIDE_ZENOH_MODE: client
      PIDE_CONNECT: tcp/router:7447
      PIDE_SHADOW: "${SHADOW:-}"
    ipc: "service:router"
    command: ["pide", "controller", "--run", "${RUN:-compose}", "--backend", "${BACKEND:-exact}", "--exit-on-end"]

  plant:
    <<: *node
    depends_on:
      router:
        condition: service_healthy
      recorder:
        condition: service_started
      controller:
        condition: service_started
    environment:
      PIDE_ZENOH_MODE: client
      PIDE_CONNECT: tcp/router:7447
    ipc: "service:router"
    command: ["pide", "plant", "--run", "${RUN:-compose}", "--scenario", "${SCENARIO:-paper-d2}", "--T", "${T:-16}", "--mode", "${MODE:-lockstep}", "--rate", "${RATE:-200}", "--wait-for", "controller,recorder", "--wait-timeout", "120"]

  router-secure:
    profiles: ["secure"]
    build: .
    image: pide:latest
    pull_policy: build
    init: true
    environment:
      PIDE_UID: "${PIDE_UID:-1000}"
      PIDE_GID: "${PIDE_GID:-1000}"
    # the whole certificates directory: this container makes the set when there is none
    volumes:
      - ${PIDE_RUNS:-./runs}:/app/runs
      - ${PIDE_CERTS:-./certs}:/certs
    command: ["pide-compose-init", "--runs", "/app/runs", "--certs", "/certs", "--", "pide", "router", "--listen", "tls/0.0.0.0:7447", "--tls", "/certs", "--tls-role", "router", "--exit-after-run", "${RUN:-compose-secure}"]
    ports:
      - "127.0.0.1:${PIDE_SECURE_PORT:-7448}:7447"
    networks:
      secure:
        aliases: [router]  # the name the secure nodes connect to, and a SAN of every pide certificate
    ipc: shareable
    shm_size: "512m"
    healthcheck: *router-health

  recorder-secure:
    <<: *node
    profiles: ["secure"]
    depends_on:
      router-secure:
        condition: service_healthy
    environment:
      PIDE_ZENOH_MODE: client
      PIDE_CONNECT: tls/router:7447
      PIDE_TLS: /certs
    ipc: "service:router-secure"
    volumes:
      - ${PIDE_RUNS:-./runs}:/app/runs
      - ${PIDE_CERTS:-./certs}/ca.pem:/certs/ca.pem:ro
      - ${PIDE_CERTS:-./certs}/recorder.pem:/certs/recorder.pem:ro
      - ${PIDE_CERTS:-./certs}/recorder.key:/certs/recorder.key:ro
    networks: [secure]
    command: ["pide", "recorder", "--run", "${RUN:-compose-secure}", "--out", "/app/runs/", "--exit-on-end"]

  controller-secure:
    <<: *node
    profiles: ["secure"]
    depends_on:
      router-secure:
        condition: service_healthy
      recorder-secure:
        condition: service_started
    environment:
      PIDE_ZENOH_MODE: client
      PIDE_CONNECT: tls/router:7447
      PIDE_TLS: /certs
      PIDE_SHADOW: "${SHADOW:-}"
    ipc: "service:router-secure"
    volumes:
      - ${PIDE_CERTS:-./certs}/ca.pem:/certs/ca.pem:ro
      - ${PIDE_CERTS:-./certs}/controller.pem:/certs/controller.pem:ro
      - ${PIDE_CERTS:-./certs}/controller.key:/certs/controller.key:ro
    networks: [secure]
    command: ["pide", "controller", "--run", "${RUN:-compose-secure}", "--backend", "${BACKEND:-exact}", "--exit-on-end"]

  plant-secure:
    <<: *node
    profiles: ["secure"]
    depends_on:
      router-secure:
        condition: service_healthy
      recorder-secure:
        condition: service_started
      controller-secure:
        condition: service_started
    environment:
      PIDE_ZENOH_MODE: client
      PIDE_CONNECT: tls/router:7447
      PIDE_TLS: /certs
    ipc: "service:router-secure"
    volumes:
      - ${PIDE_CERTS:-./certs}/ca.pem:/certs/ca.pem:ro
      - ${PIDE_CERTS:-./certs}/plant.pem:/certs/plant.pem:ro
      - ${PIDE_CERTS:-./certs}/plant.key:/certs/plant.key:ro
    networks: [secure]
    command: ["pide", "plant", "--run", "${RUN:-compose-secure}", "--scenario", "${SCENARIO:-paper-d2}", "--T", "${T:-16}", "--mode", "${MODE:-lockstep}", "--rate", "${RATE:-200}", "--wait-for", "controller,recorder", "--wait-timeout", "120"]

networks:
  secure: {}
