#!/usr/bin/env bash
# Multi-seed local-mode runs and their report.
#   scripts/seeds.sh [N] [RUNS_DIR] [-- extra `vlngpt local` arguments]
# runs `vlngpt local --seed S --run-dir RUNS_DIR/seed-S` for S = 0..N-1 (a finished run is
# reused, an interrupted one resumed), then writes RUNS_DIR/report.md with
# `vlngpt report` (per-seed figures with 95 % intervals, mean and range over seeds, and the
# paired fine-tuned − pre-trained difference).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
n="${1:-3}"
runs="${2:-runs/seeds}"
shift $(( $# > 2 ? 2 : $# ))
if [ "${1:-}" = "--" ]; then shift; fi
cargo build --release -p vlngpt
bin=target/release/vlngpt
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
