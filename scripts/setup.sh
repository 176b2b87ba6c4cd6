#!/usr/bin/env bash
# Idempotent set-up for eve_gym on a fresh Debian 12 machine (run as root, or with sudo available).
# 1. Vulkan loader + Mesa lavapipe >= 24.3 from bookworm-backports (SAPIEN's CPU renderer needs
#    VK_KHR_external_semaphore_fd; Debian 12's Mesa 22.3 fails with "failed to find a rendering device").
# 2. A Python 3.11 venv in .venv with eve_gym installed editable, with its test extras.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PY=${PYTHON:-python3.11}
SUDO=""
if [ "$(id -u)" != 0 ]; then SUDO="sudo"; fi

have_mesa() {
  # lavapipe >= 24.3 installed?
  local v
  v=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true)
  [ -n "$v" ] && dpkg --compare-versions "$v" ge 24.3
}

if ! have_mesa || ! dpkg -s libvulkan1 >/dev/null 2>&1; then
  echo "[setup] installing Vulkan loader and Mesa lavapipe from bookworm-backports"
  codename=$(. /etc/os-release && echo "${VERSION_CODENAME:-bookworm}")
  if ! grep -rqs "${codename}-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
    # Reuse the mirror apt already uses for the main suite.
    uri=$(grep -rhoE '^URIs:\s*\S+' /etc/apt/sources.list.d/*.sources 2>/dev/null | head -1 | awk '{print $2}')
    [ -n "$uri" ] || uri=$(grep -hoE '^deb\s+\S+' /etc/apt/sources.list 2>/dev/null | head -1 | awk '{print $2}')
    [ -n "$uri" ] || uri="http://deb.debian.org/debian"
    $SUDO tee /etc/apt/sources.list.d/backports.sources >/dev/null <<SRC
Types: deb
URIs: ${uri}
Suites: ${codename}-backports
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
SRC
  fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libvulkan1 ffmpeg >/dev/null
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq -t "${codename}-backports" mesa-vulkan-drivers >/dev/null
fi

# Debian's chromium: tests/eval/test_html_report.py renders report.html in it (headless).
if ! command -v chromium >/dev/null 2>&1; then
  echo "[setup] installing chromium (headless browser for the report test)"
  $SUDO apt-get update -qq  # NOTE: the block above runs apt-get update only when Mesa is missing
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq chromium >/dev/null
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "[setup] creating $VENV"
  $PY -m venv "$VENV"
fi
# Re-install only when the dependency declarations changed (idempotent and fast on re-runs).
stamp="$VENV/.eve_gym_setup_stamp"
want=$(cat setup.cfg pyproject.toml scripts/setup.sh 2>/dev/null | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  echo "[setup] $VENV up to date"
  exit 0
fi
P="$VENV/bin/python -m pip"
$P install -q --upgrade pip
# torch first and pinned: 2.13.0 is a CPU wheel on this machine's disk; anything unpinned pulls CUDA builds.
$P install -q "torch==2.13.0" "numpy<2"
# the extras the test suite needs: test tools and every optional part (Ray, SB3, reports, videos, demos, remote)
$P install -q -e ".[test,all]"
# sapien requires opencv-python, we want the headless build; both ship cv2/, so the headless wheel
# (same version) is reinstalled last and owns cv2/. pip check still lists nothing: both are installed.
$P install -q --force-reinstall --no-deps "opencv-python-headless==4.11.0.86"
$VENV/bin/python -c "import cv2, torch, mani_skill, sapien; print('[setup] ok: torch', torch.__version__, 'cv2', cv2.__version__)"
echo "$want" > "$stamp"
