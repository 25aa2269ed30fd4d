#!/usr/bin/env bash
# Soak suite on a release build at HEAD, recording on (fsync per exchange).
set -euo pipefail
cd "$(dirname "$0")/../../.."
B=${E3POSE_BIN_DIR:-target/release}
OUT=docs/soak/recording-on-2026-12-25
REC=/tmp/soakrec
mkdir -p "$OUT"
commit=$(git rev-parse --short HEAD)
run() { # name sessions dashboard
  local name=$1 n=$2 dash=$3
  rm -rf "$REC"; mkdir -p "$REC"
  "$B/e3pose" serve --config deploy/e3pose.toml --backend cpu --workers 2 \
     --grpc-listen 127.0.0.1:50881 --http-listen 127.0.0.1:9391 --record-dir "$REC" \
     2> "/tmp/soak-$name.log" &
  local srv=$!
  for _ in $(seq 100); do curl -sf http://127.0.0.1:9391/readyz >/dev/null && break; sleep 0.3; done
  local subs=()
  if [ "$dash" = yes ]; then
    for _ in 1 2; do curl -sN http://127.0.0.1:9391/dashboard/events > /dev/null & subs+=($!); done
  fi
  echo "$(date -u +%T) $name: $n sessions, dashboard $dash (server $commit)"
  "$B/e3pose-sim" soak --server 127.0.0.1:50881 --sessions "$n" --duration 3m --tr 3s --out "$OUT/$name"
  for p in "${subs[@]:-}"; do [ -n "$p" ] && kill "$p" 2>/dev/null || true; done
  curl -s http://127.0.0.1:9391/readyz > "$OUT/$name/readyz.json" || true
  curl -s http://127.0.0.1:9391/metrics | grep -E "^e3pose_(recording|replies|http_connections)" > "$OUT/$name/metrics.txt" || true
  du -sb "$REC" | cut -f1 > "$OUT/$name/recorded-bytes.txt"
  kill -TERM "$srv"; wait "$srv" || true
  grep -c "recording write failed" "/tmp/soak-$name.log" > "$OUT/$name/recording-failures-in-log.txt" || true
}
run sessions-4 4 no
run sessions-4-dashboard-a 4 yes
run sessions-4-b 4 no
run sessions-4-dashboard-b 4 yes
run sessions-9 9 no
run sessions-12 12 no
run sessions-16 16 no
echo "$(date -u +%T) done"
