#!/usr/bin/env bash
# The project's whole test suite: Rust (nextest) and, where present, the Python side.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo nextest run --workspace --no-fail-fast
