"""The VLN-GPT policy in plain PyTorch, reading a `vlngpt export` bundle.

    from vlngpt_policy import VlnGptPolicy
    policy = VlnGptPolicy("bundle/")            # model.safetensors + config.json
    logits = policy.forward(batch)              # [B, T, C + 1]; index 0 is STOP
    logits = policy.logits(batch, train=True)   # with dropout and autograd, for training

`batch` is a dict of tensors laid out as `config.json["inputs"]` describes (text, views,
view_angles, cand_feats, cand_angles, cand_mask, actions, returns, timesteps, step_mask).
Only torch and safetensors are needed. The computation mirrors the Rust model exactly:
the Decision-Transformer token layout (return, state, action per step, timestep embedding
added to each, LayerNorm, no position embedding), GPT-2 pre-LN blocks with HF tensor
names and Conv1D weights `[in, out]`, and HAMT's f_SAP head over STOP + candidates.
"""

import json
import math
import os

import torch
import torch.nn.functional as F
from safetensors.torch import load_file

MASKED = -1e9


class VlnGptPolicy:
    def __init__(self, bundle_dir, device="cpu"):
        with open(os.path.join(bundle_dir, "config.json")) as f:
            self.meta = json.load(f)
        self.config = self.meta["policy"]
        self.w = {k: v.to(device) for k, v in load_file(os.path.join(bundle_dir, "model.safetensors")).items()}

    @classmethod
    def from_weights(cls, config, weights):
        """A policy over given tensors (e.g. leaf tensors being trained)."""
        policy = cls.__new__(cls)
        policy.meta = {"policy": config}
        policy.config = config
        policy.w = weights
        return policy

    def _dropout(self, x, train):
        return F.dropout(x, self.config["dropout"], training=train)

    def _linear(self, name, x):
        return F.linear(x, self.w[name + ".weight"], self.w[name + ".bias"])

    def _conv1d(self, name, x):
        return x @ self.w[name + ".weight"] + self.w[name + ".bias"]

    def _ln(self, name, x):
        n = x.shape[-1]
        return F.layer_norm(x, (n,), self.w[name + ".weight"], self.w[name + ".bias"], 1e-5)

    def _block(self, i, x, bias, train):
        p = f"transformer.h.{i}"
        b, n, h = x.shape
        heads = self.config["n_head"]
        hd = h // heads
        q, k, v = self._conv1d(p + ".attn.c_attn", self._ln(p + ".ln_1", x)).split(h, dim=2)
        q, k, v = (t.view(b, n, heads, hd).transpose(1, 2) for t in (q, k, v))
        scores = q @ k.transpose(-1, -2) / math.sqrt(hd) + bias
        probs = self._dropout(scores.softmax(-1), train)
        y = (probs @ v).transpose(1, 2).contiguous().view(b, n, h)
        x = x + self._dropout(self._conv1d(p + ".attn.c_proj", y), train)
        m = F.gelu(self._conv1d(p + ".mlp.c_fc", self._ln(p + ".ln_2", x)), approximate="tanh")
        return x + self._dropout(self._conv1d(p + ".mlp.c_proj", m), train)

    def transformer(self, tokens, bias=None, train=False):
        """The GPT-2 stack on token embeddings `[B, N, n_embd]` (the blocks and `ln_f`);
        `bias` is an additive attention mask `[B, 1, N, N]`, causal when omitted. The
        bundle's `hf-gpt2/` folder holds the same weights for `transformers.GPT2Model`."""
        if bias is None:
            n = tokens.shape[1]
            causal = torch.ones(n, n, dtype=torch.bool, device=tokens.device).tril()
            bias = torch.zeros(n, n, device=tokens.device).masked_fill(~causal, MASKED).view(1, 1, n, n)
        out = tokens
        for i in range(self.config["n_layer"]):
            out = self._block(i, out, bias, train)
        return self._ln("transformer.ln_f", out)

    @torch.no_grad()
    def forward(self, batch):
        """Inference logits `[B, T, C + 1]` (no dropout, no autograd)."""
        return self.logits(batch, train=False)

    def logits(self, batch, train=False):
        """Logits `[B, T, C + 1]`; `train` applies dropout as in training."""
        c = self.config
        views = batch["views"].float()
        b, t = views.shape[0], views.shape[1]
        x = batch["text"].float()
        if "text_proj.weight" in self.w:
            x = self._linear("text_proj", x)
        x = x.view(b, 1, 1, -1)
        fused = torch.cat([x * views, batch["view_angles"].float()], -1)
        weights = self._linear("view_pool", fused).softmax(2)
        state_in = torch.cat([(fused * weights).sum(2), fused.mean(2)], -1)
        cands = torch.cat([x * batch["cand_feats"].float(), batch["cand_angles"].float()], -1)
        vin = cands.shape[-1]
        stop = self.w["stop_feature"].view(1, 1, 1, vin).expand(b, t, 1, vin)
        fused_cands = torch.cat([stop, cands], 2)
        candidates = self._linear("cand_proj", fused_cands)
        actions = batch["actions"].long()
        chosen = fused_cands.gather(2, actions.view(b, t, 1, 1).expand(b, t, 1, vin)).squeeze(2)
        time = F.embedding(batch["timesteps"].long().clamp(0, c["max_timestep"] - 1), self.w["embed_timestep.weight"])
        returns = self._linear("embed_return", batch["returns"].float().unsqueeze(-1) / c["return_scale"]) + time
        states = self._linear("embed_state", state_in) + time
        acts = self._linear("embed_action", chosen) + time
        h = states.shape[-1]
        tokens = self._ln("embed_ln", torch.stack([returns, states, acts], 2).view(b, 3 * t, h))
        tokens = self._dropout(tokens, train)
        valid = batch["step_mask"].bool().unsqueeze(-1).expand(b, t, 3).reshape(b, 3 * t)
        causal = torch.ones(3 * t, 3 * t, dtype=torch.bool, device=views.device).tril()
        allowed = causal.unsqueeze(0) & valid.unsqueeze(1)
        bias = torch.zeros(allowed.shape, device=views.device).masked_fill(~allowed, MASKED).unsqueeze(1)
        out = self.transformer(tokens, bias, train)
        state_out = out.view(b, t, 3, h)[:, :, 1]
        z = state_out.unsqueeze(-2) * candidates
        z = self._dropout(self._ln("sap_head.ln", F.relu(self._linear("sap_head.fc1", z))), train)
        scores = self._linear("sap_head.fc2", z).squeeze(-1)
        return scores.masked_fill(~batch["cand_mask"].bool(), MASKED)
