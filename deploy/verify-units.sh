#!/usr/bin/env bash
# Check the systemd units offline, against a staged root that holds them, systemd's own units and
# their Exec paths: `systemd-analyze verify` must print nothing, and each unit's exposure must be at
# most its threshold (tenths: 20 = 2.0); then the trainer again with its GPU drop-in. Never starts systemd.
set -euo pipefail
SRC="$(cd "$(dirname "$0")/.." && pwd)"
command -v systemd-analyze >/dev/null || { echo "verify-units: systemd-analyze is not installed" >&2; exit 69; }
ROOT="$(mktemp -d)"
trap 'rm -rf "$ROOT"' EXIT
mkdir -p "$ROOT/usr/lib/systemd/system" "$ROOT/etc/systemd/system" "$ROOT/opt/edge-omen/venv/bin" "$ROOT/bin"
cp -a /usr/lib/systemd/system/. "$ROOT/usr/lib/systemd/system/"
cp "$SRC"/systemd/* "$ROOT/etc/systemd/system/"
printf '#!/bin/sh\n' > "$ROOT/opt/edge-omen/venv/bin/edge-omen"
chmod +x "$ROOT/opt/edge-omen/venv/bin/edge-omen"
cp /bin/kill "$ROOT/bin/kill"
units=()
for f in "$SRC"/systemd/*; do units+=("etc/systemd/system/$(basename "$f")"); done
verify() {  # UNIT-FILE... : systemd-analyze verify must print nothing
  local out
  out="$(cd "$ROOT" && systemd-analyze verify --man=no --root="$ROOT" "$@" 2>&1)" || true
  if [ -n "$out" ]; then echo "verify-units: systemd-analyze verify complained:"; echo "$out"; exit 1; fi
}
status=0
exposure() {  # UNIT LIMIT (tenths) WHAT
  local line score
  line="$(systemd-analyze security --offline=yes --root="$ROOT" "$1" 2>&1 | grep 'Overall exposure level')"
  score="$(echo "$line" | sed -E 's/.*: ([0-9.]+) .*/\1/')"
  echo "verify-units: $1$3 exposure $score (limit $(awk "BEGIN{print $2/10}"))"
  awk "BEGIN{exit !($score * 10 <= $2)}" || { echo "verify-units: $1$3 is too exposed" >&2; status=1; }
}
verify "${units[@]}"
exposure edge-omen.service 20 ""
exposure edge-omen-trainer.service 10 ""
# the trainer with the GPU drop-in (deploy/install.sh --gpu): still no network, the GPU's devices only
mkdir -p "$ROOT/etc/systemd/system/edge-omen-trainer.service.d"
cp "$SRC/deploy/trainer-gpu.conf" "$ROOT/etc/systemd/system/edge-omen-trainer.service.d/gpu.conf"
verify etc/systemd/system/edge-omen-trainer.service
exposure edge-omen-trainer.service 10 " with deploy/trainer-gpu.conf"
exit $status
