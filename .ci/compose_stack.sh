#!/usr/bin/env bash
# The compose stack for real: engine, image, the plain and the secure run of docker-compose.yml to their end.
#
#   bash .ci/compose_stack.sh            # from anywhere; .ci/run calls it after the test suite
#
# 1. Installs Docker's engine and compose from Debian (docker.io, docker-compose, mmdebstrap) when missing
#    (root and apt-get needed), and starts dockerd (overlay2, no systemd) only if no daemon answers; a daemon
#    it started is stopped at the end, on failure too. Only where no engine can run at all does it skip,
#    with one line starting "SKIP".
# 2. python:3.11-slim (the Dockerfile's base): used if present, else pulled, else (no registry) made here
#    from Debian bookworm's python3 3.11 with mmdebstrap and `docker import`, trusting this host's CA
#    bundle (for networks that re-sign TLS, as on the project's machines).
# 3. Builds the image (`compose build router`), then runs bare `compose up` (plain) and
#    `compose --profile secure up <the four secure services>`, each with a fresh RUN id, recordings and
#    certificates in a temporary directory, host ports that are free, under a deadline: each `up` must
#    return by itself; then every container's exit code must be 0 and the recording complete with
#    states = controls + 1 and 0 lost (.ci/check_mcap.py, with the project's own MCAP reader), and
#    `compose down` must leave no container of the project.
#
# Environment: COMPOSE (the compose command; default `docker compose` if that works, else `docker-compose`),
# PYTHON (the interpreter with the project installed; default .venv/bin/python), T (horizon of each run,
# default 16: 3200 steps), STACK_TIMEOUT (seconds for each `up`, default 300).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD

t0=$(date +%s)
say() { echo "compose_stack: $*"; }
elapsed() { echo $(( $(date +%s) - $1 )); }
skip() { echo "SKIP compose_stack: $* (docker compose up was NOT run)"; exit 0; }

PYTHON=${PYTHON:-$ROOT/.venv/bin/python}
[ -x "$PYTHON" ] || { say "no Python with the project at $PYTHON (set PYTHON)"; exit 1; }
T=${T:-16}
STEPS=$("$PYTHON" -c "import sys; print(round(float(sys.argv[1]) / 0.005))" "$T")   # the presets' control period
STACK_TIMEOUT=${STACK_TIMEOUT:-300}

# --------------------------------------------------------------------------------------------- engine
have() { command -v "$1" >/dev/null 2>&1; }
if ! have dockerd || ! have docker || ! have mmdebstrap \
   || { [ -z "${COMPOSE:-}" ] && ! have docker-compose && ! docker compose version >/dev/null 2>&1; }; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    t=$(date +%s)
    say "installing docker.io docker-compose mmdebstrap (Debian)"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq docker.io docker-compose mmdebstrap \
      >/dev/null) || say "apt-get install failed"
    say "packages: $(elapsed "$t") s"
  fi
fi
command -v docker >/dev/null 2>&1 || skip "no docker command and it could not be installed"

WORK=$(mktemp -d /tmp/pide-compose-stack.XXXXXX)
DOCKERD_PID=""
PROJECT="pidestack$$"
cleanup() {
  local rc=$?
  if [ -n "${COMPOSE_CMD:-}" ]; then
    for prof in "" "--profile secure"; do
      # shellcheck disable=SC2086
      $COMPOSE_CMD -p "$PROJECT" $prof down --remove-orphans -t 5 >/dev/null 2>&1 || true
    done
  fi
  if [ -n "$DOCKERD_PID" ]; then
    say "stopping the dockerd this script started (pid $DOCKERD_PID)"
    kill "$DOCKERD_PID" 2>/dev/null || true
    for _ in $(seq 1 60); do kill -0 "$DOCKERD_PID" 2>/dev/null || break; sleep 0.5; done
    if kill -0 "$DOCKERD_PID" 2>/dev/null; then
      say "dockerd did not stop in 30 s: SIGKILL"
      kill -9 "$DOCKERD_PID" || true
    fi
  fi
  rm -rf "$WORK" 2>/dev/null || true
  say "total $(elapsed "$t0") s, exit $rc"
  exit $rc
}
trap cleanup EXIT
trap 'exit 130' INT TERM

