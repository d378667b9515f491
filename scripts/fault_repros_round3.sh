#!/usr/bin/env bash
# The fault reproductions of issue 20 ("Faults and hostile input, round three"), run against this
# checkout: one line each, "item | exit code | first line of stderr" (and what to look at).
# Each area's reproductions are one file in scripts/faults3/; each item is also a test.
#   bash scripts/fault_repros_round3.sh
set -u
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
export M="${MMCTL:-$ROOT/.venv/bin/mmctl}"
export B="$ROOT/configs/four_tank.yaml"
export D="--set simulation.duration=60"
export PY="$(dirname "$M")/python"
for part in "$ROOT"/scripts/faults3/*.sh; do
  WORK="$(mktemp -d)"
  ( cd "$WORK" && source "$ROOT/scripts/faults3/_lib.sh" && source "$part" )
  rm -rf "$WORK"
done
