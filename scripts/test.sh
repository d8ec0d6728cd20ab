#!/usr/bin/env bash
# Quick start 2: set up .venv (first time) and run the checks: ruff, mypy --strict, pytest.
source "$(dirname "$0")/_venv.sh"
echo "== ruff" >&2
ruff check uwb_companion tests benchmarks
ruff format --check uwb_companion tests benchmarks
echo "== mypy" >&2
mypy uwb_companion tests benchmarks
echo "== pytest" >&2
export PYTHONASYNCIODEBUG=1
# two workers (CI has 2 cores); the SITL tests share one worker so they do not compete
exec python -m pytest -p no:cacheprovider -n 2 --dist loadgroup "$@"
