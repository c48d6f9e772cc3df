#!/usr/bin/env bash
# Doxygen, which reads rtalloc_embedded.h for the C API reference of the docs (docs/conf.py runs
# it), from Debian. Does nothing when it is already installed; fails when it cannot be installed.
set -euo pipefail
if command -v doxygen >/dev/null; then
  exit 0
fi
SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -q >/dev/null
$SUDO apt-get install -y -q --no-install-recommends doxygen >/dev/null
