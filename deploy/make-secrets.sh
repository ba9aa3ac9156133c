#!/usr/bin/env bash
# Writes one random password per role into deploy/secrets/<role> and the router's user/password
# dictionary into deploy/secrets/users.txt (`user:password` lines), for
# docker-compose.passwords.yml. Copy deploy/secrets/actor (and nothing else) to a host that should
# run actors. Existing files are kept unless --force.
#
#   deploy/make-secrets.sh [--force] [DIR]
set -euo pipefail
force=0
if [ "${1:-}" = --force ]; then force=1; shift; fi
dir=${1:-"$(cd "$(dirname "$0")" && pwd)/secrets"}
if [ -f "$dir/users.txt" ] && [ "$force" = 0 ]; then
  echo "make-secrets: $dir exists (use --force to replace it)" >&2
  exit 0
fi
mkdir -p "$dir"
chmod 700 "$dir"
: > "$dir/users.txt"
for role in replay learner evaluator actor observer; do
  password=$(head -c 24 /dev/urandom | base64 | tr -d '/+=')
  printf '%s\n' "$password" > "$dir/$role"
  printf '%s:%s\n' "$role" "$password" >> "$dir/users.txt"
done
# Readable inside the containers, which run as an unprivileged user; the folder keeps others out.
chmod 644 "$dir"/*
echo "make-secrets: wrote $dir (users.txt for the router, one password file per role)" >&2
