#!/usr/bin/env bash
# Debian packages the project needs: off-screen OpenGL for MuJoCo's CPU renderer (OSMesa), and
# headless Chromium with its WebDriver for the live page's browser test (tests/test_ui.py), and
# HAProxy for the scale-out failover test (tests/test_haproxy_failover.py, docs/serving.md).
set -euo pipefail
need=()
dpkg -s libosmesa6 >/dev/null 2>&1 || need+=(libosmesa6)
dpkg -s libgl1 >/dev/null 2>&1 || need+=(libgl1)
dpkg -s chromium >/dev/null 2>&1 || need+=(chromium)
dpkg -s chromium-driver >/dev/null 2>&1 || need+=(chromium-driver)
dpkg -s haproxy >/dev/null 2>&1 || need+=(haproxy)
if [ ${#need[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}"
fi
