#!/usr/bin/env bash
# The project's test command (the README's quick start; .ci/run runs it too): installs what the
# tests need, then runs pytest with the arguments given (none: the whole suite).
#   bash tests/run.sh                 the whole suite
#   bash tests/run.sh -m unit         the library alone (no process started), under two minutes
#   bash tests/run.sh -m process      the tests that start the stack's processes
#   bash tests/run.sh -m "not slow"   all but the long runs
set -euo pipefail
cd "$(dirname "$0")/.."

# Debian's packages the tests use: procps (the launcher tests look for stray processes with pgrep),
# g++ (the compiled balance tick), Chromium and its driver (the dashboard's browser tests drive a
# headless page).
need=()
command -v pgrep >/dev/null || need+=(procps)
command -v g++ >/dev/null || need+=(g++)
{ command -v chromium && command -v chromedriver; } >/dev/null || need+=(chromium chromium-driver)
if ((${#need[@]})); then
    sudo=""
    [ "$(id -u)" -eq 0 ] || sudo="sudo"
    echo "tests/run.sh: installing ${need[*]} (Debian packages)"
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${need[@]}" >/dev/null
fi

[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/pip install -q -e '.[test,train]'
# The compiled balance tick, built once (1-3 minutes) before the tests that compare it with the
# Python tick and the stack tests that run on it; a failed build fails here with the compiler's message.
.venv/bin/python -m whleaper.control.native
exec .venv/bin/python -m pytest "$@"
