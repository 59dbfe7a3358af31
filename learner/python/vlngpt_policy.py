"""The VLN-GPT policy in plain PyTorch, reading a `vlngpt export` bundle.

    from vlngpt_policy import VlnGptPolicy, IncrementalPolicy
    policy = VlnGptPolicy("bundle/")            # model.safetensors + config.json
    logits = policy.forward(batch)              # [B, T, C + 1]; index 0 is STOP
    logits = policy.logits(batch, train=True)   # with dropout and autograd, for training
    actor = IncrementalPolicy(policy, rows=B)   # step by step with a key/value cache,
    logits = actor.step(step_batch, prev)       # as vlngpt's actors run it: [B, C + 1]

`batch` is a dict of tensors laid out as `config.json["inputs"]` describes (text, views,
view_angles, cand_feats, cand_angles, cand_mask, actions, returns, timesteps, step_mask).
Only torch and safetensors are needed. The computation mirrors the Rust model exactly:
the Decision-Transformer token layout (return, state, action per step, timestep embedding
added to each, LayerNorm, no position embedding), GPT-2 pre-LN blocks with HF tensor
names and Conv1D weights `[in, out]`, and HAMT's f_SAP head over STOP + candidates;
with `clause_match` or `clause_attention` in the configuration (beyond the paper), also
the clause match and clause attention of `policy/src/model.rs`.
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

    def _block(self, i, x, bias, train, past=None):
        """Block `i` on new tokens `x` `[B, N, H]` after cached `past` keys and values
        (`[B, heads, L, head_dim]` each, or None); `bias` `[B, 1, N, L + N]`. Returns the
        output and the keys and values extended with the new tokens'."""
        p = f"transformer.h.{i}"
        b, n, h = x.shape
        heads = self.config["n_head"]
        hd = h // heads
        q, k, v = self._conv1d(p + ".attn.c_attn", self._ln(p + ".ln_1", x)).split(h, dim=2)
        q, k, v = (t.view(b, n, heads, hd).transpose(1, 2) for t in (q, k, v))
        if past is not None:
            k, v = torch.cat([past[0], k], 2), torch.cat([past[1], v], 2)
        scores = q @ k.transpose(-1, -2) / math.sqrt(hd) + bias
        probs = self._dropout(scores.softmax(-1), train)
        y = (probs @ v).transpose(1, 2).contiguous().view(b, n, h)
        x = x + self._dropout(self._conv1d(p + ".attn.c_proj", y), train)
        m = F.gelu(self._conv1d(p + ".mlp.c_fc", self._ln(p + ".ln_2", x)), approximate="tanh")
        return x + self._dropout(self._conv1d(p + ".mlp.c_proj", m), train), (k, v)

    def transformer(self, tokens, bias=None, train=False, past=None):
        """The GPT-2 stack on token embeddings `[B, N, n_embd]` (the blocks and `ln_f`);
        `bias` is an additive attention mask `[B, 1, N, L + N]`, causal when omitted;
        `past` the per-layer keys and values of L earlier tokens. Returns the states, and
        with `past` given (a list, possibly empty) also the extended caches. The bundle's
        `hf-gpt2/` folder holds the same weights for `transformers.GPT2Model`."""
        if bias is None:
            n = tokens.shape[1]
            causal = torch.ones(n, n, dtype=torch.bool, device=tokens.device).tril()
            bias = torch.zeros(n, n, device=tokens.device).masked_fill(~causal, MASKED).view(1, 1, n, n)
        out, caches = tokens, []
        for i in range(self.config["n_layer"]):
            out, cache = self._block(i, out, bias, train, past[i] if past else None)
            caches.append(cache)
        out = self._ln("transformer.ln_f", out)
        return out if past is None else (out, caches)

    @torch.no_grad()
    def forward(self, batch):
        """Inference logits `[B, T, C + 1]` (no dropout, no autograd)."""
        return self.logits(batch, train=False)

    def logits(self, batch, train=False):
        """Logits `[B, T, C + 1]`; `train` applies dropout as in training."""
        e = self.embed_steps(batch)
        b, t, h = e["states"].shape
        tokens = self._ln("embed_ln", torch.stack([e["returns"], e["states"], e["actions"]], 2).view(b, 3 * t, h))
        tokens = self._dropout(tokens, train)
        valid = batch["step_mask"].bool().unsqueeze(-1).expand(b, t, 3).reshape(b, 3 * t)
        causal = torch.ones(3 * t, 3 * t, dtype=torch.bool, device=tokens.device).tril()
        allowed = causal.unsqueeze(0) & valid.unsqueeze(1)
        bias = torch.zeros(allowed.shape, device=tokens.device).masked_fill(~allowed, MASKED).unsqueeze(1)
        out = self.transformer(tokens, bias, train)
        state_out = out.view(b, t, 3, h)[:, :, 1]
        return self.action_logits(state_out, self.scored_candidates(state_out, e), batch["cand_mask"], train)

    def scored_candidates(self, state_out, e):
        """The candidates `[B, T, C + 1, H]` f_SAP scores against state outputs `[B, T, H]`:
        the steps' projected candidates, plus with `clause_attention` in the configuration
        (beyond the paper) what the clauses each state attends to add."""
        k = self.config.get("clause_attention", 0)
        if not k:
            return e["candidates"]
        b, t, h = state_out.shape
        clauses = e["text"].view(b, k, -1)
        present = clauses.abs().sum(-1) > 0
        query = self._linear("clause_attention.query", state_out)
        scores = query @ self._linear("clause_attention.key", clauses).transpose(1, 2) / math.sqrt(h)
        weights = scores.masked_fill(~present.unsqueeze(1), MASKED).softmax(-1)
        x_t = (weights @ self._linear("clause_attention.value", clauses)).view(b, t, 1, -1)
        gated = torch.cat([x_t * e["observed_candidates"], e["cand_angles"]], -1)
        cands = self._linear("clause_attention.cand_proj", gated)
        stop = self._linear("clause_attention.stop_proj", x_t)
        return e["candidates"] + torch.cat([stop, cands], 2)

    def action_logits(self, state_out, candidates, cand_mask, train=False):
        """f_SAP: logits `[.., C + 1]` of state outputs `[.., H]` over candidates `[.., C + 1, H]`."""
        z = state_out.unsqueeze(-2) * candidates
        z = self._dropout(self._ln("sap_head.ln", F.relu(self._linear("sap_head.fc1", z))), train)
        scores = self._linear("sap_head.fc2", z).squeeze(-1)
        return scores.masked_fill(~cand_mask.bool(), MASKED)

    def embed_action_token(self, fused, timesteps):
        """The action token of fused candidates `[B, V + A]` taken at `timesteps` `[B]`."""
        c = self.config
        time = F.embedding(timesteps.long().clamp(0, c["max_timestep"] - 1), self.w["embed_timestep.weight"])
        return self._linear("embed_action", fused) + time

    def observe(self, feats, angles):
        """The observation embedding o^E of view features with their angle features."""
        if "obs_embed.weight" in self.w:
            return self._linear("obs_embed", torch.cat([feats, angles], -1))
        return feats

    def embed_steps(self, batch):
        """Per-step token embeddings (before LayerNorm) and candidates, as a dict."""
        c = self.config
        views = batch["views"].float()
        b, t = views.shape[0], views.shape[1]
        x = batch["text"].float()
        if "text_proj.weight" in self.w:
            x = self._linear("text_proj", x)
        x = x.view(b, 1, 1, -1)
        view_angles = batch["view_angles"].float()
        fused = torch.cat([x * self.observe(views, view_angles), view_angles], -1)
        weights = self._linear("view_pool", fused).softmax(2)
        state_in = torch.cat([(fused * weights).sum(2), fused.mean(2)], -1)
        cand_angles = batch["cand_angles"].float()
        observed = self.observe(batch["cand_feats"].float(), cand_angles)
        cands = torch.cat([x * observed, cand_angles], -1)
        vin = cands.shape[-1]
        stop = self.w["stop_feature"].view(1, 1, 1, vin).expand(b, t, 1, vin)
        fused_cands = torch.cat([stop, cands], 2)
        candidates = self._linear("cand_proj", fused_cands)
        actions = batch["actions"].long()
        chosen = fused_cands.gather(2, actions.view(b, t, 1, 1).expand(b, t, 1, vin)).squeeze(2)
        time = F.embedding(batch["timesteps"].long().clamp(0, c["max_timestep"] - 1), self.w["embed_timestep.weight"])
        returns = self._linear("embed_return", batch["returns"].float().unsqueeze(-1) / c["return_scale"]) + time
        states = self._linear("embed_state", state_in) + time
        k = c.get("clause_match", 0)
        if k:
            # beyond the paper: each clause's cosine with every view and candidate feature
            text = batch["text"].float()
            cv = clause_cosines(views, text, k)
            states = states + self._linear("clause_match.state", torch.cat([cv.amax(2), cv.mean(2)], -1))
            cc = clause_cosines(batch["cand_feats"].float(), text, k)
            valid = batch["cand_mask"].bool()[..., 1 : 1 + cc.shape[2]].unsqueeze(-1).float()
            mean = (cc * valid).sum(2, keepdim=True) / valid.sum(2, keepdim=True).clamp_min(1.0)
            matched = self._linear("clause_match.cand", torch.cat([cc, (cc - mean) * valid], -1))
            candidates = candidates + torch.cat([torch.zeros_like(matched[:, :, :1]), matched], 2)
        acts = self._linear("embed_action", chosen) + time
        return {
            "returns": returns,
            "states": states,
            "actions": acts,
            "candidates": candidates,
            "fused_candidates": fused_cands,
            "observed_candidates": observed,
            "cand_angles": cand_angles,
            "text": batch["text"].float(),
        }


