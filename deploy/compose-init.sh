#!/bin/sh
# pide-compose-init: what a compose project needs before its router starts, done as root in the
# router's container, then the router itself as PIDE_UID:PIDE_GID (docker-compose.yml, deploy/*.yml).
#
#   pide-compose-init [--runs DIR] [--certs DIR] -- COMMAND...
#
# --runs DIR   the recordings directory (a bind mount of ./runs). Docker creates a missing bind
#              source as root; a new, empty, root-owned DIR is given to PIDE_UID:PIDE_GID, so the
#              recorder (which runs as that user) can write and the recordings belong to the
#              invoking user. Then DIR must be writable by that user, or this exits 2 saying so.
# --certs DIR  secure mode: the certificates directory (a bind mount of ./certs, or PIDE_CERTS).
#              Without DIR/ca.pem, `pide certs DIR --role router` makes the CA and the plant,
#              controller, recorder and router certificates, owned by PIDE_UID:PIDE_GID. A set
#              without the router's certificate is refused (exit 2): the router needs its own role.
#
# It is a one-shot step inside the router's container rather than a one-shot service, because
# `docker compose up --exit-code-from SERVICE` stops the whole project when any container exits,
# a finished one-shot service included (compose v1 1.29 and v2 2.26 alike).
set -eu

uid="${PIDE_UID:-1000}"
gid="${PIDE_GID:-1000}"
runs=""
certs=""
while [ $# -gt 0 ]; do
  case "$1" in
    --runs) runs="$2"; shift 2 ;;
    --certs) certs="$2"; shift 2 ;;
    --) shift; break ;;
    *) echo "pide-compose-init: unknown option $1 (expected --runs DIR, --certs DIR, then -- COMMAND)" >&2; exit 2 ;;
  esac
done
[ $# -gt 0 ] || { echo "pide-compose-init: no command after --" >&2; exit 2; }

as_user() { setpriv --reuid="$uid" --regid="$gid" --clear-groups -- "$@"; }

if [ -n "$runs" ]; then
  if [ "$(stat -c %u "$runs")" = 0 ] && [ -z "$(ls -A "$runs")" ]; then
    chown "$uid:$gid" "$runs"
  fi
  if ! as_user test -w "$runs"; then
    echo "pide-compose-init: the recordings directory (./runs) is not writable by uid $uid gid $gid;" \
         "set PIDE_UID and PIDE_GID to its owner (export PIDE_UID=\$(id -u) PIDE_GID=\$(id -g)) or chown it" >&2
    exit 2
  fi
fi

if [ -n "$certs" ]; then
  if [ ! -e "$certs/ca.pem" ]; then
    pide certs "$certs" --role router
    chown -R "$uid:$gid" "$certs"
  elif [ ! -e "$certs/router.pem" ] || [ ! -e "$certs/router.key" ]; then
    echo "pide-compose-init: $certs has a CA but no router certificate: make a new set with" \
         "'pide certs DIR --role router --force', or remove the directory and let compose make one" >&2
    exit 2
  fi
fi

exec setpriv --reuid="$uid" --regid="$gid" --clear-groups -- "$@"
