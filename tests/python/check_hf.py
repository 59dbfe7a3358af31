"""Loads a bundle's `hf-gpt2/` folder with transformers.GPT2Model.from_pretrained and checks
that it has no missing or unexpected keys and that its hidden states equal the bundle's
own transformer (vlngpt_policy.py) on the same input embeddings.

usage: check_hf.py BUNDLE_DIR TOLERANCE
"""

import os
import sys

import torch
from transformers import GPT2Model

bundle, tol = sys.argv[1], float(sys.argv[2])
sys.path.insert(0, bundle)
from vlngpt_policy import VlnGptPolicy  # noqa: E402

model, info = GPT2Model.from_pretrained(os.path.join(bundle, "hf-gpt2"), output_loading_info=True)
problems = {k: v for k, v in info.items() if v}
assert not problems, f"loading problems: {problems}"
model = model.float().eval()

policy = VlnGptPolicy(bundle)
policy.w = {k: v.float() for k, v in policy.w.items()}
n = policy.config["n_embd"]
torch.manual_seed(0)
tokens = torch.randn(2, 3 * policy.config["context_steps"], n)
with torch.no_grad():
    ours = policy.transformer(tokens)
    theirs = model(inputs_embeds=tokens).last_hidden_state
diff = (ours - theirs).abs().max().item()
print(f"max |GPT2Model - bundle| over {ours.numel()} hidden values: {diff:.3g}")
sys.exit(0 if diff <= tol else 1)
