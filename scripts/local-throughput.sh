#!/usr/bin/env bash
# Local-mode throughput: the actors' environment steps/s (and the learner's steps/s) of
# `vlngpt local` for actors x slots in {1, 2} x {8, 32}, each fine-tuning the same
# pre-trained checkpoint for the same number of learner steps, one configuration after
# another on this machine (learner, replay shards and actors share its cores, as in
# local mode). Writes OUT_DIR/a<A>-s<S>/ run directories and prints a Markdown table
# generated from their summary.json files (also written to OUT_DIR/table.md).
#
# usage: scripts/local-throughput.sh PRETRAINED_RUN_DIR OUT_DIR [ONLINE_ITERATIONS]
#   PRETRAINED_RUN_DIR  a `vlngpt local` run directory whose pretrain/ holds a finished
#                       checkpoint and baseline.json (pre-training is reused, not rerun)
#   ONLINE_ITERATIONS   learner steps per configuration (default 100)
# VLNGPT: the binary (default target/release/vlngpt). Run it from the repository root:
# instruction embeddings are cached under ./runs/cache, as `vlngpt local` does by default.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
vlngpt="${VLNGPT:-$root/target/release/vlngpt}"
pretrained="${1:?usage: $0 PRETRAINED_RUN_DIR OUT_DIR [ONLINE_ITERATIONS]}"
out="${2:?usage: $0 PRETRAINED_RUN_DIR OUT_DIR [ONLINE_ITERATIONS]}"
iterations="${3:-100}"

[ -x "$vlngpt" ] || { echo "no vlngpt binary at $vlngpt (cargo build --release -p vlngpt, or set VLNGPT)" >&2; exit 2; }
for f in baseline.json checkpoints/latest; do
  [ -e "$pretrained/pretrain/$f" ] || { echo "$pretrained/pretrain/$f is missing: not a finished local-mode pre-training" >&2; exit 2; }
done
mkdir -p "$out"

for actors in 1 2; do
  for slots in 8 32; do
    run="$out/a$actors-s$slots"
    if [ -e "$run/summary.json" ] && python3 -c "import json, sys; sys.exit(json.load(open('$run/summary.json'))['online_steps'] != $iterations)"; then
      echo "[throughput] $run done with $iterations learner steps, kept"
      continue
    fi
    rm -rf "$run"
    mkdir -p "$run"
    cp -r "$pretrained/pretrain" "$run/pretrain"
    echo "[throughput] actors $actors, slots $slots: $iterations learner steps -> $run"
    "$vlngpt" local --run-dir "$run" --actors "$actors" --slots "$slots" \
      --online-iterations "$iterations" --online-eval-every 0 --eval-episodes 20 \
      >"$run/stdout.log" 2>&1 || { tail -n 20 "$run/stdout.log"; echo "[throughput] $run failed" >&2; exit 1; }
  done
done

python3 - "$out" <<'PY' | tee "$out/table.md"
import json, pathlib, sys
out = pathlib.Path(sys.argv[1])
print("| actors | slots | env steps/s | per actor | learner steps/s | actor episodes | mean policy lag |")
print("|---|---|---|---|---|---|---|")
for actors in (1, 2):
    for slots in (8, 32):
        s = json.loads((out / f"a{actors}-s{slots}" / "summary.json").read_text())
        env = s["env_steps_per_second"]
        print(f"| {actors} | {slots} | {env:,.0f} | {env / actors:,.0f} | {s['learner_steps_per_second']:.2f} "
              f"| {s['actor_episodes']:,} | {s['mean_policy_lag']:.2f} |")
PY
