"""Checkpoints: the released UD-VLA layout (HF Trainer output: ``config.json`` with Emu3MoE fields +
safetensors shards/index, spec 7.1) mapped onto ``Emu3ForCausalLM``, and our own bundle format
(``udvla.json`` + ``model.safetensors`` + ``fast/`` + optional ``vq.safetensors``)."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import torch

from vla_bench.adapters.udvla.backbone import Backbone, build_lm, text_config
from vla_bench.adapters.udvla.layout import CODE_OFFSET, TokenLayout
from vla_bench.fileio import file_size as _size
from vla_bench.fileio import read_json
from vla_bench.types import VlaBenchError

# config.json token-id field -> layout attribute (spec 7.1 "token ids").
_ID_FIELDS = {"pad_token_id": "PAD", "bos_token_id": "BOS", "eos_token_id": "EOS", "img_token_id": "IMG",
              "boi_token_id": "BOI", "eoi_token_id": "EOI", "eol_token_id": "EOL", "eof_token_id": "EOF",
              "boa_token_id": "BOA"}
_SHAPE_FIELDS = ("hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads",
                 "num_key_value_heads", "max_position_embeddings", "rms_norm_eps")


def read_safetensors(path: Path, what: str = "weights file") -> dict[str, torch.Tensor]:
    """A safetensors file's tensors; a VlaBenchError naming the file when it is missing, truncated or not one."""
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise VlaBenchError(f"{what} {path} is missing")
    try:
        return load_file(str(path))
    except Exception as exc:  # safetensors' SafetensorError, OSError, a bad header
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise VlaBenchError(f"{what} {path} is damaged: not a complete safetensors file ({first}; {_size(path)}: "
                            "truncated or overwritten?). Copy the checkpoint again.") from None


def _field(meta: dict, key: str, path: Path, kind: type = dict):
    if not isinstance(meta.get(key), kind):
        raise VlaBenchError(f"checkpoint file {path} is damaged: field {key!r} is missing or not a {kind.__name__}")
    return meta[key]


def _load_state_dict(folder: Path) -> dict[str, torch.Tensor]:
    index = folder / "model.safetensors.index.json"
    if index.exists():
        weight_map = _field(read_json(index), "weight_map", index)
        files = sorted(set(map(str, weight_map.values())))
    elif (folder / "model.safetensors").exists():
        files = ["model.safetensors"]
    else:
        raise VlaBenchError(f"{folder} has neither model.safetensors nor model.safetensors.index.json")
    state: dict[str, torch.Tensor] = {}
    for f in files:
        if not (folder / f).exists():
            raise VlaBenchError(f"checkpoint shard {folder / f} is missing")
        state.update(read_safetensors(folder / f, "checkpoint shard"))
    return state


def layout_from_released_config(cfg: dict, action_len: int = 70, fast_vocab: int = 1024,
                                views=None) -> TokenLayout:
    """Base S from pad_token_id, codebook from bov/eov; every recorded special id must match the offsets."""
    try:
        base = int(cfg["pad_token_id"])
    except KeyError as exc:
        raise VlaBenchError("released config.json has no pad_token_id") from exc
    codebook = int(cfg.get("eov_token_id", base + CODE_OFFSET + 32767)) - base - CODE_OFFSET + 1
    kw = {"base": base, "codebook": codebook, "action_len": action_len, "fast_vocab": fast_vocab}
    if views is not None:
        kw["views"] = tuple(tuple(v) for v in views)
    layout = TokenLayout(**kw)
    for fld, name in _ID_FIELDS.items():
        if fld in cfg and cfg[fld] is not None and int(cfg[fld]) != getattr(layout, name):
            raise VlaBenchError(f"config.json {fld}={cfg[fld]} does not match the UD-VLA layout ({getattr(layout, name)})")
    if "bov_token_id" in cfg and int(cfg["bov_token_id"]) != layout.code_start:
        raise VlaBenchError(f"config.json bov_token_id={cfg['bov_token_id']} != {layout.code_start}")
    if int(cfg.get("vocab_size", layout.vocab_size)) != layout.vocab_size:
        raise VlaBenchError(f"config.json vocab_size={cfg['vocab_size']} != layout vocab {layout.vocab_size}")
    return layout


def load_released(folder, action_len: int = 70, fast_vocab: int = 1024, views=None, device: str = "cpu",
                  dtype: torch.dtype = torch.float32, attn_implementation: str = "sdpa") -> tuple[Backbone, dict]:
    """A released UD-VLA checkpoint directory -> (Backbone, its config dict). Weights load strictly."""
    folder = Path(folder)
    if not (folder / "config.json").exists():
        raise VlaBenchError(f"{folder} is not a checkpoint directory (no config.json)")
    cfg = read_json(folder / "config.json")
    if cfg.get("action_experts"):
        raise VlaBenchError("checkpoint has action_experts=true (a flow-matching head); only the "
                            "released action_experts=false layout is supported")
    layout = layout_from_released_config(cfg, action_len, fast_vocab, views)
    shape = {k: cfg[k] for k in _SHAPE_FIELDS if k in cfg}
    if cfg.get("rope_scaling"):
        raise VlaBenchError(f"rope_scaling={cfg['rope_scaling']} is not supported (the released configs have none)")
    tcfg = text_config(layout, rope_theta=float(cfg.get("rope_theta", 1e6)), **shape)
    lm = build_lm(tcfg, attn_implementation=attn_implementation, empty=True)
    state = _load_state_dict(folder)
    try:
        lm.load_state_dict(state, strict=True, assign=True)
    except RuntimeError as exc:
        raise VlaBenchError(f"checkpoint weights in {folder} do not match the Emu3 backbone of its config.json: "
                            f"{str(exc).splitlines()[0]}") from None
    lm.model.rotary_emb = type(lm.model.rotary_emb)(config=tcfg)  # non-persistent RoPE buffers were on 'meta'
    lm = lm.to(device=device, dtype=dtype).eval()
    return Backbone(lm, layout), cfg


