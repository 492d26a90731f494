#!/usr/bin/env bash
# Debian packages the Python wheels need at run time but do not ship: libusb for Open3D (benchmarks and
# the Open3D cross-check test). Installs only what is missing, and only where it can (root + apt-get).
set -euo pipefail
need=()
for pkg in libusb-1.0-0; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
[ ${#need[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null; then
  echo "installing Debian packages: ${need[*]}"
  (apt-get install -y -qq "${need[@]}" >/dev/null 2>&1) || { apt-get update -qq >/dev/null && apt-get install -y -qq "${need[@]}" >/dev/null; }
else
  echo "note: missing Debian packages ${need[*]} (Open3D comparisons will be skipped); install them as root" >&2
fi