if ! timeout 20 docker info >/dev/null 2>&1; then
  command -v dockerd >/dev/null 2>&1 || skip "no Docker daemon answers and dockerd is not installed"
  [ "$(id -u)" = 0 ] || skip "no Docker daemon answers and starting one needs root"
  say "starting dockerd (overlay2), log $WORK/dockerd.log"
  dockerd --storage-driver=overlay2 >"$WORK/dockerd.log" 2>&1 &
  DOCKERD_PID=$!
  for _ in $(seq 1 60); do
    timeout 5 docker info >/dev/null 2>&1 && break
    kill -0 "$DOCKERD_PID" 2>/dev/null || break
    sleep 1
  done
  if ! timeout 5 docker info >/dev/null 2>&1; then
    tail -n 5 "$WORK/dockerd.log" | sed 's/^/  dockerd: /'
    DOCKERD_PID_DEAD=$DOCKERD_PID
    kill -0 "$DOCKERD_PID" 2>/dev/null || DOCKERD_PID=""
    skip "dockerd (pid $DOCKERD_PID_DEAD) did not come up: no engine can run here"
  fi
fi

if [ -n "${COMPOSE:-}" ]; then COMPOSE_CMD=$COMPOSE
elif docker compose version >/dev/null 2>&1; then COMPOSE_CMD="docker compose"
elif command -v docker-compose >/dev/null 2>&1; then COMPOSE_CMD=docker-compose
else skip "neither 'docker compose' nor 'docker-compose' is installed"; fi
say "engine $(docker version -f '{{.Server.Version}}' 2>/dev/null)," \
    "compose: $COMPOSE_CMD ($($COMPOSE_CMD version --short 2>/dev/null || true))"

# ----------------------------------------------------------------------------------------- base image
BASE=$(sed -n 's/^FROM \([^ ]*\).*/\1/p' Dockerfile | head -n 1)
if docker image inspect "$BASE" >/dev/null 2>&1; then
  say "base image $BASE: present"
elif timeout 120 docker pull -q "$BASE" >/dev/null 2>&1; then
  say "base image $BASE: pulled"
else
  command -v mmdebstrap >/dev/null 2>&1 || { say "$BASE cannot be pulled and mmdebstrap is missing"; exit 1; }
  t=$(date +%s)
  say "base image $BASE cannot be pulled: making a stand-in from Debian bookworm (python3 3.11) with mmdebstrap"
  # python and pip on PATH as in the python image; pip may install into the system Python (no PEP 668
  # marker); the host's CA bundle, so that pip reaches PyPI where the network re-signs TLS
  CA=/etc/ssl/certs/ca-certificates.crt
  mmdebstrap --quiet --variant=apt --include=python3,python3-pip,ca-certificates \
    --customize-hook='rm -f "$1"/usr/lib/python3.*/EXTERNALLY-MANAGED' \
    --customize-hook='ln -sf /usr/bin/python3 "$1"/usr/local/bin/python; ln -sf /usr/bin/pip3 "$1"/usr/local/bin/pip' \
    --customize-hook="[ ! -s $CA ] || cp $CA \"\$1\"/etc/ssl/certs/" \
    --customize-hook='rm -rf "$1"/var/lib/apt/lists/* "$1"/var/cache/apt/*' \
    bookworm - http://deb.debian.org/debian 2>"$WORK/mmdebstrap.log" \
    | docker import --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
        --change 'CMD ["python3"]' - "$BASE" >/dev/null \
    || { tail -n 20 "$WORK/mmdebstrap.log"; say "could not make the stand-in $BASE"; exit 1; }
  say "base image stand-in: $(elapsed "$t") s"
fi

# ---------------------------------------------------------------------------------------------- image
t=$(date +%s)
if ! $COMPOSE_CMD -p "$PROJECT" build router >"$WORK/build.log" 2>&1; then
  tail -n 30 "$WORK/build.log"; say "image build failed"; exit 1
