"""Checks the bundle's IncrementalPolicy (vlngpt_policy.py) against the logits Rust's
actor-side decoder (`policy/src/inference.rs`) produced step by step on the same inputs,
through episode resets and a sliding context window.

usage: check_incremental.py BUNDLE_DIR IO_FILE TOLERANCE
IO_FILE: safetensors with the inputs `[B, T, ...]`, Rust's per-step `logits` `[T, B, C + 1]`,
`context_steps` (the K Rust decoded with) and `reset` `[T, B]` (1 where a row starts a new
episode at that step).
"""

import os
import sys

import torch
from safetensors.torch import load_file

bundle, io_file, tol = sys.argv[1], sys.argv[2], float(sys.argv[3])
sys.path.insert(0, bundle)
from vlngpt_policy import IncrementalPolicy, VlnGptPolicy  # noqa: E402

io = load_file(io_file)
expected = io.pop("logits")
reset = io.pop("reset").bool()
policy = VlnGptPolicy(bundle)
policy.config["context_steps"] = int(io.pop("context_steps").item())
policy.w = {k: v.float() for k, v in policy.w.items()}
b, t = io["views"].shape[:2]
actor = IncrementalPolicy(policy, b)
worst = 0.0
for s in range(t):
    rows = [r for r in range(b) if reset[s, r]]
    if rows:
        actor.reset_rows(rows)
    step = {k: v if k == "text" else v[:, s : s + 1] for k, v in io.items()}
    prev = io["actions"][:, s - 1] if s > 0 else torch.zeros(b, dtype=torch.long)
    got = actor.step(step, prev)
    valid = step["cand_mask"][:, 0].bool()
    assert torch.equal(got <= -1e8, ~valid), f"step {s}: masking differs"
    worst = max(worst, (got - expected[s]).abs()[valid].max().item())
print(f"max |python - rust| over {t} incremental steps of {b} rows: {worst:.3g}")
sys.exit(0 if worst <= tol else 1)
