#!/usr/bin/env bash
# The project's whole test suite: Rust (nextest), then the Python side
# (PyTorch + e3nn: exporter, equivariance, golden fixtures) and the interop
# tests against independent peers (grpcio, mcap).
# The Python venv is .venv unless E3POSE_VENV names another.
set -euo pipefail
cd "$(dirname "$0")/.."
venv="${E3POSE_VENV:-.venv}"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --no-cache-dir --disable-pip-version-check \
  -r train/requirements.txt -r tests/interop/requirements.txt
# nextest also builds the e3pose binary that the interop tests start.
cargo nextest run --workspace --no-fail-fast
# The networks again on the AVX2 and the portable code paths (a laptop
# without AVX-512), against the same golden fixtures and symmetry checks.
for isa in avx2 generic; do
  E3POSE_CPU_ISA=$isa cargo nextest run -p e3pose-kernels --no-fail-fast \
    --test golden --test equivariance --test engine
done
# Separate runs: each suite has its own conftest module.
"$venv/bin/python" -m pytest train/tests -q
"$venv/bin/python" -m pytest tests/interop -q