fi
say "image build: $(elapsed "$t") s"

# ---------------------------------------------------------------------------------------------- stacks
free_port() { "$PYTHON" -c "import socket; s = socket.socket(); s.bind(('127.0.0.1', 0)); print(s.getsockname()[1])"; }
export PIDE_UID PIDE_GID PIDE_PORT PIDE_SECURE_PORT PIDE_RUNS PIDE_CERTS RUN T
PIDE_UID=$(id -u)
PIDE_GID=$(id -g)
PIDE_PORT=$(free_port)
PIDE_SECURE_PORT=$(free_port)
PIDE_RUNS=$WORK/runs
PIDE_CERTS=$WORK/certs
mkdir -p "$PIDE_RUNS"

# stack NAME ROUTER_SERVICE [compose arguments before up] -- [services]
stack() {
  local name=$1 router=$2; shift 2
  local pre=() svcs=()
  while [ $# -gt 0 ] && [ "$1" != "--" ]; do pre+=("$1"); shift; done
  [ $# -gt 0 ] && shift
  svcs=("$@")
  RUN="ci-$name-$(date +%s)-$$"
  local log="$WORK/$name.log" t rc
  t=$(date +%s)
  say "$name: RUN=$RUN $COMPOSE_CMD ${pre[*]} up ${svcs[*]}"
  set +e
  timeout "$STACK_TIMEOUT" $COMPOSE_CMD -p "$PROJECT" "${pre[@]}" up --no-color "${svcs[@]}" >"$log" 2>&1 </dev/null
  rc=$?
  set -e
  local took; took=$(elapsed "$t")
  if [ "$rc" = 124 ]; then
    tail -n 40 "$log"; say "$name: 'up' did not return within $STACK_TIMEOUT s"; return 1
  fi
  # every container of the run, with its exit code (v1 and v2 both label containers with project and service)
  local codes bad=0
  codes=$(docker ps -a --filter "label=com.docker.compose.project=$PROJECT" \
            --format '{{.Label "com.docker.compose.service"}}' | sort | while read -r svc; do
            id=$(docker ps -aq --filter "label=com.docker.compose.project=$PROJECT" \
                   --filter "label=com.docker.compose.service=$svc" | head -n 1)
            echo "$svc=$(docker inspect -f '{{.State.Status}}:{{.State.ExitCode}}' "$id")"
          done | tr '\n' ' ')
  say "$name: up returned $rc after $took s; containers: $codes"
  for c in $codes; do case "$c" in *=exited:0) ;; *) bad=1 ;; esac; done
  [ -n "$codes" ] || bad=1
  if [ "$rc" != 0 ] || [ "$bad" != 0 ]; then tail -n 60 "$log"; say "$name: a node failed"; return 1; fi
  grep -h "pide router: run" "$log" | sed -e 's/\x1b\[[0-9;]*[A-Za-z]//g' -e 's/^/  /' | cut -c1-200 || true
  "$PYTHON" .ci/check_mcap.py "$PIDE_RUNS" "$RUN" "$STEPS" || { say "$name: the recording is wrong"; return 1; }
  $COMPOSE_CMD -p "$PROJECT" "${pre[@]}" down --remove-orphans -t 5 >"$WORK/$name-down.log" 2>&1 \
    || { cat "$WORK/$name-down.log"; say "$name: down failed"; return 1; }
  left=$(docker ps -aq --filter "label=com.docker.compose.project=$PROJECT" | wc -l)
  [ "$left" = 0 ] || { say "$name: $left containers left after down"; return 1; }
  say "$name: ok ($took s for up)"
}

stack plain router --
stack secure router-secure --profile secure -- router-secure recorder-secure controller-secure plant-secure
ls -l "$PIDE_CERTS" | tail -n +2 | awk '{print "  certs: " $1 " " $3 " " $NF}' | head -n 3
say "plain and secure stacks ran to their end: every node exit 0, recordings complete, 0 lost"
