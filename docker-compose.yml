# pide over a Zenoh router: plant, controller and recorder in client mode.
#
#   docker compose up                      # exact backend
#   BACKEND=deeponet docker compose up     # swap the applied backend
#   SHADOW=deeponet docker compose up      # exact applied, DeepONet as shadow (compared, never applied)
#   SCENARIO=paper-d1 T=30 docker compose up
#
# The recorder writes runs/<RUN>.mcap into ./runs on the host. Shared memory: all services
# share the router's IPC namespace (ipc: service:router) and a 512 MiB /dev/shm, so Zenoh's
# shared-memory transport works between the containers.
# Each service's command is a one-line JSON list (tests/test_up_compose.py runs them locally).

services:
  router:
    image: eclipse/zenoh:1.10.2  # the router matching eclipse-zenoh==1.10.2
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports:
      - "7447:7447"
    ipc: shareable
    shm_size: "512m"
    restart: unless-stopped

  recorder:
    build: .
    image: pide:latest
    depends_on: [router]
    environment:
      PIDE_ZENOH_MODE: client
      PIDE_CONNECT: tcp/router:7447
    ipc: "service:router"
    volumes:
      - ./runs:/app/runs
    command: ["pide", "recorder", "--run", "${RUN:-compose}", "--out", "/app/runs/", "--exit-on-end"]

  controller:
    image: pide:latest
    depends_on: [router, recorder]
    environment:
      PIDE_ZENOH_MODE: client
      PIDE_CONNECT: tcp/router:7447
      PIDE_SHADOW: "${SHADOW:-}"
    ipc: "service:router"
    command: ["pide", "controller", "--run", "${RUN:-compose}", "--backend", "${BACKEND:-exact}", "--exit-on-end"]

  plant:
    image: pide:latest
    depends_on: [router, recorder, controller]
    environment:
      PIDE_ZENOH_MODE: client
      PIDE_CONNECT: tcp/router:7447
    ipc: "service:router"
    command: ["pide", "plant", "--run", "${RUN:-compose}", "--scenario", "${SCENARIO:-paper-d2}", "--T", "${T:-16}", "--mode", "${MODE:-lockstep}", "--rate", "${RATE:-200}", "--wait-for", "controller,recorder", "--wait-timeout", "120"]
