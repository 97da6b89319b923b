#!/usr/bin/env bash
# Install (or update) the Firefleet edge agent on a Raspberry Pi (64-bit Raspberry Pi OS).
# Idempotent: run it again after `git pull` to update. Run from a checkout, as root:
#
#   sudo deploy/rpi/install.sh
#   sudo deploy/rpi/install.sh --wheelhouse DIR   # offline: from `firefleet deploy wheelhouse`
#
# With --wheelhouse (or a wheelhouse at deploy/rpi/wheelhouse/, used when present) the venv is
# filled from that folder only, with no network: its SHA256SUMS checked, its CPU and Python
# matched to this Pi's, `pip --isolated install --no-index` (deploy/rpi/wheelhouse-install.sh).
#
# What it does: a system user `firefleet` (in `dialout` for the flight controller's UART,
# `video` for the camera, `i2c` for the BME280, `gpio` where it exists), /opt/firefleet/venv
# (made with --system-site-packages, so the Pi camera's python3-picamera2 is importable) with
# `pip install '.[edge]'` (no torch; plus the `picamera` extra when python3-picamera2 is
# installed), the example config as /etc/firefleet/agent.example.toml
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
WHEELHOUSE=""
while [[ $# -gt 0 ]]; do
  case "$1" in
    --no-start) shift ;;  # accepted; what it always does
    --wheelhouse)
      [[ $# -ge 2 ]] || { echo "install.sh: --wheelhouse needs a directory" >&2; exit 2; }
      WHEELHOUSE="$2"; shift 2 ;;
    --wheelhouse=*) WHEELHOUSE="${1#*=}"; shift ;;
    *)
      echo "install.sh: unknown argument $1 (it takes --wheelhouse DIR; --no-start is accepted and is what it always does)" >&2
      exit 2 ;;
  esac
done
if [[ -z "$WHEELHOUSE" && -f "$SRC/deploy/rpi/wheelhouse/manifest.json" ]]; then
  WHEELHOUSE="$SRC/deploy/rpi/wheelhouse"
fi
if [[ -n "$WHEELHOUSE" ]]; then
  [[ -f "$WHEELHOUSE/manifest.json" ]] || {
    echo "install.sh: --wheelhouse $WHEELHOUSE: no manifest.json there (build one with firefleet deploy wheelhouse)" >&2
    exit 2
  }
  WHEELHOUSE="$(cd "$WHEELHOUSE" && pwd)"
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

# 1. user and directories. Raspberry Pi OS's udev rules give /dev/i2c-* to group i2c; the
# group is made here where it is missing, so the user is always in it. gpio is only joined
# where the Pi packages made it.
getent group i2c >/dev/null || groupadd --system i2c
groups=dialout,video,i2c
getent group gpio >/dev/null && groups="$groups,gpio"
if ! id -u firefleet >/dev/null 2>&1; then
  useradd --system --home-dir "$STATE" --shell /usr/sbin/nologin --groups "$groups" firefleet
else
  usermod -a -G "$groups" firefleet
fi
install -d -m 0755 "$PREFIX" "$ETC"
install -d -m 0750 -o firefleet -g firefleet "$STATE" "$STATE/policies" "$STATE/detector"

# 2. virtual environment with the edge extra only. Always --system-site-packages: Picamera2
# and its libcamera bindings exist only as Debian packages (python3-picamera2), and a venv
# made without it would have to be rebuilt the day a camera is fitted. The venv's own
# packages still come first on sys.path, so the pinned versions are the ones imported. An
# older venv made without the flag is switched over in place (its packages stay).
if [[ ! -x "$VENV/bin/python" ]] || ! grep -qx 'include-system-site-packages = true' "$VENV/pyvenv.cfg"; then
  python3 -m venv --system-site-packages "$VENV"
fi
extras=edge
if dpkg-query -W -f='${Status}' python3-picamera2 2>/dev/null | grep -q 'install ok installed'; then
  extras=edge,picamera  # simplejpeg built for the venv's numpy 2 (pyproject.toml says why)
fi
if [[ -n "$WHEELHOUSE" ]]; then
  # offline: checksums, CPU and Python checked, then pip --isolated --no-index from it alone
  echo "install.sh: installing from the wheelhouse $WHEELHOUSE (no network)"
  bash "$SRC/deploy/rpi/wheelhouse-install.sh" "$WHEELHOUSE" "$VENV/bin/python" "$extras"
  # the unit and example config below come from this checkout: say so if the wheels do not
  python3 - "$WHEELHOUSE/manifest.json" "$(git -C "$SRC" rev-parse HEAD 2>/dev/null || true)" <<'PYWARN' || true
import json, sys
built = (json.load(open(sys.argv[1])).get("source_commit") or "").removesuffix("-dirty")
if built and sys.argv[2] and built != sys.argv[2]:
    print(f"install.sh: WARNING: the wheelhouse was built from commit {built[:12]}, this checkout is {sys.argv[2][:12]}", file=sys.stderr)
PYWARN
else
  "$VENV/bin/python" -m pip install --quiet --upgrade pip
  "$VENV/bin/python" -m pip install --quiet "$SRC[$extras]"
fi
# torch in the venv itself (a system python3-torch beside it is not imported by the agent)
"$VENV/bin/python" -c 'import importlib.util, sys; import edge_agent.cli; s = importlib.util.find_spec("torch"); sys.exit(s is not None and (s.origin or "").startswith(sys.prefix))' || {
  echo "install.sh: torch is installed in $VENV; the edge agent must run without it" >&2
  exit 1
}
if [[ "$extras" == *picamera* ]]; then
  # one line saying why, if picamera2 does not import in the venv (the agent would say the same)
  "$VENV/bin/python" -c 'import sys
from edge_agent.perception.picamera2_source import import_picamera2
try:
    import_picamera2()
except Exception as e:
    sys.exit(f"install.sh: the Pi camera will not work: {e}")' || true
fi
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
  sudo raspi-config nonint do_i2c 0      # a BME280 on I2C ([sensors]); reboot after it
  sudo apt install -y --no-install-recommends python3-picamera2 && sudo $0   # the Pi camera, if not installed
  sudo cp $ETC/agent.example.toml $ETC/agent.toml
  sudo -e $ETC/agent.toml          # agent.id, zenoh.connect, home, geofence; then delete 'example = true'
  sudo -u firefleet $VENV/bin/firefleet agent check --config $ETC/agent.toml
  sudo systemctl start firefleet-agent   # and at every boot from then on
NEXT
fi
