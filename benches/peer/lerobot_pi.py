#!/usr/bin/env python3
"""LeRobot 0.6.1's own timing of a PI0 / PI0.5 checkpoint directory, the peer of our
`cargo bench --bench checkpoint` (benches/checkpoint.rs) on the same directory.

    python benches/peer/lerobot_pi.py --model DIR [--threads 2] [--runs 3]

Needs a venv with `lerobot[pi]==0.6.1` (see tests/fixtures/lerobot/README.md). Checkpoints
of the real shapes (`make-tiny --preset full`, `paligemma_variant: gemma_2b`) load with
LeRobot as they are; for the other presets (`bench`, `dummy`) LeRobot's hard-coded sizes
(the Gemma variants, the So400m vision tower, the 257,152-token vocabulary) are set from the
checkpoint's own tensor shapes and vla_attc.json, as the server reads them, and the weights
load strictly, so LeRobot runs the same f32 network as ours. Inputs as the server's bench:
every declared camera at its declared size, a zero state, 48 prompt tokens; the steps are
the checkpoint's `num_inference_steps`.

Prints one JSON line in benches/peer/run.sh's format: milliseconds per run of `prefill`
(embed_prefix + the VLM filling the cache), `never` (`predict_action_chunk` on one
observation, which is `sample_actions`), `rows_16` (16 identical rows in one
`predict_action_chunk`: LeRobot's way to draw 16 candidates) and torch's 1024^3 matmul.
"""

from __future__ import annotations

import importlib
import itertools
import json
from pathlib import Path

import torch

import peer  # same directory


P = "model.paligemma_with_expert."


def shapes(model: Path) -> dict[str, list[int]]:
    from safetensors import safe_open

    with safe_open(str(model / "model.safetensors"), "pt") as f:
        return {k: list(f.get_slice(k).get_shape()) for k in f.keys()}


def gemma(M, s: dict, prefix: str, heads: dict):
    """A LeRobot GemmaConfig from the tensors under `prefix` (…model.layers.N…)."""
    depth = len({k[len(prefix + "layers."):].split(".")[0] for k in s if k.startswith(prefix + "layers.")})
    l0 = prefix + "layers.0."
    width = s[l0 + "self_attn.q_proj.weight"][1]
    kv = heads.get("num_kv_heads", 1)
    head_dim = s[l0 + "self_attn.k_proj.weight"][0] // kv
    return M.GemmaConfig(width=width, depth=depth, mlp_dim=s[l0 + "mlp.gate_proj.weight"][0],
                         num_heads=s[l0 + "self_attn.q_proj.weight"][0] // head_dim, num_kv_heads=kv,
                         head_dim=head_dim)


def install_sizes(model: Path, raw: dict):
    """Teaches LeRobot the checkpoint's sizes; returns (Config, Policy) classes."""
    if raw["type"] == "pi0":
        from lerobot.policies.pi0 import PI0Config as Cfg, PI0Policy as Policy
        from lerobot.policies.pi0 import modeling_pi0 as M
    else:
        from lerobot.policies.pi05 import PI05Config as Cfg, PI05Policy as Policy
        from lerobot.policies.pi05 import modeling_pi05 as M
    known = {"gemma_2b", "gemma_300m"}
    if raw["paligemma_variant"] in known and raw["action_expert_variant"] in known:
        return Cfg, Policy
    s = shapes(model)
    side = json.loads((model / "vla_attc.json").read_text()) if (model / "vla_attc.json").exists() else {}
    # LeRobot asks for the VLM's variant, then the expert's (both may be named "bench").
    sizes = [gemma(M, s, P + "paligemma.model.language_model.", side.get("vlm", {})),
             gemma(M, s, P + "gemma_expert.model.", side.get("expert", {}))]
    in_turn = itertools.cycle(sizes)
    M.get_gemma_config = lambda variant: next(in_turn)
    orig_post_init = Cfg.__post_init__

    def post_init(self):  # the stock validator only knows gemma_2b / gemma_300m
        pv, av = self.paligemma_variant, self.action_expert_variant
        self.paligemma_variant = pv if pv in known else "gemma_2b"
        self.action_expert_variant = av if av in known else "gemma_300m"
        orig_post_init(self)
        self.paligemma_variant, self.action_expert_variant = pv, av

    Cfg.__post_init__ = post_init
    vis = P + "paligemma.model.vision_tower.vision_model."
    vision = dict(
        hidden_size=s[vis + "embeddings.patch_embedding.weight"][0],
        intermediate_size=s[vis + "encoder.layers.0.mlp.fc1.weight"][0],
        num_hidden_layers=len({k.split("encoder.layers.")[1].split(".")[0] for k in s if "encoder.layers." in k and k.startswith(vis)}),
        num_attention_heads=side.get("vision", {}).get("num_attention_heads", 16),
    )
    vocab = s[P + "paligemma.model.language_model.embed_tokens.weight"][0]
    expert_vocab = s.get(P + "gemma_expert.lm_head.weight", [vocab])[0]
    orig_paligemma, orig_expert = M.PaliGemmaForConditionalGenerationWithPiGemma, M.PiGemmaForCausalLM

    def paligemma(config):
        for k, v in vision.items():
            setattr(config.vision_config, k, v)
        config.vision_config.projection_dim = config.text_config.hidden_size
        config.text_config.vocab_size = vocab
        return orig_paligemma(config=config)

    def expert(config):
        config.vocab_size = expert_vocab
        return orig_expert(config=config)

    M.PaliGemmaForConditionalGenerationWithPiGemma, M.PiGemmaForCausalLM = paligemma, expert
    return Cfg, Policy


def load(model: Path):
    raw = json.loads((model / "config.json").read_text())
    Cfg, Policy = install_sizes(model, raw)
    from lerobot.configs.policies import PreTrainedConfig

    cfg = PreTrainedConfig.from_pretrained(str(model), local_files_only=True)
    cfg.device = "cpu"
    policy = Policy.from_pretrained(str(model), config=cfg, local_files_only=True, strict=True)
    # LeRobot only warns when the weights do not fit its network: check that every tensor
    # of the file is in the network with its shape, and nothing else.
    own = {k: list(v.shape) for k, v in policy.state_dict().items()}
    file = shapes(model)
    if own != file:
        diff = sorted(k for k in set(own) | set(file) if own.get(k) != file.get(k))
        raise SystemExit(f"LeRobot's network does not match {model}: {diff[:8]} ...")
    return policy.eval(), raw


def prefill(policy, b):
    """What `sample_actions` does before its Euler steps."""
    from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

    m = policy.model
    M = importlib.import_module(type(m).__module__)
    images, img_masks = policy._preprocess_images(b)  # noqa: SLF001
    embs, pad, att = m.embed_prefix(images, img_masks, b[OBS_LANGUAGE_TOKENS], b[OBS_LANGUAGE_ATTENTION_MASK])
    mask = M.prepare_attention_masks_4d(M.make_att_2d_masks(pad, att))
    m.paligemma_with_expert.paligemma.model.language_model.config._attn_implementation = "eager"  # noqa: SLF001
    return m.paligemma_with_expert.forward(attention_mask=mask, position_ids=torch.cumsum(pad, 1) - 1,
                                           past_key_values=None, inputs_embeds=[embs, None], use_cache=True)


if __name__ == "__main__":
    peer.main(__doc__, load, prefill)
