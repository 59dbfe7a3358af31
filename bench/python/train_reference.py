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

config = json.loads(sys.argv[1])
b, t, cands, threads, warmup, measured = (int(x) for x in sys.argv[2:8])
torch.set_num_threads(threads)
torch.manual_seed(0)
h, layers = config["n_embd"], config["n_layer"]
vin = config["view_dim"] + 4 * config["angle_repeat"]


def linear(name, n_in, n_out, w):
    w[name + ".weight"] = torch.randn(n_out, n_in) * (1.0 / n_in) ** 0.5
    w[name + ".bias"] = torch.zeros(n_out)


def norm(name, n, w):
    w[name + ".weight"] = torch.ones(n)
    w[name + ".bias"] = torch.zeros(n)


w = {}
if config["text_dim"] != config["view_dim"]:
    linear("text_proj", config["text_dim"], config["view_dim"], w)
linear("view_pool", vin, 1, w)
linear("embed_state", 2 * vin, h, w)
linear("embed_action", vin, h, w)
linear("embed_return", 1, h, w)
w["embed_timestep.weight"] = torch.randn(config["max_timestep"], h)
norm("embed_ln", h, w)
w["stop_feature"] = torch.randn(vin) * 0.02
linear("cand_proj", vin, h, w)
linear("sap_head.fc1", h, h, w)
norm("sap_head.ln", h, w)
linear("sap_head.fc2", h, 1, w)
for i in range(layers):
    p = f"transformer.h.{i}"
    norm(p + ".ln_1", h, w)
    norm(p + ".ln_2", h, w)
    for name, n_in, n_out in [("attn.c_attn", h, 3 * h), ("attn.c_proj", h, h), ("mlp.c_fc", h, 4 * h), ("mlp.c_proj", 4 * h, h)]:
        w[f"{p}.{name}.weight"] = torch.randn(n_in, n_out) * 0.02
        w[f"{p}.{name}.bias"] = torch.zeros(n_out)
norm("transformer.ln_f", h, w)
for v in w.values():
    v.requires_grad_(True)
params = list(w.values())
policy = VlnGptPolicy.from_weights(config, w)
optimizer = torch.optim.AdamW(params, lr=1e-4, weight_decay=0.01)

a = 4 * config["angle_repeat"]
batch = {
    "text": torch.randn(b, config["text_dim"]),
    "views": torch.randn(b, t, 36, config["view_dim"]),
    "view_angles": torch.randn(b, t, 36, a),
    "cand_feats": torch.randn(b, t, cands, config["view_dim"]),
    "cand_angles": torch.randn(b, t, cands, a),
    "cand_mask": torch.ones(b, t, cands + 1, dtype=torch.bool),
    "actions": torch.randint(0, cands + 1, (b, t)),
    "returns": torch.randn(b, t),
    "timesteps": torch.arange(t).unsqueeze(0).expand(b, t).contiguous(),
    "step_mask": torch.ones(b, t, dtype=torch.bool),
}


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
