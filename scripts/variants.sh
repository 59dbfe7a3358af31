#!/usr/bin/env bash
# Fine-tuning objectives side by side, on one pre-trained checkpoint:
#   scripts/variants.sh BASE_RUN [RUNS_DIR] [-- vlngpt local arguments]
# BASE_RUN is a finished `vlngpt local` run directory (e.g. runs/seeds/seed-0); its
# pre-training is copied into RUNS_DIR/<variant>/pretrain and reused, so every variant
# starts from the same weights and is evaluated on the same episodes. Variants: the ODT
# objective with teacher-relabelled imitation (`--teacher-weight 1`) and the teacher term
# alone (`--odt-weight 0 --teacher-weight 1`); the pure-ODT run is BASE_RUN itself. Then
# writes RUNS_DIR/report.md (`vlngpt report --against BASE_RUN`). Arguments after `--` go
# to every `vlngpt local`: give the ones BASE_RUN was made with (e.g. --eval-episodes), so
# that the variants are evaluated on the same episodes.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
base="${1:?usage: scripts/variants.sh BASE_RUN [RUNS_DIR] [-- vlngpt local arguments]}"
shift
runs=runs/variants
if [ $# -gt 0 ] && [ "$1" != "--" ]; then runs="$1"; shift; fi
if [ "${1:-}" = "--" ]; then shift; fi
cargo build -p vlngpt
bin=target/debug/vlngpt
seed="$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1])).get("seed", 0))' "$base/config.json")"
declare -A extra=(
  [odt+teacher]="--teacher-weight 1"
  [teacher-only]="--odt-weight 0 --teacher-weight 1"
)
dirs=()
for name in odt+teacher teacher-only; do
  dir="$runs/$name"
  dirs+=("$dir")
  if [ -f "$dir/summary.json" ]; then
    echo "[variants] $name: finished run in $dir, reused"
    continue
  fi
  mkdir -p "$dir"
  [ -d "$dir/pretrain" ] || cp -r "$base/pretrain" "$dir/pretrain"
  echo "[variants] $name -> $dir"
  # shellcheck disable=SC2086
  "$bin" local --seed "$seed" --run-dir "$dir" ${extra[$name]} "$@"
done
"$bin" report "${dirs[@]}" --against "$base" --title "Fine-tuning objectives from one pre-trained checkpoint" \
  --out "$runs/report.md"
echo "[variants] report: $runs/report.md"
