#!/usr/bin/env bash
# Builds the tap image: stages the `tap` binary, the libtorch libraries it links (the ones
# Debian's base does not provide, as `ldd` resolves them), the configs, the zenoh configs and
# the tactile tasks' data into deploy/image/ (git-ignored), then runs `docker build` on it with
# deploy/Dockerfile. The binary is built on the host (cargo, scripts/setup.sh's libtorch) so the
# image gets exactly the code and libtorch that the tests ran against.
#
#   deploy/build-image.sh [--binary PATH] [--tag TAG]
#     --binary  the tap binary to ship (default: target/release/tap, built if missing)
#     --tag     the image tag (default: tap:latest)
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
binary=""
tag=tap:latest
while [ $# -gt 0 ]; do
  case "$1" in
    --binary) binary=$2; shift 2 ;;
    --tag) tag=$2; shift 2 ;;
    *) echo "build-image: unknown argument $1" >&2; exit 2 ;;
  esac
done
if [ -z "$binary" ]; then
  binary="$root/target/release/tap"
  if [ ! -x "$binary" ]; then
    bash "$root/scripts/setup.sh"
    (cd "$root" && cargo build --release --locked --bin tap)
  fi
fi
[ -x "$binary" ] || { echo "build-image: no executable at $binary" >&2; exit 1; }
[ -d "$root/.deps/data" ] || bash "$root/scripts/setup.sh"

bash "$root/deploy/base-image.sh"

stage="$root/deploy/image"
rm -rf "$stage"
mkdir -p "$stage/rootfs/usr/local/bin" "$stage/rootfs/opt/tap/lib" "$stage/rootfs/var/lib/tap"
# Debug info stays on the host; the image gets the code.
objcopy --strip-debug "$binary" "$stage/rootfs/usr/local/bin/tap"
# Every library the binary needs that is not in the base system's library folders: libtorch_cpu,
# libc10, libgomp and the two CUDA runtime stubs libtorch_cpu links.
ldd "$binary" | awk '$2 == "=>" && $3 ~ /^\// {print $3}' | while read -r lib; do
  case "$lib" in
    /lib/*|/lib64/*|/usr/lib/*) ;;
    *) cp -L "$lib" "$stage/rootfs/opt/tap/lib/" ;;
  esac
done
if ldd "$binary" | grep -q "not found"; then
  ldd "$binary" | grep "not found" >&2
  echo "build-image: the binary has unresolved libraries" >&2
  exit 1
fi
cp -r "$root/configs" "$stage/rootfs/opt/tap/configs"
cp -r "$root/deploy/zenoh" "$stage/rootfs/opt/tap/zenoh"
cp -r "$root/.deps/data" "$stage/rootfs/opt/tap/data"
rm -f "$stage"/rootfs/opt/tap/data/.tap-data-*

docker build --quiet -f "$root/deploy/Dockerfile" -t "$tag" "$stage" >/dev/null
echo "build-image: $tag ($(docker image inspect -f '{{.Size}}' "$tag" | awk '{printf "%.0f MB", $1/1e6}'))" >&2
