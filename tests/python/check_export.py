"""Loads a `vlngpt export` bundle with its own vlngpt_policy.py (torch + safetensors only)
and checks that it reproduces the logits Rust computed on the same inputs.

usage: check_export.py BUNDLE_DIR IO_FILE TOLERANCE
IO_FILE: safetensors with the model inputs and Rust's `logits`.
"""

import json
import os
import sys

import torch
from safetensors.torch import load_file

bundle, io_file, tol = sys.argv[1], sys.argv[2], float(sys.argv[3])
sys.path.insert(0, bundle)
from vlngpt_policy import VlnGptPolicy  # noqa: E402

with open(os.path.join(bundle, "tensors.json")) as f:
    entries = json.load(f)
weights = load_file(os.path.join(bundle, "model.safetensors"))
assert sorted(e["name"] for e in entries) == sorted(weights), "tensors.json and model.safetensors disagree"
for e in entries:
    assert list(weights[e["name"]].shape) == e["shape"], e
    assert e["description"], e

policy = VlnGptPolicy(bundle)
n = policy.config["n_embd"]
assert list(weights["transformer.h.0.attn.c_attn.weight"].shape) == [n, 3 * n], "HF Conv1D layout"

io = load_file(io_file)
expected = io.pop("logits")
policy.w = {k: v.float() for k, v in policy.w.items()}
got = policy.forward(io)
assert got.shape == expected.shape, (got.shape, expected.shape)
valid = io["cand_mask"].bool()
assert torch.equal(got <= -1e8, ~valid), "masking differs"
diff = (got - expected).abs()[valid].max().item()
print(f"max |python - rust| over {int(valid.sum())} valid logits: {diff:.3g}")
sys.exit(0 if diff <= tol else 1)
