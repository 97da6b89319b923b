#!/usr/bin/env bash
# The offline Pi install, proven on an x86_64 box: a Debian bookworm arm64 userland run by
# qemu-user (no binfmt), the aarch64 wheelhouse installed into an aarch64 venv with no index,
# `firefleet agent --help`, then an agent smoke run against a station on loopback.
#
#   deploy/rpi/emulated_smoke.sh [--suite bookworm|trixie] [--host-python PY] [--wheelhouse DIR] [--work DIR] [--keep]
#
# --suite: bookworm (default; Raspberry Pi OS bookworm: CPython 3.11, glibc 2.36) or trixie
# (CPython 3.13, glibc 2.41).
#
# What runs where:
#   host (native x86_64): this script, debootstrap --foreign, sha256sum, the wheelhouse build
#     (`PY -m firefleet deploy wheelhouse --platform aarch64 --python 3.11|3.13`, unless --wheelhouse)
#     and the ground station (`PY -m firefleet ground`, which needs the ground extra: torch).
#   emulated (qemu-aarch64-static -cpu cortex-a72, the suite's own python3 and glibc):
#     the venv, deploy/rpi/wheelhouse-install.sh's pip (--no-index, --no-compile), the agent
#     (`VENV/bin/firefleet agent`, simulated vehicle, Zenoh peer to tcp/127.0.0.1:PORT) and a
#     probe that reloads the policies the agent cached (signatures, onnxruntime) and runs one.
#
# Needs root (debootstrap), debootstrap, and deb.debian.org plus the package index for the
# wheels. qemu-aarch64-static comes from PATH, $QEMU, or is fetched once with
# `apt-get download qemu-user-static` (only that one 13 MB binary is kept).
# The userland and qemu are cached in $FIREFLEET_ARM64_CACHE (default ~/.cache/firefleet-arm64,
# about 250 MB); a run with the cache skips debootstrap. Workarounds from
# shared/notes/arm64-emulation.md: an ARM /proc/cpuinfo in the userland (onnxruntime segfaults
# on the host's x86 one under qemu 7.2), -cpu cortex-a72 (qemu's default SVE CPU raises spurious
# numpy FP warnings), a /bin/sh wrapper as the venv's python (no binfmt: aarch64 binaries cannot
# be exec'd, so every exec of python goes through qemu), the userland's empty /tmp removed (-L
# would hide the host's), explicit Zenoh endpoints with multicast scouting off (the transport's
# defaults), pip --isolated (host PIP_* variables stay out).
#
# Exit 0 = PASS. Prints the wall time of each step.
set -euo pipefail

SRC="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
HOST_PY="${HOST_PY:-python3}"
WH=""
WORK=""
KEEP=0
SUITE=bookworm
while [[ $# -gt 0 ]]; do
  case "$1" in
    --host-python) HOST_PY="$2"; shift 2 ;;
    --wheelhouse) WH="$2"; shift 2 ;;
    --work) WORK="$2"; shift 2 ;;
    --keep) KEEP=1; shift ;;
    --suite) SUITE="$2"; shift 2 ;;
    -h|--help) sed -n '2,33p' "$0"; exit 0 ;;
    *) echo "emulated_smoke.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
