#!/usr/bin/env bash
# System packages the tests and services use, installed with apt where it exists:
#   postgresql          the service tests run on PostgreSQL as well as SQLite
#   libosmesa6, libegl1 off-screen rendering of clips (OSMesa on a CPU, EGL on a GPU)
#   chromium            the web UI tests drive a real headless Chromium
#   docker.io, docker-compose  build the image and run docker-compose.yml in containers
#   debootstrap         stand-in base images from Debian packages where no registry is reachable
# Packages already present are left alone; without apt, say what to install and go on.
# `scripts/system-packages.sh render` installs only the rendering libraries (what `make demo`
# needs: its rollout workers render clips off-screen).
set -euo pipefail
RENDER=(libosmesa6 libegl1 libegl-mesa0 libgl1-mesa-dri libgles2)
if [ "${1:-all}" = render ]; then
    PACKAGES=("${RENDER[@]}")
else
    PACKAGES=(postgresql "${RENDER[@]}" chromium docker.io docker-compose debootstrap)
fi
missing=()
for p in "${PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
if ! command -v apt-get >/dev/null; then
    echo "note: install ${missing[*]} with your package manager; the tests that need them are skipped" >&2
    exit 0
fi
SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO="sudo"
export DEBIAN_FRONTEND=noninteractive
echo "installing system packages: ${missing[*]}"
if ! $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null; then
    $SUDO apt-get update -qq
    $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi
