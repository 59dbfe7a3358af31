"""PyTorch reference for the training-throughput benchmark: the same VLN-GPT policy
(learner/python/vlngpt_policy.py, the forward pass shipped in export bundles), the same
shapes, loss (masked cross-entropy over STOP + candidates), gradient clipping and AdamW,
on the same libtorch and thread count as the Rust side. Prints one JSON line.

usage: train_reference.py CONFIG_JSON BATCH STEPS CANDIDATES THREADS WARMUP MEASURED
"""

import json
import os
import sys
import time

import torch
import torch.nn.functional as F
import torch.optim.optimizer as torch_optimizer

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "learner", "python"))
from vlngpt_policy import VlnGptPolicy  # noqa: E402
from reference_weights import random_batch, random_weights  # noqa: E402

config = json.loads(sys.argv[1])
b, t, cands, threads, warmup, measured = (int(x) for x in sys.argv[2:8])
torch.set_num_threads(threads)
torch.manual_seed(0)
w = random_weights(config)
for v in w.values():
    v.requires_grad_(True)
params = list(w.values())
policy = VlnGptPolicy.from_weights(config, w)
optimizer = torch.optim.AdamW(params, lr=1e-4, weight_decay=0.01)

batch = random_batch(config, b, t, cands)


def step():
    """One optimizer step; returns the perf_counter marks between the phases of the Rust
    side's split (forward with loss | zero_grad + backward | clipping | AdamW)."""
    marks = [time.perf_counter()]
    logits = policy.logits(batch, train=True)
    losses = F.cross_entropy(logits.reshape(-1, cands + 1), batch["actions"].reshape(-1), reduction="none")
    mask = batch["step_mask"].reshape(-1).float()
    loss = (losses * mask).sum() / mask.sum()
    marks.append(time.perf_counter())
    optimizer.zero_grad(set_to_none=False)
    loss.backward()
    marks.append(time.perf_counter())
    torch.nn.utils.clip_grad_norm_(params, 1.0)
    marks.append(time.perf_counter())
    optimizer.step()
    loss.item()
    marks.append(time.perf_counter())
    return marks


def median(xs):
    xs = sorted(xs)
    return xs[len(xs) // 2]


for _ in range(warmup):
    step()
runs = [step() for _ in range(measured)]
times = sorted(m[4] - m[0] for m in runs)
total = median(times)
phases = {name: median([m[i + 1] - m[i] for m in runs]) for i, name in enumerate(["forward", "backward", "clip", "optimizer"])}
print(json.dumps({
    "seconds_per_step_median": total,
    "seconds_per_step_all": times,
    "phase_seconds_median": phases,
    "tokens_per_second": b * 3 * t / total,
    "torch_version": torch.__version__,
    "threads": torch.get_num_threads(),
    # what torch.optim picks when neither fused nor foreach is asked for (for-loop on CPU)
    "adamw_implementation": "foreach" if torch_optimizer._default_to_fused_or_foreach(params, False, False)[1] else "for-loop",
}))
