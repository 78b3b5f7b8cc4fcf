#!/usr/bin/env bash
# Installs what tests/test_human_browser.py and MuJoCo's CPU rendering need:
# Debian's chromium (Playwright's own browser download cannot work here), libosmesa6
# (MUJOCO_GL=osmesa), and Python playwright plus the app's own dependencies.
# Idempotent; run as root (or with sudo available). Usage: bash scripts/install_browser_test_deps.sh
set -euo pipefail

SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi

need_apt=()
[ -x /usr/bin/chromium ] || need_apt+=(chromium)
dpkg -s libosmesa6 >/dev/null 2>&1 || need_apt+=(libosmesa6)
if [ "${#need_apt[@]}" -gt 0 ]; then
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need_apt[@]}"
fi

PYTHON="${PYTHON:-python}"
"$PYTHON" -m pip install -q "playwright>=1.50,<2" "fastapi>=0.115,<1" "uvicorn>=0.30,<1" "httpx>=0.27,<1" "pillow>=10,<14"
# No `playwright install`: it downloads a browser build, which cannot work here; the test
# launches Debian's /usr/bin/chromium through executable_path instead.
/usr/bin/chromium --version 2>/dev/null || true
"$PYTHON" -c "import playwright, fastapi, uvicorn; print('playwright', playwright.__version__ if hasattr(playwright, '__version__') else 'ok')"