def unit(x):
    """Rows of `x` scaled to unit length along the last axis (zero rows stay zero)."""
    return x / x.norm(dim=-1, keepdim=True).clamp_min(1e-6)


def clause_cosines(feats, text, clauses):
    """Cosines `[B, T, N, K]` of features `[B, T, N, V]` with the `clauses` clause vectors
    of the instruction embeddings `text` `[B, K * V]` (0 where either is all zeros)."""
    b = text.shape[0]
    return unit(feats) @ unit(text.reshape(b, clauses, -1)).transpose(1, 2).unsqueeze(1)


class IncrementalPolicy:
    """Batched step-by-step decoding with a key/value cache, exactly as vlngpt's actors
    run the policy (`policy/src/inference.rs`): each step appends the previous action's
    token, then this step's return and state tokens, and attends to the cached keys of the
    row's current episode within the last 3K - 1 tokens (K = `context_steps`); when a row's
    window slides, every cache is rebuilt from the stored token embeddings."""

    def __init__(self, policy, rows):
        self.p = policy
        self.rows = rows
        self.steps = [0] * rows
        self.caches = []
        self.tokens = None
        self.valid = None
        self.prev_fused = None
        self.prev_times = None

    def reset_rows(self, rows):
        """Starts new episodes in `rows` (their history is masked out)."""
        for r in rows:
            self.steps[r] = 0
            if self.valid is not None:
                self.valid[r] = False

    @torch.no_grad()
    def step(self, batch, prev_actions):
        """One step: `batch` holds this step's inputs (T = 1) for every row, `prev_actions`
        `[B]` the actions chosen at the previous step (ignored at a row's first step).
        Returns masked logits `[B, C + 1]`."""
        p, c, b = self.p, self.p.config, self.rows
        e = p.embed_steps(batch)
        h = e["states"].shape[-1]
        device = e["states"].device
        has_prev = torch.tensor([s > 0 for s in self.steps], device=device)
        if self.prev_fused is None:
            action = torch.zeros(b, h, device=device)
        else:
            vin = self.prev_fused.shape[-1]
            idx = prev_actions.long().clamp(0, self.prev_fused.shape[1] - 1).view(b, 1, 1).expand(b, 1, vin)
            action = p.embed_action_token(self.prev_fused.gather(1, idx).squeeze(1), self.prev_times)
        new = p._ln("embed_ln", torch.stack([action, e["returns"][:, 0], e["states"][:, 0]], 1))
        ones = torch.ones(b, dtype=torch.bool, device=device)
        new_valid = torch.stack([has_prev, ones, ones], 1)
        past_len = 0 if self.tokens is None else self.tokens.shape[1]
        tokens = new if self.tokens is None else torch.cat([self.tokens, new], 1)
        valid = new_valid if self.valid is None else torch.cat([self.valid, new_valid], 1)
        self.steps = [s + 1 for s in self.steps]
        window = 3 * c["context_steps"] - 1
        if any(s > c["context_steps"] for s in self.steps):
            keep = min(window, tokens.shape[1])
            tokens, valid = tokens[:, -keep:], valid[:, -keep:]
            causal = torch.ones(keep, keep, dtype=torch.bool, device=device).tril()
            allowed = causal.unsqueeze(0) & valid.unsqueeze(1)
            bias = torch.zeros(allowed.shape, device=device).masked_fill(~allowed, MASKED).unsqueeze(1)
            out, self.caches = p.transformer(tokens, bias, past=[])
            self.tokens, self.valid = tokens, valid
            out = out[:, -3:]
        else:
            past_allowed = (
                torch.zeros(b, 3, 0, dtype=torch.bool, device=device)
                if self.valid is None
                else self.valid.unsqueeze(1).expand(b, 3, past_len)
            )
            causal = torch.ones(3, 3, dtype=torch.bool, device=device).tril().unsqueeze(0)
            allowed = torch.cat([past_allowed, causal & new_valid.unsqueeze(1)], 2)
            bias = torch.zeros(allowed.shape, device=device).masked_fill(~allowed, MASKED).unsqueeze(1)
            out, caches = p.transformer(new, bias, past=self.caches)
            if tokens.shape[1] > window:
                cut = tokens.shape[1] - window
                caches = [(k[:, :, cut:], v[:, :, cut:]) for k, v in caches]
                tokens, valid = tokens[:, cut:], valid[:, cut:]
            self.caches, self.tokens, self.valid = caches, tokens, valid
        self.prev_fused = e["fused_candidates"][:, 0]
        self.prev_times = batch["timesteps"][:, 0]
        state = out[:, 2:3]
        return p.action_logits(state[:, 0], p.scored_candidates(state, e)[:, 0], batch["cand_mask"][:, 0])
