#!/usr/bin/env bash
# Install (or update) the Firefleet edge agent on a Raspberry Pi (64-bit Raspberry Pi OS).
# Idempotent: run it again after `git pull` to update. Run from a checkout, as root:
#
#   sudo deploy/rpi/install.sh
#
# What it does: a system user `firefleet` (in `dialout` for the flight controller's UART,
# `video` for the camera, `i2c` and `gpio` where they exist), /opt/firefleet/venv with
# `pip install '.[edge]'` (no torch), the example config as /etc/firefleet/agent.example.toml
# (refreshed on every run; an operator's /etc/firefleet/agent.toml is never written), and
# the systemd unit firefleet-agent.service, enabled.
#
# It never starts the agent, and never restarts a running one: the unit starts nothing
# until /etc/firefleet/agent.toml exists (ConditionPathExists=), and the agent refuses to
# fly a config that is still the example. Next steps are printed at the end.
set -euo pipefail

SRC="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
PREFIX=/opt/firefleet
VENV="$PREFIX/venv"
ETC=/etc/firefleet
STATE=/var/lib/firefleet
UNIT=/etc/systemd/system/firefleet-agent.service
if [[ $# -gt 0 && "$1" != "--no-start" ]]; then
  echo "install.sh: unknown argument $1 (it takes none; --no-start is accepted and is what it always does)" >&2
  exit 2
fi

if [[ $EUID -ne 0 ]]; then
  echo "install.sh: run as root (sudo)" >&2
  exit 1
fi
arch="$(uname -m)"
if [[ "$arch" != "aarch64" && "$arch" != "x86_64" ]]; then
  # mavsdk 4.x and onnxruntime publish no 32-bit ARM wheels: the Pi needs a 64-bit OS.
  echo "install.sh: $arch is not supported; install the 64-bit Raspberry Pi OS" >&2
  exit 1
fi
# bookworm ships 3.11, trixie 3.13.
python3 -c 'import sys; sys.exit(0 if (3, 11) <= sys.version_info[:2] <= (3, 13) else 1)' || {
  echo "install.sh: python3 must be 3.11, 3.12 or 3.13, found $(python3 -V 2>&1)" >&2
  exit 1
}

# 1. user and directories; i2c and gpio exist only where raspi-config/the Pi packages made them
groups=dialout,video
for g in i2c gpio; do
  getent group "$g" >/dev/null && groups="$groups,$g"
done
if ! id -u firefleet >/dev/null 2>&1; then
  useradd --system --home-dir "$STATE" --shell /usr/sbin/nologin --groups "$groups" firefleet
else
  usermod -a -G "$groups" firefleet
fi
install -d -m 0755 "$PREFIX" "$ETC"
install -d -m 0750 -o firefleet -g firefleet "$STATE" "$STATE/policies" "$STATE/detector"

# 2. virtual environment with the edge extra only
[[ -x "$VENV/bin/python" ]] || python3 -m venv "$VENV"
"$VENV/bin/python" -m pip install --quiet --upgrade pip
"$VENV/bin/python" -m pip install --quiet "$SRC[edge]"
"$VENV/bin/python" -c 'import importlib.util, sys; import edge_agent.cli; sys.exit(importlib.util.find_spec("torch") is not None)' || {
  echo "install.sh: torch is installed in $VENV; the edge agent must run without it" >&2
  exit 1
}
# keep a copy of the sources the unit's Documentation= points at
install -d -m 0755 "$PREFIX/src/deploy"
install -m 0644 "$SRC/deploy/README.md" "$PREFIX/src/deploy/README.md"

# 3. configuration: the example beside (never as) the operator's file
install -m 0640 -g firefleet "$SRC/deploy/rpi/agent.example.toml" "$ETC/agent.example.toml"
[[ -e "$ETC/agent.env" ]] || install -m 0640 -g firefleet /dev/null "$ETC/agent.env"

# 4. systemd unit: enabled, so it starts at boot once agent.toml exists; not started here
install -m 0644 "$SRC/deploy/rpi/firefleet-agent.service" "$UNIT"
systemctl daemon-reload
systemctl enable firefleet-agent.service >/dev/null

version="$("$VENV/bin/python" -c 'import importlib.metadata as m; print("firefleet", m.version("firefleet"))')"
echo "install.sh: done ($version); the agent was not started."
if [[ -e "$ETC/agent.toml" ]]; then
  # an update: check the operator's config against the new code, say how to apply it
  "$VENV/bin/firefleet" agent check --config "$ETC/agent.toml" || echo "install.sh: fix the FAIL lines above before restarting" >&2
  if systemctl is-active --quiet firefleet-agent.service; then
    echo "install.sh: the running agent still runs the old code: restart it on the ground (sudo systemctl restart firefleet-agent)"
  fi
else
  cat <<NEXT
Next:
  sudo cp $ETC/agent.example.toml $ETC/agent.toml
  sudo -e $ETC/agent.toml          # agent.id, zenoh.connect, home, geofence; then delete 'example = true'
  sudo -u firefleet $VENV/bin/firefleet agent check --config $ETC/agent.toml
  sudo systemctl start firefleet-agent   # and at every boot from then on
NEXT
fi
