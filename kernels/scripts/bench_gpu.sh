#!/usr/bin/env bash
# The GPU benchmark of issue 8, in one run on a machine with a GPU:
#   1. what the machine exposes (NVIDIA driver, Vulkan ICDs, wgpu's adapters);
#   2. the Rust bench, CPU and GPU backends on the same bundles (release build);
#   3. PyTorch + e3nn on CUDA on the same bundles, when torch sees CUDA.
#
#   bash kernels/scripts/bench_gpu.sh [BUNDLES_DIR] [ROUNDS]
#
# A machine that cannot reach crates.io can run a bench binary built
# elsewhere: BENCH_BIN=path/to/backends-<hash> (from
# `cargo bench -p e3pose-kernels --bench backends --no-run`). It loads
# libvulkan.so.1 at run time, so the machine needs the Vulkan loader and its
# vendor's ICD.
#
# BUNDLES_DIR holds light/ and paper/ (kernels/scripts/export_bench_bundles.py
# writes them; made here if missing and torch is importable). Every step says
# what it could not do instead of failing silently; the exit code is non-zero
# if the Rust GPU bench could not run.
set -uo pipefail
cd "$(dirname "$0")/../.."
bundles="${1:-/tmp/bench-bundles}"
rounds="${2:-10}"
py="${PYTHON:-python3}"
status=0

echo "== machine"
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv \
  || echo "nvidia-smi: not found"
for d in /usr/share/vulkan/icd.d /etc/vulkan/icd.d; do
  [ -d "$d" ] && echo "Vulkan ICDs in $d: $(ls "$d" | tr '\n' ' ')"
done
command -v vulkaninfo >/dev/null && vulkaninfo --summary 2>/dev/null | sed -n '/Devices:/,$p' | head -30 \
  || echo "vulkaninfo: not installed (the Rust bench lists wgpu's adapters below)"

echo "== bundles in $bundles"
if [ ! -f "$bundles/paper/manifest.json" ]; then
  if "$py" -c "import torch, e3nn" 2>/dev/null; then
    "$py" kernels/scripts/export_bench_bundles.py "$bundles" --configs light,paper || status=1
  else
    echo "no $bundles/paper and no torch+e3nn to export it: copy the bundles here first"
  fi
fi
bundles="$(cd "$bundles" 2>/dev/null && pwd)" || { echo "no bundle directory"; exit 1; }
# Absolute paths: cargo runs the bench from the kernels crate, bench_torch from train/.
set --
for c in light paper; do [ -f "$bundles/$c/manifest.json" ] && set -- "$@" "$bundles/$c"; done
[ $# -gt 0 ] || { echo "no bundle to bench"; exit 1; }

echo "== Rust: CPU and GPU backends (release)"
if [ -n "${BENCH_BIN:-}" ]; then
  "$BENCH_BIN" --rounds "$rounds" --adapter any "$@" || status=1
elif command -v cargo >/dev/null; then
  cargo bench -p e3pose-kernels --bench backends -- --rounds "$rounds" --adapter any "$@" || status=1
else
  echo "cargo: not found"; status=1
fi

echo "== PyTorch + e3nn on CUDA"
if "$py" -c "import torch, e3nn, sys; sys.exit(0 if torch.cuda.is_available() else 3)" 2>/dev/null; then
  for b in "$@"; do
    (cd train && "$py" bench_torch.py --bundle "$b" --device cuda --variants unet,e3_cached \
      --reps "$rounds" --warmup 2) || echo "bench_torch failed on $b"
  done
else
  echo "torch with CUDA and e3nn not importable with $py: PyTorch comparison skipped"
fi
exit $status
