#!/usr/bin/env bash
# Multi-seed local-mode runs and their report.
#   scripts/seeds.sh [N] [RUNS_DIR] [-- extra `vlngpt local` arguments]
# runs `vlngpt local --seed S --run-dir RUNS_DIR/seed-S` for S = 0..N-1 (a finished run is
# reused, an interrupted one resumed), then writes RUNS_DIR/report.md with
# `vlngpt report` (per-seed figures with 95 % intervals, mean and range over seeds, and the
# paired fine-tuned − pre-trained difference).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
n=3
runs=runs/seeds
positional=0
while [ $# -gt 0 ] && [ "$1" != "--" ]; do
  case $positional in
    0) n="$1" ;;
    1) runs="$1" ;;
    *) echo "usage: scripts/seeds.sh [N] [RUNS_DIR] [-- vlngpt local arguments]" >&2; exit 2 ;;
  esac
  positional=$((positional + 1))
  shift
done
if [ "${1:-}" = "--" ]; then shift; fi
case "$n" in ''|*[!0-9]*) echo "N must be a number, not '$n'" >&2; exit 2 ;; esac
# the profile `make run` uses (dependencies fully optimised)
cargo build -p vlngpt
bin=target/debug/vlngpt
dirs=()
for ((s = 0; s < n; s++)); do
  dir="$runs/seed-$s"
  dirs+=("$dir")
  if [ -f "$dir/summary.json" ]; then
    echo "[seeds] seed $s: finished run in $dir, reused"
    continue
  fi
  echo "[seeds] seed $s of $n -> $dir"
  "$bin" local --seed "$s" --run-dir "$dir" "$@"
done
"$bin" report "${dirs[@]}" --out "$runs/report.md"
echo "[seeds] report: $runs/report.md"
