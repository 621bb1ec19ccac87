#!/usr/bin/env bash
# Idempotent set-up of a fresh machine: system packages for rendering, .venv, the project.
# Called by ./run.sh and ./test.sh; safe to run again (each step is skipped when already done).
set -euo pipefail
cd "$(dirname "$0")/.."

say() { printf '[setup] %s\n' "$*" >&2; }
SUDO=""
if [ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null 2>&1; then SUDO="sudo"; fi

# ---------------------------------------------------------------- 1. Vulkan for SAPIEN rendering
# SAPIEN renders through Vulkan. Without a GPU driver it needs Mesa's lavapipe >= 23 (Debian 12's
# own Mesa 22.3 lacks descriptorBindingPartiallyBound); on Debian 12 that comes from bookworm-backports.
mesa_major() { dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null | sed -E 's/^([0-9]+:)?([0-9]+).*/\2/' || true; }
need_vulkan() {
  [ "${FOLDRL_SKIP_SYSTEM:-0}" = "1" ] && return 1
  command -v dpkg-query >/dev/null 2>&1 || return 1
  ls /usr/share/vulkan/icd.d/nvidia_icd.json /etc/vulkan/icd.d/nvidia_icd.json >/dev/null 2>&1 && return 1
  local major; major=$(mesa_major)
  [ -z "$major" ] && return 0
  [ "$major" -lt 23 ]
}
if need_vulkan; then
  if ! command -v apt-get >/dev/null 2>&1; then
    say "WARNING: no apt-get; install Mesa >= 23 (lavapipe) yourself for SAPIEN rendering"
  else
    . /etc/os-release
    if [ "${VERSION_CODENAME:-}" = "bookworm" ]; then
      list=/etc/apt/sources.list.d/foldrl-bookworm-backports.sources
      if [ ! -f "$list" ]; then
        # Same mirror as the machine's existing Debian sources (deb822 or one-line format).
        mirror=$(grep -hE '^URIs:' /etc/apt/sources.list.d/*.sources 2>/dev/null | grep -v security | head -n1 | awk '{print $2}' || true)
        if [ -z "$mirror" ]; then
          mirror=$(grep -hE '^deb [^ ]+ bookworm ' /etc/apt/sources.list 2>/dev/null | head -n1 | awk '{print $2}' || true)
        fi
        [ -n "$mirror" ] || { say "ERROR: cannot find the Debian mirror in /etc/apt sources"; exit 1; }
        say "adding bookworm-backports from $mirror"
        printf 'Types: deb\nURIs: %s\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' "$mirror" | $SUDO tee "$list" >/dev/null
      fi
      say "installing Mesa lavapipe from bookworm-backports (Vulkan on the CPU)"
      $SUDO apt-get update -qq
      DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq -t bookworm-backports \
        mesa-vulkan-drivers libdrm2 libdrm-amdgpu1 >/dev/null
      DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libvulkan1 >/dev/null
    else
      say "installing Mesa lavapipe (Vulkan on the CPU)"
      $SUDO apt-get update -qq
      DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
    fi
    say "Mesa Vulkan drivers: $(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || echo missing)"
  fi
fi

# ---------------------------------------------------------------- 2. the virtual environment
PY=${PYTHON:-}
if [ -z "$PY" ]; then
  for cand in python3.11 python3; do
    if command -v "$cand" >/dev/null 2>&1 && "$cand" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then PY=$cand; break; fi
  done
fi
[ -n "$PY" ] || { say "ERROR: Python 3.11 is required (set PYTHON=/path/to/python3.11)"; exit 1; }
if [ ! -x .venv/bin/python ]; then
  say "creating .venv with $PY"
  "$PY" -m venv .venv
fi

# ---------------------------------------------------------------- 3. the project and its pins
stamp=.venv/.foldrl-installed
want=$(cat pyproject.toml scripts/setup.sh | sha256sum | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null || true)" != "$want" ]; then
  say "installing foldrl and its pinned dependencies into .venv (first time: ~2 min)"
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e ".[test]"
  # wandb's sweep logic (`sweeps`, what `wandb[sweeps]` brings) declares numpy<2, which torch, SAPIEN
  # and Newton here cannot use; its own dependencies are pinned in pyproject.toml and it is installed
  # without its numpy pin. tests/test_sweeps.py runs the parts used (schema, grid, bayes) on numpy 2.
  .venv/bin/python -m pip install -q --no-deps "sweeps==0.3.0"
  echo "$want" > "$stamp"
fi
