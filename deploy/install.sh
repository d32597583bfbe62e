#!/usr/bin/env bash
# Install edge-omen on a vehicle computer: a system user, a virtual environment under /opt, the
# systemd units, an example configuration and the trust-store directory. Idempotent: running it
# again updates the package and units and keeps the configuration and the state.
#
#   sudo deploy/install.sh                 # install from this checkout
#   sudo deploy/install.sh --uninstall     # remove the package, units and user (state and config stay)
#   deploy/install.sh --root /tmp/stage    # into a staging root (image builds, tests)
#   options: --pip-args "ARGS" (e.g. --no-index --find-links WHEELS for offline vehicles),
#            --gpu (the trainer unit's drop-in for an NVIDIA GPU, deploy/trainer-gpu.conf; kept by later runs)
set -euo pipefail

ROOT=""
UNINSTALL=0
PURGE=0
PIP_ARGS=""
GPU=0
SRC="$(cd "$(dirname "$0")/.." && pwd)"
PYTHON="${PYTHON:-python3}"
while [ $# -gt 0 ]; do
  case "$1" in
    --root) ROOT="${2%/}"; shift 2 ;;
    --uninstall) UNINSTALL=1; shift ;;
    --purge) UNINSTALL=1; PURGE=1; shift ;;
    --pip-args) PIP_ARGS="$2"; shift 2 ;;
    --gpu) GPU=1; shift ;;
    -h|--help) sed -n '2,10p' "$0"; exit 0 ;;
    *) echo "install.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
done

OPT="$ROOT/opt/edge-omen"
ETC="$ROOT/etc/edge-omen"
UNITS="$ROOT/etc/systemd/system"
STATE="$ROOT/var/lib/edge-omen"
DROP_IN="$UNITS/edge-omen-trainer.service.d"
USER_NAME=edge-omen
user_args=()
[ -n "$ROOT" ] && user_args=(--prefix "$ROOT")
say() { echo "install.sh: $*"; }

if [ "$UNINSTALL" = 1 ]; then
  for u in edge-omen.service edge-omen-trainer.service edge-omen-trainer.path; do
    rm -f "$UNITS/$u" "$UNITS/multi-user.target.wants/$u"
  done
  rm -f "$DROP_IN/gpu.conf"
  rmdir "$DROP_IN" 2>/dev/null || true
  rm -rf "$OPT"
  if [ "$PURGE" = 1 ]; then rm -rf "$ETC" "$STATE"; fi
  if getent passwd "$USER_NAME" >/dev/null 2>&1 && [ -z "$ROOT" ]; then userdel "$USER_NAME" || true
  elif [ -n "$ROOT" ] && grep -q "^$USER_NAME:" "$ROOT/etc/passwd" 2>/dev/null; then
    userdel "${user_args[@]}" "$USER_NAME" || true
  fi
  say "removed the package, units and user; $([ "$PURGE" = 1 ] && echo "and the configuration and state" || echo "kept $ETC and $STATE (use --purge to remove them)")"
  [ -z "$ROOT" ] && command -v systemctl >/dev/null && systemctl daemon-reload || true
  exit 0
fi

# 1. the user (system, no login), in the video group for the cameras
if [ -n "$ROOT" ]; then
  mkdir -p "$ROOT/etc"
  for f in passwd group shadow gshadow; do [ -e "$ROOT/etc/$f" ] || : > "$ROOT/etc/$f"; done
  grep -q "^video:" "$ROOT/etc/group" || groupadd "${user_args[@]}" --system video
fi
if ! grep -q "^$USER_NAME:" "${ROOT:-}/etc/passwd" 2>/dev/null; then
  useradd "${user_args[@]}" --system --user-group --home-dir /var/lib/edge-omen --no-create-home \
    --shell /usr/sbin/nologin --groups video "$USER_NAME"
  say "created user $USER_NAME"
fi

# 2. the package, in its own virtual environment
mkdir -p "$OPT"
[ -x "$OPT/venv/bin/python" ] || "$PYTHON" -m venv "$OPT/venv"
# shellcheck disable=SC2086
"$OPT/venv/bin/pip" install --quiet --disable-pip-version-check $PIP_ARGS "$SRC"
mkdir -p "$OPT/share"
cp "$SRC/README.md" "$OPT/share/README.md"

# 3. configuration (kept if present) and the trust store
install -d -m 0755 "$ETC"
install -d -m 0750 "$ETC/trust"
if [ ! -e "$ETC/edge-omen.toml" ]; then
  install -m 0640 "$SRC/deploy/configs/vehicle.toml" "$ETC/edge-omen.toml"
  say "wrote $ETC/edge-omen.toml: edit the cameras, CAN and GNSS for this vehicle"
fi
install -m 0644 "$SRC/deploy/configs/vehicle.toml" "$ETC/edge-omen.toml.example"
install -m 0644 "$SRC/deploy/configs/sim-vehicle.toml" "$ETC/sim-vehicle.toml.example"

# 4. state (systemd's StateDirectory= creates it too) with the directories packs travel through
install -d -m 0750 "$STATE" "$STATE/inbox" "$STATE/outbox" "$STATE/quarantine" "$STATE/jobs"
if [ -z "$ROOT" ]; then chown -R "$USER_NAME:$USER_NAME" "$STATE"; chgrp "$USER_NAME" "$ETC/trust" "$ETC/edge-omen.toml"; fi

# 5. the units
install -d "$UNITS"
for u in edge-omen.service edge-omen-trainer.service edge-omen-trainer.path; do
  install -m 0644 "$SRC/systemd/$u" "$UNITS/$u"
done
if [ "$GPU" = 1 ]; then
  install -d "$DROP_IN"
  install -m 0644 "$SRC/deploy/trainer-gpu.conf" "$DROP_IN/gpu.conf"
  say "installed the trainer's GPU drop-in $DROP_IN/gpu.conf: set daemon.trainer_device = \"auto\" to use it"
fi
[ -z "$ROOT" ] && command -v systemctl >/dev/null && systemctl daemon-reload || true

say "installed edge-omen $("$OPT/venv/bin/python" -c 'import edge_omen; print(edge_omen.__version__)' 2>/dev/null || echo '(package not importable yet)') into $OPT"
cat <<MSG
next:
  1. put the fleet's public keys into /etc/edge-omen/trust/ (edge-omen keygen on the fleet side)
  2. edit /etc/edge-omen/edge-omen.toml, then check it: /opt/edge-omen/venv/bin/edge-omen --config /etc/edge-omen/edge-omen.toml config
  3. systemctl enable --now edge-omen.service edge-omen-trainer.path
  4. journalctl -u edge-omen -f; /opt/edge-omen/venv/bin/edge-omen status
MSG
