#!/usr/bin/env bash
# Writes the mutual-TLS deployment that docker-compose.secure.yml mounts into deploy/tls/: a CA,
# one certificate per role, one `actor-pool` certificate that the actor service's replicas share,
# and the router's configuration (`tap deploy tls`; see deploy/README.md). The certificates are
# valid for the router's names inside compose (`router`) and on this host (`localhost`,
# `127.0.0.1`); more names, and certificates bound to one actor id each for actors on other
# hosts, are `tap deploy tls` arguments passed through:
#
#   deploy/make-tls.sh [--force] [--dir DIR (then TAP_TLS_DIR=DIR for compose)] [--router-name router,localhost,127.0.0.1,HOST]
#                      [--actor host1-a,...] [--days N]
#
# Keys are readable inside a folder only you may enter, because the containers run as another
# user and get each file bind-mounted as a docker secret; ca.key stays private and is not
# mounted anywhere (it makes new certificates: keep it off the hosts). The `tap` that writes
# them is $TAP_BIN, else `tap` on the PATH, else the image ($TAP_IMAGE, default tap:latest).
# Existing files are kept unless --force, which makes a new CA and new certificates: run it after
# an upgrade of tap whose access rules changed (the router's configuration is made from them).
set -euo pipefail
force=0
dir="$(cd "$(dirname "$0")" && pwd)/tls"
extra=()
while [ $# -gt 0 ]; do
  case "$1" in
    --force) force=1; shift ;;
    --dir) dir=$2; shift 2 ;;
    *) extra+=("$1"); shift ;;
  esac
done
if [ -f "$dir/router-tls.json5" ] && [ "$force" = 0 ]; then
  echo "make-tls: $dir exists (use --force to replace it)" >&2
  exit 0
fi
mkdir -p "$dir"
chmod 700 "$dir"
dir=$(cd "$dir" && pwd)
args=(deploy tls --actor-pool --keys-readable --cert-dir-in-config /run/secrets "${extra[@]}")
if [ -n "${TAP_BIN:-}" ]; then
  "$TAP_BIN" "${args[@]}" --out "$dir"
elif command -v tap >/dev/null 2>&1; then
  tap "${args[@]}" --out "$dir"
else
  docker run --rm --user "$(id -u):$(id -g)" -v "$dir:/out" "${TAP_IMAGE:-tap:latest}" \
    "${args[@]}" --out /out
fi
echo "make-tls: wrote $dir (mounted by docker-compose.secure.yml; keep ca.key off the hosts)" >&2
