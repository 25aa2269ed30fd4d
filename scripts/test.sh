#!/usr/bin/env bash
# The project's whole test suite: Rust (nextest), then the Python lint (ruff),
# the Python side (PyTorch + e3nn: exporter, equivariance, golden fixtures)
# and the interop tests against independent peers (grpcio, mcap).
# The Python venv is .venv unless E3POSE_VENV names another.
set -euo pipefail
cd "$(dirname "$0")/.."

# The Debian packages the suites use (a C compiler, Vulkan with Mesa's
# software driver, systemd-analyze, shellcheck, openssl, a headless Chromium,
# Python's venv). Installed here when missing, so this one command works on a
# fresh Debian machine; without root it names what to install and stops.
debian_packages=(build-essential pkg-config python3 python3-venv python3-pip ca-certificates
  mesa-vulkan-drivers libvulkan1 systemd shellcheck openssl chromium)
if command -v dpkg-query >/dev/null; then
  missing=()
  for p in "${debian_packages[@]}"; do
    if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed"; then
      missing+=("$p")
    fi
  done
  if [ ${#missing[@]} -gt 0 ]; then
    if [ "$(id -u)" -eq 0 ]; then
      echo "test.sh: installing missing Debian packages: ${missing[*]}" >&2
      export DEBIAN_FRONTEND=noninteractive
      apt-get update
      apt-get install -y --no-install-recommends "${missing[@]}"
    else
      echo "test.sh: missing Debian packages: ${missing[*]}" >&2
      echo "test.sh: install them (sudo apt-get install --no-install-recommends ${missing[*]}) or run this as root" >&2
      exit 1
    fi
  fi
else
  echo "test.sh: not a Debian system (no dpkg-query): make sure the equivalents of ${debian_packages[*]} are installed" >&2
fi
command -v cargo-nextest >/dev/null || cargo install --locked cargo-nextest
# Rust first (nextest also builds the e3pose, e3pose-sim and e3pose-lab
# binaries that the Python suites start).
cargo nextest run --workspace --no-fail-fast
# The networks again on the AVX2 and the portable code paths (a laptop
# without AVX-512), against the same golden fixtures and symmetry checks.
for isa in avx2 generic; do
  E3POSE_CPU_ISA=$isa cargo nextest run -p e3pose-kernels --no-fail-fast \
    --test golden --test equivariance --test engine
done

# E3POSE_TEST_LEAN_DISK=1 (what .ci/run sets: a one-shot clone on a disk
# shared with other machines, where two runs died of "No space left on
# device"): once the Rust suites have passed, the build tree is cut down to
# the three binaries the Python suites start before the multi-GB venv goes in.
target="${CARGO_TARGET_DIR:-target}"
if [ "${E3POSE_TEST_LEAN_DISK:-0}" = 1 ] && [ -d "$target/debug" ]; then
  keep="$(mktemp -d -p "$target")"
  for b in e3pose e3pose-sim e3pose-lab; do
    if [ -e "$target/debug/$b" ]; then mv "$target/debug/$b" "$keep/"; fi
  done
  rm -rf "$target/debug"
  mkdir -p "$target/debug"
  find "$keep" -mindepth 1 -maxdepth 1 -exec mv {} "$target/debug/" \;
  rmdir "$keep"
  echo "test.sh: build tree cut to the e3pose, e3pose-sim and e3pose-lab binaries ($(du -sh "$target" | cut -f1) left)" >&2
fi

venv="${E3POSE_VENV:-.venv}"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
# pip unpacks every wheel in TMPDIR before it installs any (PyPI's torch and
# its CUDA runtime wheels: about 3 GB on top of the 6 GB venv). Where /dev/shm
# has room, that transient copy stays in memory instead of on the disk.
pip_tmp=""
if [ -d /dev/shm ] && [ -w /dev/shm ] &&
  [ "$(df -Pk /dev/shm | awk 'NR == 2 { print $4 }')" -gt $((6 * 1024 * 1024)) ]; then
  pip_tmp="$(mktemp -d -p /dev/shm e3pose-pip.XXXXXX)"
fi
TMPDIR="${pip_tmp:-${TMPDIR:-/tmp}}" "$venv/bin/python" -m pip install --quiet --no-cache-dir \
  --disable-pip-version-check -r train/requirements.txt -r tests/interop/requirements.txt
[ -z "$pip_tmp" ] || rm -rf "$pip_tmp"
# The Python lint (the rules are in train/pyproject.toml).
"$venv/bin/python" -m ruff check train
# Separate runs: each suite has its own conftest module.
"$venv/bin/python" -m pytest train/tests -q
"$venv/bin/python" -m pytest tests/interop -q
