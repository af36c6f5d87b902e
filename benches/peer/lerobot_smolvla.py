#!/usr/bin/env python3
"""LeRobot 0.6.1's own timing of a SmolVLA checkpoint directory, the peer of our
`cargo bench --bench checkpoint` (benches/checkpoint.rs) on the same directory.

    python benches/peer/lerobot_smolvla.py --model DIR [--threads 2] [--runs 3]

Needs a venv with `lerobot[smolvla]==0.6.1` (see tests/fixtures/lerobot/README.md). Offline:
real checkpoints name their VLM (`vlm_model_name`) and LeRobot downloads its config and
processor; here the VLM config is built from the checkpoint's own tensor shapes (plus
vla_attc.json or the known SmolVLM2-500M values, as the server does) and the processor is a
stand-in holding the two token ids LeRobot reads from it (its tokenizer's). `load_vlm_weights` is turned off so
LeRobot builds the VLM in f32 and loads every weight from the checkpoint (strict): the same
f32 network as ours. Inputs as the server's bench: every declared camera at its declared
size, a zero state, 48 prompt tokens; the steps are the checkpoint's `num_steps`.

Prints one JSON line: milliseconds per run of `prefill` (embed_prefix + the VLM filling the
cache), `never` (`predict_action_chunk` on one observation), `rows_16` (16 identical rows in
one `predict_action_chunk`: LeRobot's way to draw 16 candidates) and torch's 1024^3 matmul.
"""

from __future__ import annotations

import json
import types
from pathlib import Path

import torch

import peer  # same directory

KNOWN = {  # as src/model/smolvla.rs::known_backbone
    "HuggingFaceTB/SmolVLM2-500M-Video-Instruct": dict(vision_heads=12, text_heads=15, text_kv_heads=5,
                                                     head_dim=64, rms_norm_eps=1e-5, vision_eps=1e-6),
}
P = "model.vlm_with_expert.vlm.model."


def vlm_config(model: Path, cfg: dict):
    from safetensors import safe_open
    from transformers import SmolVLMConfig

    with safe_open(str(model / "model.safetensors"), "pt") as f:
        shape = lambda k: list(f.get_slice(k).get_shape())  # noqa: E731
        keys = list(f.keys())
        patch = shape(P + "vision_model.embeddings.patch_embedding.weight")
        n_pos, v_w = shape(P + "vision_model.embeddings.position_embedding.weight")
        v_mlp = shape(P + "vision_model.encoder.layers.0.mlp.fc1.weight")[0]
        t_w = shape(P + "text_model.embed_tokens.weight")[1]
        vocab = shape(P + "text_model.embed_tokens.weight")[0]
        t_mlp = shape(P + "text_model.layers.0.mlp.gate_proj.weight")[0]
        conn_in = shape(P + "connector.modality_projection.proj.weight")[1]
    count = lambda pre: len({k[len(pre):].split(".")[0] for k in keys if k.startswith(pre)})  # noqa: E731
    side = {}
    if (model / "vla_attc.json").exists():
        side = json.loads((model / "vla_attc.json").read_text())
    known = KNOWN.get(cfg.get("vlm_model_name"), {})
    vh = side.get("vision", {}).get("num_attention_heads", known.get("vision_heads"))
    th = side.get("vlm", {}).get("num_heads", known.get("text_heads"))
    kv = side.get("vlm", {}).get("num_kv_heads", known.get("text_kv_heads"))
    hd = side.get("vlm", {}).get("head_dim", known.get("head_dim", t_w // th))
    eps = side.get("vlm", {}).get("rms_norm_eps", known.get("rms_norm_eps"))
    grid = int(round(n_pos**0.5))
    vision = dict(hidden_size=v_w, intermediate_size=v_mlp, num_hidden_layers=count(P + "vision_model.encoder.layers."),
                  num_attention_heads=vh, image_size=grid * patch[2], patch_size=patch[2],
                  layer_norm_eps=side.get("vision", {}).get("layer_norm_eps", known.get("vision_eps", 1e-6)))
    text = dict(model_type="llama", hidden_size=t_w, intermediate_size=t_mlp,
                num_hidden_layers=count(P + "text_model.layers."), num_attention_heads=th, num_key_value_heads=kv,
                head_dim=hd, rms_norm_eps=eps, vocab_size=vocab, tie_word_embeddings=False)
    return SmolVLMConfig(vision_config=vision, text_config=text, scale_factor=int(round((conn_in / v_w) ** 0.5)),
                         tie_word_embeddings=False)


def load(model: Path):
    import lerobot.policies.smolvla.smolvlm_with_expert as swe
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    raw = json.loads((model / "config.json").read_text())
    vcfg = vlm_config(model, raw)
    swe.AutoConfig = types.SimpleNamespace(from_pretrained=lambda *a, **k: vcfg)
    # LeRobot reads only these two ids from the processor's tokenizer (the image special tokens).
    ids = types.SimpleNamespace(fake_image_token_id=3, global_image_token_id=5)
    swe.AutoProcessor = types.SimpleNamespace(from_pretrained=lambda *a, **k: types.SimpleNamespace(tokenizer=ids))
    cfg = PreTrainedConfig.from_pretrained(str(model))
    cfg.load_vlm_weights = False
    cfg.device = "cpu"
    policy = SmolVLAPolicy.from_pretrained(str(model), config=cfg, strict=True)
    return policy.eval(), raw


def prefill(policy, b):
    from lerobot.policies.smolvla.modeling_smolvla import make_att_2d_masks
    from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

    images, img_masks = policy.prepare_images(b)
    state = policy.prepare_state(b)
    m = policy.model
    embs, pad, att = m.embed_prefix(images, img_masks, b[OBS_LANGUAGE_TOKENS], b[OBS_LANGUAGE_ATTENTION_MASK],
                                    state=state)
    return m.vlm_with_expert.forward(attention_mask=make_att_2d_masks(pad, att), position_ids=torch.cumsum(pad, 1) - 1,
                                     past_key_values=None, inputs_embeds=[embs, None], use_cache=True)


if __name__ == "__main__":
    peer.main(__doc__, load, prefill)
