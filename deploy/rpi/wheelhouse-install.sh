#!/usr/bin/env bash
# Install Firefleet into a venv from a wheelhouse (`firefleet deploy wheelhouse`), offline:
#
#   deploy/rpi/wheelhouse-install.sh WHEELHOUSE PYTHON EXTRAS [PIP_INSTALL_ARGS...]
#
# PYTHON is the venv's interpreter; EXTRAS e.g. `edge` or `edge,picamera`. install.sh
# --wheelhouse runs this; so do tests/deploy/test_wheelhouse.py and deploy/rpi/emulated_smoke.sh,
# so the tests install the way a Pi does. Never touches the network: every pip call is
# --isolated (no pip.conf, no PIP_* variables: Raspberry Pi OS's /etc/pip.conf names piwheels)
# and --no-index, and finds wheels only in WHEELHOUSE.
#
# Steps: (1) every file in SHA256SUMS matches and every wheel is listed there; (2) the
# manifest's CPU and Python are PYTHON's and it has EXTRAS; (3) pip from the wheelhouse
# (bootstrapped from its wheel when the venv has none); (4) the project wheel, reinstalled
# even at the same version, then its requirements; (5) pip check (a warning).
set -euo pipefail

die() { echo "wheelhouse-install.sh: $*" >&2; exit 1; }
[[ $# -ge 3 ]] || { echo "usage: $0 WHEELHOUSE PYTHON EXTRAS [PIP_INSTALL_ARGS...]" >&2; exit 2; }
[[ -d "$1" ]] || die "$1 is not a directory"
WH="$(cd "$1" && pwd)"
PY="$2"
EXTRAS="$3"
shift 3

# 1. integrity
[[ -f "$WH/SHA256SUMS" && -f "$WH/manifest.json" ]] || die "$WH has no SHA256SUMS or manifest.json: not a wheelhouse (firefleet deploy wheelhouse)"
(cd "$WH" && sha256sum --quiet --strict -c SHA256SUMS) || die "$WH: checksums do not match SHA256SUMS (a truncated or altered copy): copy it again"
listed="$(awk '{print $2}' "$WH/SHA256SUMS")"
shopt -s nullglob
wheels=("$WH"/*.whl)
[[ ${#wheels[@]} -gt 0 ]] || die "$WH holds no wheels"
for w in "${wheels[@]}"; do
  grep -qxF "$(basename "$w")" <<<"$listed" || die "$(basename "$w") is in $WH but not in its SHA256SUMS: remove it"
done

# 2. the wheelhouse is for this interpreter
"$PY" -I - "$WH/manifest.json" "$EXTRAS" <<'PYCHECK' || exit 1
import json, platform, sys
m = json.load(open(sys.argv[1]))
want = [e for e in sys.argv[2].split(",") if e]
here = f"{platform.machine()} CPython {sys.version_info[0]}.{sys.version_info[1]}"
there = f"{m['platform']} CPython {m['python']}"
if here != there or sys.implementation.name != "cpython":
    sys.exit(f"wheelhouse-install.sh: the wheelhouse is for {there}, this venv is {here}: "
             f"build one with firefleet deploy wheelhouse --platform {platform.machine()} "
             f"--python {sys.version_info[0]}.{sys.version_info[1]}")
missing = [e for e in want if e not in m["extras"]]
if missing:
    sys.exit(f"wheelhouse-install.sh: the wheelhouse has the extras {','.join(m['extras'])}, not {','.join(missing)}: "
             f"build it with --extras {','.join(dict.fromkeys([*m['extras'], *missing]))}")
PYCHECK

pip_offline=(--isolated --disable-pip-version-check install --quiet --no-index --find-links "$WH")

# 3. pip itself, from the wheelhouse
pipwheel=("$WH"/pip-*.whl)
if ! "$PY" -I -c 'import pip' 2>/dev/null; then
  [[ ${#pipwheel[@]} -eq 1 ]] || die "the venv has no pip and $WH no pip wheel"
  "$PY" -I "${pipwheel[0]}/pip" "${pip_offline[@]}" "$@" pip
elif [[ ${#pipwheel[@]} -eq 1 ]]; then
  "$PY" -I -m pip "${pip_offline[@]}" "$@" --upgrade pip
fi

# 4. the project wheel first, reinstalled even when the same version is installed (an update
# keeps the version number); then its requirements, resolved from that wheel's metadata
project=("$WH"/firefleet-*.whl)
[[ ${#project[@]} -eq 1 ]] || die "$WH must hold exactly one firefleet wheel (found ${#project[@]})"
"$PY" -I -m pip "${pip_offline[@]}" "$@" --force-reinstall --no-deps "${project[0]}"
"$PY" -I -m pip "${pip_offline[@]}" "$@" "firefleet[$EXTRAS]"

# 5. a consistent set. A warning, not a failure: in a --system-site-packages venv pip check
# also judges the Debian packages it sees, which this install did not choose.
if ! problems="$("$PY" -I -m pip --isolated --disable-pip-version-check check 2>&1)"; then
  echo "wheelhouse-install.sh: WARNING: pip check: $(tr '\n' ';' <<<"$problems")" >&2
fi
echo "wheelhouse-install.sh: installed firefleet[$EXTRAS] from $WH (${#wheels[@]} wheels, offline)"
