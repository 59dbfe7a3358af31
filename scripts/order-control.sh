#!/usr/bin/env bash
# How much a pre-trained policy uses the order of its instruction's clauses: evaluates one
# checkpoint (embedded environment, default seed) on val_unseen three times, with the
# instructions as generated, cut into clauses and rejoined as sentences in the same order
# (a control for the rewording), and with the clauses shuffled (all but the last, the
# stop clause, which stays last). Same episodes, starts and goals each time.
#   scripts/order-control.sh RUN_DIR [OUT_DIR]
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
run=${1:?usage: scripts/order-control.sh RUN_DIR [OUT_DIR]}
out=${2:-$run/order-control}
bin=${VLNGPT:-target/release/vlngpt}
[ -x "$bin" ] || cargo build --release -p vlngpt
python=.venv/bin/python
[ -x "$python" ] || python=python3
mkdir -p "$out"
"$bin" data gen-embedded --out "$out/data" >/dev/null
for variant in rejoined shuffled; do
  rm -rf "$out/data-$variant"
  cp -r "$out/data" "$out/data-$variant"
  "$python" - "$out/data/tasks/R2R_val_unseen.json" "$out/data-$variant/tasks/R2R_val_unseen.json" "$variant" <<'PY'
import json, random, re, sys
src, dst, variant = sys.argv[1:]
rng = random.Random(0)
episodes = json.load(open(src))
for e in episodes:
    new = []
    for text in e["instructions"]:
        parts = [p.strip().rstrip(".") for p in re.split(r"(?<=\.)\s+|,\s*(?:then\s+)?|\s+then\s+|\s+and\s+", text)]
        parts = [p for p in parts if p]
        body, last = parts[:-1], parts[-1:]
        if variant == "shuffled" and len(set(body)) > 1:
            shuffled = body[:]
            while shuffled == body:
                rng.shuffle(shuffled)
            body = shuffled
        new.append(". ".join(p[0].upper() + p[1:] for p in body + last) + ".")
    e["instructions"] = new
json.dump(episodes, open(dst, "w"))
PY
done
for variant in "" -rejoined -shuffled; do
  echo "== instructions${variant:- as generated}"
  "$bin" eval --checkpoint "$run" --data-dir "$out/data$variant" --split val_unseen --out "$out/eval${variant:-}" \
    --log-level error | grep -E "episodes|val_unseen"
done
# the generated data (features included) is large and made again in seconds
rm -rf "$out/data" "$out/data-rejoined" "$out/data-shuffled"
