#!/usr/bin/env bash
# The Cortex-M toolchain and QEMU for the embedded tests (tests/test_cortexm.py), from Debian.
# Does nothing when they are already installed; fails when they cannot be installed.
set -euo pipefail
if command -v arm-none-eabi-gcc >/dev/null && command -v qemu-system-arm >/dev/null; then
  exit 0
fi
SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -q >/dev/null
$SUDO apt-get install -y -q --no-install-recommends \
  gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm >/dev/null
