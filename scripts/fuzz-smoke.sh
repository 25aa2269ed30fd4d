#!/usr/bin/env bash
# A short run of every bridge fuzz target (server/fuzz), on stable Rust with
# no sanitizer (`-s none`: the decoders are safe Rust, so libFuzzer looks for
# panics, overflows caught by debug assertions, hangs and runaway allocation).
#
#   bash scripts/fuzz-smoke.sh                 # 60 s per target
#   E3POSE_FUZZ_SECONDS=300 bash scripts/fuzz-smoke.sh
#   E3POSE_FUZZ_LOG_DIR=server/fuzz/logs bash scripts/fuzz-smoke.sh   # keep the logs (to commit them)
#
# Each target starts from its committed corpus (server/fuzz/corpus/<target>),
# read-only: what the run finds goes to a scratch corpus, so a smoke run never
# changes the checkout. `E3POSE_FUZZ_GROW=1` writes new inputs into the
# committed corpus instead (to grow it on purpose, then commit it). A crash
# fails the script and leaves its input under server/fuzz/artifacts/.
set -euo pipefail
# The log folder is named from where the script was called.
log_dir="$(realpath -m "${E3POSE_FUZZ_LOG_DIR:-$(mktemp -d)}")"
cd "$(dirname "$0")/../server/fuzz"

seconds="${E3POSE_FUZZ_SECONDS:-60}"
targets=(erti_framer mrd_framer)
command -v cargo-fuzz >/dev/null || cargo install --locked cargo-fuzz
mkdir -p "$log_dir"
scratch="$(mktemp -d)"
trap 'rm -rf "$scratch"' EXIT

echo "fuzz-smoke: building ${targets[*]} (-s none, release with debug assertions)" >&2
start=$SECONDS
cargo fuzz build -s none -a
echo "fuzz-smoke: built in $((SECONDS - start)) s" >&2

for t in "${targets[@]}"; do
  corpus="corpus/$t"
  if [ ! -d "$corpus" ]; then
    echo "fuzz-smoke: no committed corpus at server/fuzz/$corpus" >&2
    exit 1
  fi
  if [ "${E3POSE_FUZZ_GROW:-0}" = 1 ]; then
    dirs=("$corpus")
  else
    mkdir -p "$scratch/$t"
    dirs=("$scratch/$t" "$corpus")
  fi
  log="$log_dir/$t.log"
  echo "fuzz-smoke: $t for ${seconds} s from $(find "$corpus" -type f | wc -l) corpus inputs; log $log" >&2
  {
    echo "# cargo fuzz run -s none -a $t ${dirs[*]} -- -max_total_time=$seconds"
    echo "# $(date -u +%Y-%m-%dT%H:%M:%SZ), $(rustc --version), $(cargo fuzz --version)"
  } >"$log"
  if ! cargo fuzz run -s none -a "$t" "${dirs[@]}" -- -max_total_time="$seconds" -print_final_stats=1 >>"$log" 2>&1; then
    tail -n 40 "$log" >&2
    echo "fuzz-smoke: $t FAILED (input under server/fuzz/artifacts/$t/)" >&2
    exit 1
  fi
  grep -E "^(Done|stat::number_of_executed_units|stat::average_exec_per_sec|stat::new_units_added|stat::peak_rss_mb)" "$log" >&2 || true
  grep -E "^#[0-9]+ +DONE" "$log" | tail -n 1 >&2 || true
done
echo "fuzz-smoke: no crash, hang or leak in ${targets[*]}" >&2
