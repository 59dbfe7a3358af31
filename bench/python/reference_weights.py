"""Random weights under the Rust model's tensor names and shapes (HF GPT-2 Conv1D layout),
and random inputs, for the PyTorch references of the benchmarks."""

import torch


def random_weights(config):
    """A dict of tensors for `VlnGptPolicy.from_weights(config, ...)`."""
    h, layers = config["n_embd"], config["n_layer"]
    vin = config["view_dim"] + 4 * config["angle_repeat"]
    w = {}

    def linear(name, n_in, n_out):
        w[name + ".weight"] = torch.randn(n_out, n_in) * (1.0 / n_in) ** 0.5
        w[name + ".bias"] = torch.zeros(n_out)

    def norm(name, n):
        w[name + ".weight"] = torch.ones(n)
        w[name + ".bias"] = torch.zeros(n)

    if config["text_dim"] != config["view_dim"]:
        linear("text_proj", config["text_dim"], config["view_dim"])
    if config.get("observation_embedding", "feature") == "feature_angle":
        linear("obs_embed", vin, config["view_dim"])
    linear("view_pool", vin, 1)
    linear("embed_state", 2 * vin, h)
    linear("embed_action", vin, h)
    linear("embed_return", 1, h)
    w["embed_timestep.weight"] = torch.randn(config["max_timestep"], h)
    norm("embed_ln", h)
    w["stop_feature"] = torch.randn(vin) * 0.02
    linear("cand_proj", vin, h)
    linear("sap_head.fc1", h, h)
    norm("sap_head.ln", h)
    linear("sap_head.fc2", h, 1)
    for i in range(layers):
        p = f"transformer.h.{i}"
        norm(p + ".ln_1", h)
        norm(p + ".ln_2", h)
        for name, n_in, n_out in [
            ("attn.c_attn", h, 3 * h),
            ("attn.c_proj", h, h),
            ("mlp.c_fc", h, 4 * h),
            ("mlp.c_proj", 4 * h, h),
        ]:
            w[f"{p}.{name}.weight"] = torch.randn(n_in, n_out) * 0.02
            w[f"{p}.{name}.bias"] = torch.zeros(n_out)
    norm("transformer.ln_f", h)
    return w


def random_batch(config, b, t, cands):
    """Random model inputs `[B, T, ...]` with every step and candidate valid."""
    a = 4 * config["angle_repeat"]
    return {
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
