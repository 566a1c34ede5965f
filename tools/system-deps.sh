#!/usr/bin/env bash
# The Debian packages softtwin needs, installed when missing (the one list: the Makefile and
# .ci/run both call this).
#
#   tools/system-deps.sh [run|test]     install what is missing (default: test)
#   tools/system-deps.sh --check SET    only report; exit 1 when something is missing
#   tools/system-deps.sh --list SET     print the packages of SET
#
#   run:  what `make run` needs: the venv (python3-venv), the tf2_msgs build of `make setup`
#         (python3-dev, gcc, g++: softtwin.ros2.msgbuild), the web app's build (node, npm).
#         `serve --sim` needs nothing more: the twin's serial line is an os.openpty().
#   test: all of run, plus the firmware's host tests (cmake, GoogleTest), its AVR build
#         (gcc-avr, avr-libc, the Arduino core), the simavr harness (libsimavr-dev), the web
#         end-to-end tests' browser (chromium) and socat (serial experiments).
#
# Checks with dpkg-query (a no-op, well under a second, when everything is there); installs
# with apt-get (update first, DEBIAN_FRONTEND=noninteractive, --no-install-recommends), as
# root or through sudo; when neither works it names the missing packages and the command.
# Node is checked by version, not by package (NodeSource's nodejs brings its own npm): vite
# needs node ^20.19 or >= 22.12, newer than Debian 12's nodejs 18.
# Not Debian (no dpkg-query/apt-get): says what to install and exits 0.
set -euo pipefail

RUN_PKGS=(python3-venv python3-dev gcc g++ make)
TEST_PKGS=(cmake libgtest-dev googletest gcc-avr avr-libc arduino-core-avr libsimavr-dev socat)
BROWSER_PKG=chromium        # web/e2e/browser.mjs: $CHROMIUM, default /usr/bin/chromium
NODE_MIN="^20.19.0 || >=22.12.0"  # web/package-lock.json: vite's engines

mode=install
case "${1:-}" in
  --check) mode=check; shift ;;
  --list) mode=list; shift ;;
  -h|--help) sed -n '2,/^set /{/^#/s/^# \{0,1\}//p}' "$0"; exit 0 ;;
esac
set_name="${1:-test}"
case "$set_name" in
  run) wanted=("${RUN_PKGS[@]}") ;;
  test)
    wanted=("${RUN_PKGS[@]}" "${TEST_PKGS[@]}")
    if [[ -z "${CHROMIUM:-}" || ! -x "${CHROMIUM:-}" ]]; then wanted+=("$BROWSER_PKG"); fi ;;
  *) echo "system-deps: unknown set '$set_name' (run or test)" >&2; exit 2 ;;
esac

node_ok() {  # node and npm on PATH, node new enough for vite
  command -v node >/dev/null 2>&1 && command -v npm >/dev/null 2>&1 || return 1
  local v major minor
  v="$(node --version 2>/dev/null)" || return 1
  v="${v#v}"; major="${v%%.*}"; minor="${v#*.}"; minor="${minor%%.*}"
  [[ "$major" =~ ^[0-9]+$ && "$minor" =~ ^[0-9]+$ ]] || return 1
  (( (major == 20 && minor >= 19) || (major == 22 && minor >= 12) || major > 22 ))
}
node_pkgs() {  # the Debian packages for node and npm, when they are not on PATH
  command -v node >/dev/null 2>&1 || echo nodejs
  command -v npm >/dev/null 2>&1 || echo npm
}

if [[ "$mode" == list ]]; then
  printf '%s\n' "${wanted[@]}" nodejs npm
  exit 0
fi

if ! command -v dpkg-query >/dev/null 2>&1 || ! command -v apt-get >/dev/null 2>&1; then
  echo "system-deps: not a Debian system (no dpkg-query/apt-get): not checked. softtwin needs" \
       "the equivalents of: ${wanted[*]}, and node $NODE_MIN with npm" >&2
  exit 0
fi

declare -A ok=()
while read -r status pkg; do  # "ii  g++": wanted and installed ("hi": on hold, installed)
  [[ "$status" == [ih]i* ]] && ok[$pkg]=1
done < <(dpkg-query -W -f='${db:Status-Abbrev} ${Package}\n' "${wanted[@]}" 2>/dev/null || true)
missing=()
for pkg in "${wanted[@]}"; do
  [[ -n "${ok[$pkg]:-}" ]] || missing+=("$pkg")
done
node_fine=1
if ! node_ok; then
  node_fine=0
  while read -r pkg; do [[ -n "$pkg" ]] && missing+=("$pkg"); done < <(node_pkgs)
fi

too_old_node() {
  echo "system-deps: node $(node --version 2>/dev/null || echo '(none)') does not suit the web app" \
       "(vite needs node $NODE_MIN; Debian 12's nodejs is 18). Install a newer node (Debian 13's" \
       "nodejs, or NodeSource's 20/22 packages), then run make again." >&2
  exit 1
}

if (( ${#missing[@]} == 0 )); then
  (( node_fine )) || too_old_node
  exit 0
fi

cmd="sudo apt-get update && sudo apt-get install -y --no-install-recommends ${missing[*]}"
if [[ "$mode" == check ]]; then
  echo "system-deps: missing Debian packages: ${missing[*]} (install: $cmd)" >&2
  exit 1
fi

give_up() {
  echo "system-deps: missing Debian packages: ${missing[*]}" >&2
  echo "system-deps: $1. Install them (as root, or with sudo), then run make again:" >&2
  echo "    $cmd" >&2
  exit 1
}

if [[ "$(id -u)" == 0 ]]; then
  as_root=()
elif command -v sudo >/dev/null 2>&1; then
  if sudo -n true 2>/dev/null; then
    as_root=(sudo -n)
  elif [[ -t 0 ]]; then
    as_root=(sudo)
    echo "system-deps: installing ${missing[*]} with sudo (it may ask for your password)" >&2
  else
    give_up "not root, and sudo needs a password but there is no terminal to ask on"
  fi
else
  give_up "not root, and sudo is not installed"
fi

echo "system-deps: installing ${missing[*]}" >&2
"${as_root[@]}" env DEBIAN_FRONTEND=noninteractive apt-get update -qq \
  || give_up "apt-get update failed"
"${as_root[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" \
  || give_up "apt-get install failed"
hash -r
node_ok || too_old_node