# The script changes directory later: a relative interpreter path (.venv/bin/python) must be
# made absolute now, and a bare name resolved on PATH.
HOST_PY="$(command -v "$HOST_PY" 2>/dev/null || true)"
[[ -n "$HOST_PY" ]] || { echo "emulated_smoke.sh: --host-python: no such interpreter" >&2; exit 2; }
[[ "$HOST_PY" = /* ]] || HOST_PY="$PWD/$HOST_PY"
CACHE="${FIREFLEET_ARM64_CACHE:-$HOME/.cache/firefleet-arm64}"
case "$SUITE" in
  bookworm) PYV=3.11 ;;
  trixie) PYV=3.13 ;;
  *) echo "emulated_smoke.sh: --suite $SUITE: bookworm or trixie" >&2; exit 2 ;;
esac
PI_CPU="${PI_CPU:-cortex-a72}"
MIRROR="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
ROOTFS="$CACHE/$SUITE-arm64"

die() { echo "emulated_smoke.sh: FAIL: $*" >&2; exit 1; }
T0=$SECONDS
t_step=$SECONDS
step() { echo "emulated_smoke.sh: $1: $((SECONDS - t_step)) s"; t_step=$SECONDS; }

[[ $EUID -eq 0 ]] || die "run as root (debootstrap needs it)"
"$HOST_PY" -c 'import sys; sys.exit(sys.version_info[:2] < (3, 11))' || die "--host-python $HOST_PY is not Python >= 3.11"
mkdir -p "$CACHE"
if [[ -z "$WORK" ]]; then
  WORK="$(mktemp -d /tmp/firefleet-arm64.XXXXXX)"
else
  mkdir -p "$WORK"
  WORK="$(cd "$WORK" && pwd)"
fi
SPID=""
cleanup() {
  if [[ -n "$SPID" ]] && kill -0 "$SPID" 2>/dev/null; then kill "$SPID"; wait "$SPID" 2>/dev/null || true; fi
  [[ $KEEP -eq 1 ]] || rm -rf "$WORK"
}
trap cleanup EXIT

# 1. qemu-aarch64-static (one binary; the package ships every architecture)
QEMU="${QEMU:-$(command -v qemu-aarch64-static || true)}"
if [[ -z "$QEMU" ]]; then
  QEMU="$CACHE/qemu-aarch64-static"
  if [[ ! -x "$QEMU" ]]; then
    command -v apt-get >/dev/null || die "no qemu-aarch64-static and no apt-get to fetch it"
    d="$(mktemp -d)"
    (cd "$d" && apt-get download -q qemu-user-static >/dev/null 2>&1 || { apt-get update -qq && apt-get download -q qemu-user-static; }) \
      || die "apt-get download qemu-user-static failed"
    dpkg -x "$d"/qemu-user-static_*.deb "$d/x"
    install -m 0755 "$d/x/usr/bin/qemu-aarch64-static" "$QEMU"
    rm -rf "$d"
  fi
fi
"$QEMU" --version | head -1
step "qemu"

# 2. the arm64 userland: debootstrap --foreign downloads it, dpkg -x unpacks it (no chroot,
# no second stage: that would need binfmt). Cached; rebuilt when absent or unfinished.
if [[ ! -f "$ROOTFS/.firefleet-complete" ]]; then
  command -v debootstrap >/dev/null || die "debootstrap is not installed (apt-get install debootstrap)"
  rm -rf "$ROOTFS" "$ROOTFS.partial"
  debootstrap --arch=arm64 --foreign --variant=minbase --include="python$PYV,ca-certificates" \
    "$SUITE" "$ROOTFS.partial" "$MIRROR" >"$CACHE/debootstrap-$SUITE.log" 2>&1 \
    || { tail -5 "$CACHE/debootstrap-$SUITE.log" >&2; die "debootstrap failed (log: $CACHE/debootstrap-$SUITE.log)"; }
  for deb in "$ROOTFS.partial"/var/cache/apt/archives/*.deb; do dpkg -x "$deb" "$ROOTFS.partial"; done
  rm -rf "$ROOTFS.partial"/var/cache/apt/archives/*.deb "$ROOTFS.partial"/debootstrap
  # -L ROOT serves ROOT's files in place of the host's: an empty ROOT/tmp would hide /tmp
  rm -rf "$ROOTFS.partial"/{tmp,home,root,opt,srv,mnt,media}
  # a Raspberry Pi 4's /proc/cpuinfo: onnxruntime's cpuinfo parser segfaults on the host's x86 one
  mkdir -p "$ROOTFS.partial/proc"
  for i in 0 1 2 3; do
    printf 'processor\t: %d\nBogoMIPS\t: 108.00\nFeatures\t: fp asimd evtstrm crc32 cpuid\nCPU implementer\t: 0x41\nCPU architecture: 8\nCPU variant\t: 0x0\nCPU part\t: 0xd08\nCPU revision\t: 3\n\n' "$i"
  done >"$ROOTFS.partial/proc/cpuinfo"
  printf 'Revision\t: c03111\nSerial\t\t: 10000000deadbeef\nModel\t\t: Raspberry Pi 4 Model B Rev 1.1\n' >>"$ROOTFS.partial/proc/cpuinfo"
  touch "$ROOTFS.partial/.firefleet-complete"
  mv "$ROOTFS.partial" "$ROOTFS"
  step "userland (debootstrap --foreign + dpkg -x, $(du -sm "$ROOTFS" | cut -f1) MB)"
else
  step "userland (cached in $ROOTFS)"
fi
[[ -x "$ROOTFS/usr/bin/python$PYV" ]] || die "$ROOTFS has no python$PYV"

# 3. the aarch64 wheelhouse, built on the host as on the ground
if [[ -z "$WH" ]]; then
  WH="$WORK/wheelhouse"
  PYTHONPATH="$SRC" "$HOST_PY" -m firefleet deploy wheelhouse --platform aarch64 --python "$PYV" --out "$WH"
  step "wheelhouse (host)"
fi

# 4. the venv, made by the emulated python; its python becomes a wrapper that runs the
# userland's python3.11 through qemu (-0 keeps argv[0], so sys.prefix is the venv)
VENV="$WORK/venv"
"$QEMU" -cpu "$PI_CPU" -L "$ROOTFS" "$ROOTFS/usr/bin/python$PYV" -m venv --without-pip "$VENV"
rm -f "$VENV/bin/python$PYV"
cat >"$VENV/bin/python$PYV" <<WRAP
#!/bin/sh
exec "$QEMU" -cpu "$PI_CPU" -L "$ROOTFS" -0 "\$0" "$ROOTFS/usr/bin/python$PYV" "\$@"
WRAP
chmod 0755 "$VENV/bin/python$PYV"
machine="$("$VENV/bin/python" -c 'import platform, sys; print(platform.machine(), sys.version.split()[0], sys.prefix == sys.base_prefix)')"
[[ "$machine" == "aarch64 $PYV."*" False" ]] || die "the emulated venv python says: $machine"
echo "emulated_smoke.sh: venv python: $machine (aarch64, CPython, in a venv)"
step "venv (emulated)"

# 5. the offline install, exactly as install.sh --wheelhouse does it (plus --no-compile:
# compiling every .pyc under emulation costs ~35 s and proves nothing)
env -u PYTHONPATH bash "$SRC/deploy/rpi/wheelhouse-install.sh" "$WH" "$VENV/bin/python" edge,picamera --no-compile
step "pip install --no-index (emulated)"

# 6. the console script, then the agent against a station on loopback
cd "$WORK"
env -u PYTHONPATH "$VENV/bin/firefleet" agent --help | grep -q -- "--vehicle" || die "firefleet agent --help"
step "firefleet agent --help (emulated)"

PORT="$(PYTHONPATH="$SRC" "$HOST_PY" -c 'from shared.transport import free_tcp_port; print(free_tcp_port())')"
BANK="$WORK/bank"
printf 'status_period_s = 1.0\nseed_steps = 30\nseed_cache_dir = "%s"\n' "$WORK/seed-cache" >"$WORK/station.toml"
PYTHONPATH="$SRC" OMP_NUM_THREADS=1 "$HOST_PY" -m firefleet ground --listen "tcp/127.0.0.1:$PORT" --bank "$BANK" \
  --config "$WORK/station.toml" >"$WORK/station.log" 2>&1 &
SPID=$!
for _ in $(seq 120); do [[ -f "$BANK/keys/station.pub" ]] && break; kill -0 "$SPID" 2>/dev/null || break; sleep 1; done
[[ -f "$BANK/keys/station.pub" ]] || { tail -20 "$WORK/station.log" >&2; die "the host station did not start"; }
step "station (host) up on tcp/127.0.0.1:$PORT"

cat >"$WORK/agent.toml" <<TOML
[agent]
id = "arm64-smoke"
group = "small"
report_period_s = 5.0
duration_s = 20.0
policy_cache_dir = "$WORK/policies"
[vehicle]
backend = "simulated"
[zenoh]
connect = ["tcp/127.0.0.1:$PORT"]
[security]
station_public_key = "$BANK/keys/station.pub"
TOML
rc=0
env -u PYTHONPATH timeout 180 "$VENV/bin/firefleet" agent --config "$WORK/agent.toml" >"$WORK/agent.log" 2>&1 || rc=$?
sed 's/^/  agent| /' "$WORK/agent.log" | cut -c1-160
[[ $rc -eq 0 ]] || die "the emulated agent exited $rc"
grep -q "station present" "$WORK/agent.log" || die "the agent never saw the station"
n="$(grep -c "installed policy" "$WORK/agent.log" || true)"
[[ "$n" -eq 6 ]] || die "the agent installed $n signed policies, not 6"
! grep -q "Traceback" "$WORK/agent.log" || die "a traceback in the agent's log"
step "agent smoke run (emulated agent, host station)"

# the station saw the agent's host come and go
sleep 3
grep -q "host arm64-smoke gone" "$WORK/station.log" || { tail -20 "$WORK/station.log" >&2; die "the station never saw the agent's host"; }
kill "$SPID"; wait "$SPID" || die "the station exited non-zero on SIGTERM"
SPID=""

# the policies the agent cached reload (signatures checked again) and run on aarch64
env -u PYTHONPATH "$VENV/bin/python" -W error - "$WORK/policies" "$BANK/keys/station.pub" <<'PROBE' || die "policy probe"
import platform, sys
from pathlib import Path
import numpy as np
from edge_agent.policy.store import PolicyStore
from shared.activities import ActivityType
from shared.groups import Group
from shared.observation import OBS_DIM
from shared.signing import StationTrust, load_public_key
store = PolicyStore(Path(sys.argv[1]), trust=StationTrust([load_public_key(sys.argv[2])]))
assert len(store.versions()) == 6, store.versions()
actions, logp = store.runner(Group.SMALL, ActivityType.FIGHT_EDGE).sample(np.zeros((4, OBS_DIM), np.float32), np.random.default_rng(0))
assert actions.shape == (4,) and np.isfinite(logp).all()
print(f"emulated_smoke.sh: {platform.machine()}: 6 cached policies verified, small/edge ran: actions {actions.tolist()}")
PROBE
step "policy probe (emulated onnxruntime)"

echo "emulated_smoke.sh: PASS in $((SECONDS - T0)) s (userland $ROOTFS, work $WORK)"
