#!/usr/bin/env bash
# Quick start 1: set up .venv (first time) and run the demo: the whole daemon against the
# simulated board (virtual CAN bus, 5 neighbours) and a mock autopilot on loopback.
source "$(dirname "$0")/_venv.sh"
exec uwb-companion demo "$@"
