"""PyTorch reference for the actor-inference benchmark: the export bundle's
IncrementalPolicy (learner/python/vlngpt_policy.py, the same key/value-cache decoding as
the actors), the same shapes, random weights and inputs, on the same libtorch and thread
count as the Rust side. Times T steps over B rows, best of REPEATS. Prints one JSON line.

usage: actor_reference.py CONFIG_JSON BATCH STEPS CANDIDATES THREADS REPEATS
"""

import json
import os
import sys
import time

import torch

here = os.path.dirname(__file__)
sys.path.insert(0, os.path.join(here, "..", "..", "learner", "python"))
sys.path.insert(0, here)
from vlngpt_policy import IncrementalPolicy, VlnGptPolicy  # noqa: E402
from reference_weights import random_batch, random_weights  # noqa: E402

config = json.loads(sys.argv[1])
b, t, cands, threads, repeats = (int(x) for x in sys.argv[2:7])
torch.set_num_threads(threads)
torch.manual_seed(0)
policy = VlnGptPolicy.from_weights(config, random_weights(config))
data = random_batch(config, b, t, cands)
prev = torch.zeros(b, dtype=torch.long)
best = float("inf")
for _ in range(repeats):
    start = time.perf_counter()
    actor = IncrementalPolicy(policy, b)
    for s in range(t):
        actor.step({k: v if k == "text" else v[:, s : s + 1] for k, v in data.items()}, prev)
    best = min(best, time.perf_counter() - start)
print(json.dumps({
    "seconds": best,
    "decisions_per_second": b * t / best,
    "torch_version": torch.__version__,
    "threads": torch.get_num_threads(),
}))
