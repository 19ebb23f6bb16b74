#!/usr/bin/env bash
# Set up a virtual environment (once, and again when pyproject.toml changes), then:
#   ./dev.sh demo [ARGS]   clad-exp run demo: simulate -> store -> train CLAD and PDPP (2 seeds)
#                          -> evaluate beside the baselines; prints its tables (ARGS: clad-exp run's)
#   ./dev.sh test [ARGS]   the test suite (pytest ARGS)
#   ./dev.sh setup         only the environment
# TORCH_SPEC picks the torch build: the default is the CPU build; GPU users set TORCH_SPEC=torch
# (PyPI's Linux wheel is CUDA-enabled) or any pip requirement for their CUDA version.
set -euo pipefail
cd "$(dirname "$0")"
VENV="${CLAD_VENV:-.venv}"
TORCH_SPEC="${TORCH_SPEC:-torch==2.13.0}"
PYTHON="${PYTHON:-python3}"

setup() {
    if [ ! -x "$VENV/bin/python" ]; then
        "$PYTHON" -m venv "$VENV"
    fi
    local stamp="$VENV/.clad-installed"
    local want
    want="$(cat pyproject.toml; echo "$TORCH_SPEC")"
    if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
        local log="$VENV/setup.log"
        echo "setting up $VENV ($TORCH_SPEC; log: $log) ..." >&2
        if ! {
            "$VENV/bin/python" -m pip install --upgrade pip &&
                "$VENV/bin/python" -m pip install "$TORCH_SPEC" &&
                "$VENV/bin/python" -m pip install -e '.[test,text,vision]'
        } > "$log" 2>&1; then
            tail -n 30 "$log" >&2
            echo "set-up failed: see $log" >&2
            exit 1
        fi
        printf '%s' "$want" > "$stamp"
    fi
}

cmd="${1:-}"
[ $# -gt 0 ] && shift
case "$cmd" in
    setup) setup ;;
    test) setup; exec "$VENV/bin/python" -m pytest "$@" ;;
    demo) setup; exec "$VENV/bin/clad-exp" run demo "$@" ;;
    *) echo "usage: ./dev.sh demo|test|setup [ARGS]" >&2; exit 2 ;;
esac