def _load_into(module, state: dict, path: Path, meta_path: Path) -> None:
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise VlaBenchError(f"weights file {path} does not match the model {meta_path} describes: "
                            f"{str(exc).splitlines()[0]} (files of two different checkpoints?)") from None


def write_released(folder, backbone: Backbone, shards: int = 1, extra: dict | None = None) -> Path:
    """Write a checkpoint in the released layout (used by tests: the real 8B weights cannot be fetched)."""
    from safetensors.torch import save_file

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    lay, c = backbone.layout, backbone.lm.config
    cfg = {"architectures": ["Emu3MoE"], "model_type": "Emu3", "vocab_size": lay.vocab_size,
           **{k: getattr(c, k) for k in _SHAPE_FIELDS}, "hidden_act": "silu",
           "rope_theta": float(c.rope_parameters["rope_theta"]), "rope_scaling": None,
           "attention_dropout": 0.1, "tie_word_embeddings": False, "image_area": 262144, "qkv_bias": False,
           **{f: getattr(lay, n) for f, n in _ID_FIELDS.items()},
           "bov_token_id": lay.code_start, "eov_token_id": lay.vocab_size - 1,
           "action_experts": False, "vision_loss_weight": 0.5, "use_blockwise_attn_mask": True,
           "use_bidirectional_attn_mask": False, "action_config": {}, **(extra or {})}
    (folder / "config.json").write_text(json.dumps(cfg, indent=2))
    state = {k: v.detach().contiguous().cpu() for k, v in backbone.lm.state_dict().items()}
    keys = sorted(state)
    if shards <= 1:
        save_file(state, str(folder / "model.safetensors"), metadata={"format": "pt"})
        return folder
    weight_map = {}
    for i in range(shards):
        name = f"model-{i + 1:05d}-of-{shards:05d}.safetensors"
        part = {k: state[k] for k in keys[i::shards]}
        save_file(part, str(folder / name), metadata={"format": "pt"})
        weight_map.update({k: name for k in part})
    (folder / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))
    return folder


@dataclass
class Bundle:
    """Everything our own format stores besides the weights."""

    layout: TokenLayout
    model: dict
    policy: dict = field(default_factory=dict)
    normalizer: dict | None = None


def save_bundle(folder, backbone: Backbone, policy: dict, normalizer=None, fast=None, vq=None) -> Path:
    from safetensors.torch import save_file

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    c = backbone.lm.config
    model = {k: getattr(c, k) for k in _SHAPE_FIELDS}
    model["rope_theta"] = float(c.rope_parameters["rope_theta"])
    meta = {"format": "vla-bench-udvla/1", "layout": backbone.layout.to_dict(), "model": model,
            "policy": policy, "normalizer": normalizer.to_dict() if normalizer is not None else None,
            "vq": None}
    state = {k: v.detach().contiguous().cpu() for k, v in backbone.lm.state_dict().items()}
    save_file(state, str(folder / "model.safetensors"), metadata={"format": "pt"})
    if fast is not None:
        fast.save(folder / "fast")
    if vq is not None:
        meta["vq"] = {"kind": "tiny", "codebook_size": vq.codebook_size,
                      "channels": vq.enc[0].out_channels, "embed_dim": vq.codebook.embedding_dim}
        save_file({k: v.contiguous() for k, v in vq.state_dict().items()}, str(folder / "vq.safetensors"))
    (folder / "udvla.json").write_text(json.dumps(meta, indent=2))
    return folder


def load_bundle(folder, device: str = "cpu"):
    """-> (Backbone, meta dict, FastTokenizer | None, TinyVQ | None)."""
    from vla_bench.adapters.udvla.fast import FastTokenizer
    from vla_bench.adapters.udvla.vq import TinyVQ

    folder = Path(folder)
    mpath = folder / "udvla.json"
    meta = read_json(mpath)
    try:
        layout = TokenLayout.from_dict(_field(meta, "layout", mpath))
        m = dict(_field(meta, "model", mpath))
        tcfg = text_config(layout, rope_theta=m.pop("rope_theta"), **m)
    except (KeyError, TypeError, ValueError) as exc:
        raise VlaBenchError(f"checkpoint file {mpath} is damaged: its layout or model fields are not a UD-VLA "
                            f"model ({type(exc).__name__}: {exc})") from None
    lm = build_lm(tcfg, seed=None, device=device)
    _load_into(lm, read_safetensors(folder / "model.safetensors"), folder / "model.safetensors", mpath)
    fast = FastTokenizer.load(folder / "fast") if (folder / "fast").exists() else None
    vq = None
    if meta.get("vq"):
        v = _field(meta, "vq", mpath)
        try:
            vq = TinyVQ(v["codebook_size"], v["channels"], v["embed_dim"])
        except (KeyError, TypeError, ValueError) as exc:
            raise VlaBenchError(f"checkpoint file {mpath} is damaged: field 'vq' ({type(exc).__name__}: {exc})") from None
        _load_into(vq, read_safetensors(folder / "vq.safetensors", "image tokenizer weights"),
                   folder / "vq.safetensors", mpath)
        vq.eval()
    return Backbone(lm.eval(), layout), meta, fast, vq
