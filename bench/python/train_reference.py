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
    logits = policy.logits(batch, train=True)
    losses = F.cross_entropy(logits.reshape(-1, cands + 1), batch["actions"].reshape(-1), reduction="none")
    mask = batch["step_mask"].reshape(-1).float()
    loss = (losses * mask).sum() / mask.sum()
    optimizer.zero_grad(set_to_none=False)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, 1.0)
    optimizer.step()
    return loss.item()


for _ in range(warmup):
    step()
times = []
for _ in range(measured):
    start = time.perf_counter()
    step()
    times.append(time.perf_counter() - start)
times.sort()
median = times[len(times) // 2]
print(json.dumps({
    "seconds_per_step_median": median,
    "seconds_per_step_all": times,
    "tokens_per_second": b * 3 * t / median,
    "torch_version": torch.__version__,
    "threads": torch.get_num_threads(),
}))
