#!/usr/bin/env bash
# Installs e3pose on a fresh Debian/Ubuntu laptop beside the scanner.
# Idempotent: running it again upgrades the binary, the unit and the runbook,
# and keeps the existing configuration, token, TLS files and recordings.
# It does not start the service unless asked (--start, or "y" at the prompt).
#
#   sudo deploy/install.sh [--binary PATH] [--model DIR] [--start]
#
# --binary  the e3pose binary (default: target/release/e3pose; build it with
#           `cargo build --release -p e3pose-server`)
# --model   a model bundle directory to install as a new version and make
#           current (default: models/default); see the runbook for rollback
# --start   enable and start the service after `e3pose check` passes, without
#           asking (otherwise it asks when run from a terminal, and does not start)
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/.." && pwd)"
binary="$repo/target/release/e3pose"
model="$repo/models/default"
start=no

while [ $# -gt 0 ]; do
  case "$1" in
    --binary) binary="$2"; shift 2 ;;
    --model) model="$2"; shift 2 ;;
    --start) start=yes; shift ;;
    -h|--help) sed -n '2,15p' "$0"; exit 0 ;;
    *) echo "install.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done

if [ "$(id -u)" -ne 0 ]; then
  echo "install.sh: run as root (sudo)" >&2
  exit 1
fi
if [ ! -x "$binary" ]; then
  echo "install.sh: no e3pose binary at $binary; build it first: cargo build --release -p e3pose-server" >&2
  exit 1
fi
if [ ! -f "$model/manifest.json" ] || [ ! -f "$model/weights.safetensors" ]; then
  echo "install.sh: $model is not a model bundle (manifest.json + weights.safetensors)" >&2
  exit 1
fi

step() { printf '==> %s\n' "$*"; }

step "system packages (Vulkan loader and Mesa drivers; the NVIDIA driver is installed separately)"
if command -v apt-get >/dev/null; then
  DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
    libvulkan1 mesa-vulkan-drivers ca-certificates openssl
fi

step "service user e3pose (no login, no home directory to write)"
if ! id -u e3pose >/dev/null 2>&1; then
  useradd --system --user-group --home-dir /var/lib/e3pose --no-create-home \
    --shell /usr/sbin/nologin e3pose
fi
# GPU device nodes (/dev/dri/*) belong to the video and render groups.
for g in video render; do
  if getent group "$g" >/dev/null; then
    usermod -a -G "$g" e3pose
  fi
done

step "directories"
# Binary and models: root-owned, readable by the service, not writable by it.
install -d -o root -g root -m 0755 /opt/e3pose /opt/e3pose/models
# Configuration and secrets: root writes, the service group reads.
install -d -o root -g e3pose -m 0750 /etc/e3pose
# Recordings hold patient images: the service user alone.
install -d -o e3pose -g e3pose -m 0700 /var/lib/e3pose /var/lib/e3pose/recordings

step "binary /usr/local/bin/e3pose"
install -o root -g root -m 0755 "$binary" /usr/local/bin/e3pose.new
mv -f /usr/local/bin/e3pose.new /usr/local/bin/e3pose

