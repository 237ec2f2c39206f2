# pide over a Zenoh router: plant, controller and recorder in client mode.
#
#   docker compose up                      # exact backend
#   BACKEND=deeponet docker compose up     # swap the applied backend
#   SHADOW=deeponet docker compose up      # exact applied, DeepONet as shadow (compared, never applied)
#   SCENARIO=paper-d1 T=30 docker compose up
#
# Secure profile (docs/SECURITY.md): the same run over mutual TLS with access control by role,
# on its own router. Make the certificates on the host first (the router needs its own role):
#
#   pide certs certs/ --role router
#   docker compose --profile secure up --attach-dependencies plant-secure
#
# The secure services live on their own network, where the secure router is named "router".
# Each secure container mounts the CA certificate and only its own certificate and key from
# ./certs (PIDE_CERTS overrides the directory), read-only; the router loads the same
# access-control policy as the nodes (services/acl/pide.json5).
#
# The routers' ports are published on the host's loopback only (127.0.0.1:7447 plain,
# 127.0.0.1:7448 secure): an unauthenticated router reachable from other hosts would let
# anyone who reaches it publish states, controls and end-of-run messages.
#
# The recorder writes runs/<RUN>.mcap into ./runs on the host. Shared memory: all services
# share the router's IPC namespace (ipc: service:router) and a 512 MiB /dev/shm, so Zenoh's
# shared-memory transport works between the containers.
# Each service's command is a one-line JSON list (tests/test_up_compose.py and
# tests/test_security_compose.py run them locally).

services:
  router:
    image: eclipse/zenoh:1.10.2  # the router matching eclipse-zenoh==1.10.2
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports:
      - "127.0.0.1:7447:7447"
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

  router-secure:
    profiles: ["secure"]
    image: eclipse/zenoh:1.10.2
    # the access-control policy file is a Zenoh config fragment; the --cfg values add mutual TLS
    command: ["--config", "/etc/pide/acl.json5", "--listen", "tls/0.0.0.0:7447", "--no-multicast-scouting", "--cfg", "transport/link/protocols:[\"tls\"]", "--cfg", "transport/link/tls/root_ca_certificate:\"/certs/ca.pem\"", "--cfg", "transport/link/tls/listen_certificate:\"/certs/router.pem\"", "--cfg", "transport/link/tls/listen_private_key:\"/certs/router.key\"", "--cfg", "transport/link/tls/enable_mtls:true", "--cfg", "transport/link/tls/close_link_on_expiration:true"]
    ports:
      - "127.0.0.1:7448:7447"
    networks:
      secure:
        aliases: [router]  # the name the secure nodes connect to, and a SAN of every pide certificate
    volumes:
      - ./services/acl/pide.json5:/etc/pide/acl.json5:ro
      - ${PIDE_CERTS:-./certs}/ca.pem:/certs/ca.pem:ro
      - ${PIDE_CERTS:-./certs}/router.pem:/certs/router.pem:ro
      - ${PIDE_CERTS:-./certs}/router.key:/certs/router.key:ro
    ipc: shareable
    shm_size: "512m"
    restart: unless-stopped

  recorder-secure:
    profiles: ["secure"]
    build: .
    image: pide:latest
    depends_on: [router-secure]
    environment:
      PIDE_ZENOH_MODE: client
      PIDE_CONNECT: tls/router:7447
      PIDE_TLS: /certs
    ipc: "service:router-secure"
    volumes:
      - ./runs:/app/runs
      - ${PIDE_CERTS:-./certs}/ca.pem:/certs/ca.pem:ro
      - ${PIDE_CERTS:-./certs}/recorder.pem:/certs/recorder.pem:ro
      - ${PIDE_CERTS:-./certs}/recorder.key:/certs/recorder.key:ro
    networks: [secure]
    command: ["pide", "recorder", "--run", "${RUN:-compose-secure}", "--out", "/app/runs/", "--exit-on-end"]

  controller-secure:
    profiles: ["secure"]
    image: pide:latest
    depends_on: [router-secure, recorder-secure]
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
    profiles: ["secure"]
    image: pide:latest
    depends_on: [router-secure, recorder-secure, controller-secure]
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
