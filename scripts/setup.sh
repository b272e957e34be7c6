#!/usr/bin/env bash
# Set up dagpipe on a fresh Debian/Ubuntu machine: the system libraries Open3D
# needs (libusb, software Vulkan for headless rendering) and a virtualenv in
# .venv with the project installed in editable mode. Safe to run again.
# EXTRA_PACKAGES adds Debian packages (the tests add chromium, the headless
# browser that checks the HTML report).
set -euo pipefail
cd "$(dirname "$0")/.."

packages=(libusb-1.0-0 libvulkan1 mesa-vulkan-drivers ${EXTRA_PACKAGES:-})
missing=()
for p in "${packages[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    echo "setup: please install the Debian packages: ${missing[*]} (sudo apt-get install ...)" >&2
    exit 1
  fi
fi

python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# torch first, pinned, so that the extras' open range (torch>=2.4) is already
# satisfied and pip does not fetch a multi-GB CUDA build; override for a GPU
# machine, e.g. TORCH_SPEC="torch>=2.4".
.venv/bin/python -m pip install -q "${TORCH_SPEC:-torch==2.13.0}"
.venv/bin/python -m pip install -q -e ".[all,defom,sam3,test,bench,docs]"