step "model bundle"
model_id="$(sed -n 's/.*"model_id"[[:space:]]*:[[:space:]]*"\([^"]*\)".*/\1/p' "$model/manifest.json" | head -n 1)"
if [ -z "$model_id" ]; then
  model_id="model-$(sha256sum "$model/weights.safetensors" | cut -c1-12)"
fi
# Everything the server reads from a bundle: the networks, the confidence
# calibration and the eye stage it names. The version directory is named by
# the id and a digest of these, so a bundle recalibrated under the same id
# installs as a new version and the old one stays for rollback.
bundle_files=(manifest.json weights.safetensors)
if [ -f "$model/confidence.json" ]; then
  bundle_files+=(confidence.json)
fi
if [ -f "$model/eye-stage/manifest.json" ]; then
  bundle_files+=(eye-stage/manifest.json eye-stage/weights.safetensors)
fi
digest="$(cd "$model" && sha256sum "${bundle_files[@]}" | sha256sum | cut -c1-12)"
dest="/opt/e3pose/models/$model_id-$digest"
if [ ! -d "$dest" ]; then
  # Copied aside and renamed whole: an interrupted copy is never "current".
  rm -rf "$dest.partial"
  for f in "${bundle_files[@]}" MODEL_CARD.md; do
    if [ -f "$model/$f" ]; then
      install -D -o root -g root -m 0644 "$model/$f" "$dest.partial/$f"
    fi
  done
  chmod -R u=rwX,go=rX "$dest.partial"
  mv -T "$dest.partial" "$dest"
fi
# "current" is a symlink: switching models (and rolling back) is one ln -sfn.
ln -sfn "$dest" /opt/e3pose/models/current.new
mv -Tf /opt/e3pose/models/current.new /opt/e3pose/models/current
echo "    current model: $model_id"

step "configuration /etc/e3pose/e3pose.toml (kept if present)"
if [ ! -f /etc/e3pose/e3pose.toml ]; then
  sed -e 's#^dir = "models/default"#dir = "/opt/e3pose/models/current"#' \
      -e 's#^dir = "recordings"#dir = "/var/lib/e3pose/recordings"#' \
      -e 's#^\# token_file = "/etc/e3pose/token"#token_file = "/etc/e3pose/token"#' \
      "$here/e3pose.toml" > /etc/e3pose/e3pose.toml.new
  chown root:e3pose /etc/e3pose/e3pose.toml.new
  chmod 0640 /etc/e3pose/e3pose.toml.new
  mv /etc/e3pose/e3pose.toml.new /etc/e3pose/e3pose.toml
fi

step "bearer token /etc/e3pose/token (kept if present; a new config requires it)"
if [ ! -f /etc/e3pose/token ]; then
  umask 077
  openssl rand -hex 32 > /etc/e3pose/token.new
  chown root:e3pose /etc/e3pose/token.new
  chmod 0640 /etc/e3pose/token.new
  mv /etc/e3pose/token.new /etc/e3pose/token
fi

step "systemd unit and runbook"
install -o root -g root -m 0644 "$here/e3pose.service" /etc/systemd/system/e3pose.service
install -o root -g root -m 0644 "$here/RUNBOOK.md" /opt/e3pose/RUNBOOK.md
if command -v systemctl >/dev/null && [ -d /run/systemd/system ]; then
  systemctl daemon-reload
fi

step "pre-exam check (as the service user)"
check_ok=yes
running=no
if command -v systemctl >/dev/null && systemctl is-active --quiet e3pose 2>/dev/null; then
  running=yes
  echo "    e3pose is running, so its ports are taken and the check would fail on them."
  echo "    Restart it onto the new binary when no exam is on:"
  echo "      sudo systemctl stop e3pose && sudo -u e3pose e3pose check --config /etc/e3pose/e3pose.toml && sudo systemctl start e3pose"
elif ! runuser -u e3pose -- /usr/local/bin/e3pose check --config /etc/e3pose/e3pose.toml; then
  check_ok=no
  echo "    e3pose check failed: fix the FAIL lines above before starting the service"
fi

if [ "$running" = yes ]; then
  echo "Installed; the running service keeps the old binary until it is restarted (see above)."
  exit 0
fi
if [ "$start" = no ] && [ -t 0 ]; then
  read -r -p "Enable and start e3pose now? [y/N] " answer
  case "$answer" in y|Y|yes) start=yes ;; esac
fi
if [ "$start" = yes ]; then
  if [ "$check_ok" = no ]; then
    echo "install.sh: not starting: e3pose check failed" >&2
    exit 1
  fi
  systemctl enable --now e3pose
  systemctl --no-pager status e3pose || true
else
  echo "Installed, not started. Start with: sudo systemctl enable --now e3pose"
fi
