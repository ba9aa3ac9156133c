#!/usr/bin/env bash
# Makes the Dockerfile's base image, debian:bookworm-slim, on a machine that cannot pull it: a
# minimal Debian bookworm root filesystem from Debian's own packages (debootstrap, minbase),
# trimmed of documentation and package caches, imported and tagged as `debian:bookworm-slim`.
# Where the image can be pulled this script is not needed (`docker build` pulls it); where
# it already exists, it does nothing.
#
#   deploy/base-image.sh [TAG]      (default debian:bookworm-slim)
#   DEBIAN_MIRROR=http://...        (default: http://deb.debian.org/debian)
set -euo pipefail

tag=${1:-debian:bookworm-slim}
mirror=${DEBIAN_MIRROR:-http://deb.debian.org/debian}

if docker image inspect "$tag" >/dev/null 2>&1; then
  exit 0
fi
if ! command -v debootstrap >/dev/null; then
  echo "base-image: installing debootstrap (Debian package)" >&2
  if [ "$(id -u)" = 0 ]; then
    apt-get install -y -q debootstrap >/dev/null || { apt-get update -q >/dev/null && apt-get install -y -q debootstrap >/dev/null; }
  else
    sudo apt-get install -y -q debootstrap >/dev/null
  fi
fi

rootfs=$(mktemp -d /tmp/tap-rootfs.XXXXXX)
trap 'rm -rf "$rootfs"' EXIT
echo "base-image: debootstrap --variant=minbase bookworm from $mirror" >&2
debootstrap --variant=minbase bookworm "$rootfs" "$mirror" >"$rootfs.log" 2>&1 || {
  tail -20 "$rootfs.log" >&2
  exit 1
}
rm -f "$rootfs.log"
# What a -slim image leaves out: docs, man pages, locales, package lists and caches.
rm -rf "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/* "$rootfs"/usr/share/info/* \
  "$rootfs"/usr/share/locale/* "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/cache/apt/*.bin \
  "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/log/*
tar -C "$rootfs" --numeric-owner -c . | docker import \
  --change 'CMD ["bash"]' --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
  - "$tag" >/dev/null
echo "base-image: $tag ($(docker image inspect -f '{{.Size}}' "$tag" | awk '{printf "%.0f MB", $1/1e6}'))" >&2
