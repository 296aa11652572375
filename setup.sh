#!/usr/bin/env bash
# Set-up for Primitex on a Debian or Ubuntu machine, from the repository root: the README's two commands begin
# with it, and so does .ci/run.
#
#   ./setup.sh           system GL packages, .venv, `pip install -e .`                  (for `primitex demo`)
#   ./setup.sh --test    the same plus Chromium and a font, `pip install -e '.[test]' -e ./client` (for pytest)
#
# Each step is skipped when its work is already done, so a second run installs nothing and prints
# "setup: up to date". Environment:
#   PYTHON=python3.12      the interpreter that makes .venv (default python3; 3.11 or newer)
#   PRIMITEX_SETUP_APT=0   never run apt-get, only check the packages (missing ones are reported as without root)
set -euo pipefail

usage() { sed -n '2,11p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; }

mode=demo
for arg in "$@"; do
    case "$arg" in
        --test) mode=test ;;
        -h | --help) usage; exit 0 ;;
        *) echo "setup: unknown argument '$arg'" >&2; usage >&2; exit 2 ;;
    esac
done

root="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
cd "$root"
did_something=0  # set by every step that changes the machine; none did => "up to date"

# --- Python ------------------------------------------------------------------------------------------------
py="${PYTHON:-python3}"
if ! command -v "$py" >/dev/null; then
    echo "setup: '$py' not found: Primitex needs Python 3.11 or newer (on Debian/Ubuntu: apt-get install python3 python3-venv)" >&2
    exit 1
fi
if ! "$py" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
    echo "setup: $py is Python $("$py" -c 'import platform; print(platform.python_version())'); Primitex needs 3.11 or newer" >&2
    echo "       (run with PYTHON=python3.11 ./setup.sh, or a newer one, if you have it)" >&2
    exit 1
fi

# A .venv counts as made once it has its python and pip; one without pip is what a failed `python3 -m venv` leaves.
need_venv=0
[[ -x .venv/bin/python && -x .venv/bin/pip ]] || need_venv=1

# --- System packages (README.md, "System packages (headless OpenGL)") -----------------------------------------
# required: without them nothing renders (or no venv can be made); optional: only the status-page test needs them.
required=(libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri)
optional=()
[[ $mode == test ]] && optional=(chromium fonts-dejavu-core)
if ((need_venv)); then
    # Debian's own Python makes no venv without its pythonX.Y-venv package (ensurepip's wheels live there).
    # The package is named after the interpreter's owner in dpkg, e.g. python3.11-minimal -> python3.11-venv.
    exe="$("$py" -c 'import os, sys; print(os.path.realpath(sys.executable))')"
    if command -v dpkg-query >/dev/null && owner="$(dpkg-query -S "$exe" 2>/dev/null)"; then
        owner="${owner%%:*}"          # "python3.11-minimal: /usr/bin/python3.11" -> "python3.11-minimal"
        owner="${owner%%,*}"
        required+=("${owner%-minimal}-venv")
    fi
fi

installed() { dpkg-query -W -f='${Status}' "$1" 2>/dev/null | grep -q "install ok installed"; }
missing_required=()
missing_optional=()
if command -v dpkg-query >/dev/null; then
    for p in "${required[@]}"; do installed "$p" || missing_required+=("$p"); done
    for p in "${optional[@]}"; do installed "$p" || missing_optional+=("$p"); done
else
    echo "setup: note: no dpkg here (not Debian/Ubuntu?), system packages not checked: README.md lists what is needed"
fi
missing=("${missing_required[@]}" "${missing_optional[@]}")

if ((${#missing[@]})); then
    if [[ "$(id -u)" == 0 ]] && command -v apt-get >/dev/null && [[ "${PRIMITEX_SETUP_APT:-1}" != 0 ]]; then
        echo "setup: installing system packages: ${missing[*]}"
        # The package lists are refreshed once, and only because something is missing (a bare image has none).
        if ! apt-get update -qq || ! DEBIAN_FRONTEND=noninteractive \
            apt-get install -y -qq --no-install-recommends "${missing[@]}"; then
            echo "setup: apt-get could not install: ${missing[*]}" >&2
            exit 1
        fi
        did_something=1
    else
        # Not root, no apt-get, or told not to: say exactly what to run, then go on only if what is missing is
        # optional (the status-page test is then skipped; everything else works).
        echo "setup: missing system packages: ${missing[*]}; install them with:" >&2
        echo "    sudo apt-get install --no-install-recommends ${missing[*]}" >&2
        if ((${#missing_required[@]})); then
            echo "setup: cannot go on without ${missing_required[*]}" >&2
            exit 1
        fi
        echo "setup: going on without ${missing_optional[*]}: the status-page test will be skipped" >&2
    fi
fi

# --- The virtual environment ---------------------------------------------------------------------------------
if ((need_venv)); then
    if [[ -e .venv ]]; then
        echo "setup: .venv has no python or pip (an interrupted set-up?): making it again"
        rm -rf .venv
    fi
    echo "setup: making .venv with $py"
    if ! "$py" -m venv .venv; then
        rm -rf .venv
        echo "setup: '$py -m venv' failed: on Debian/Ubuntu install python3-venv (sudo apt-get install python3-venv)" >&2
        exit 1
    fi
    did_something=1
fi

# --- The project ---------------------------------------------------------------------------------------------
# pip runs again only when what it installs from changed: the stamp holds, for each mode installed, a hash of
# the files that mode installs from (its pyproject.toml files: dependencies, extras, entry points) and of this
# script (the pip command). The installs are editable, so a change to the sources needs none. The demo mode
# hashes no client/ file, so a copy without client/ (the container images) can be set up too.
stamp=.venv/.primitex-setup
digest() {
    "$py" -c 'import hashlib, sys
h = hashlib.sha256()
for name in sys.argv[1:]:
    h.update(open(name, "rb").read())
print(h.hexdigest())' "$@"
}
demo_hash="$(digest pyproject.toml setup.sh)"
if [[ $mode == test ]]; then
    want="test $(digest pyproject.toml client/pyproject.toml setup.sh)"
else
    want="demo $demo_hash"
fi
if [[ -f $stamp ]] && grep -qxF "$want" "$stamp"; then
    :  # installed from these very files already
else
    export PIP_DISABLE_PIP_VERSION_CHECK=1
    if [[ $mode == test ]]; then
        echo "setup: .venv/bin/pip install -e '.[test]' -e ./client"
        .venv/bin/pip install -e '.[test]' -e ./client
        # the test install includes the demo's: a demo set-up after it has nothing to do
        printf '%s\ndemo %s\n' "$want" "$demo_hash" >"$stamp"
    else
        echo "setup: .venv/bin/pip install -e ."
        .venv/bin/pip install -e .
        echo "$want" >"$stamp"
    fi
    did_something=1
fi

if ((did_something)); then
    echo "setup: done ($mode)"
else
    echo "setup: up to date ($mode): nothing to install"
fi
