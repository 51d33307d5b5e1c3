#!/bin/sh
# Thin wrapper: one CDC-MAPF experiment across network namespaces (needs root).
#   deploy/netns.sh check
#   deploy/netns.sh run --agents 16 --edge-processes 2 --steps 20 --delay-ms 10 --jitter-ms 2
#   deploy/netns.sh cleanup        # namespaces left by a deploy.netns process that died
# Uses the repository's virtual environment when there is one.
set -e
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
exec "$PY" -m deploy.netns "$@"
