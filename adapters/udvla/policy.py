"""``UDVLAPolicy``: observation -> tokens -> JD3P (or AR / Jacobi / ID) -> FAST decode -> unnormalise ->
the suite's action chunk (k, dim), gripper mapped to +-1. The last generated future image is kept
(``future_images()``) for videos.

Without a checkpoint a tiny random model is built (seeded): real Emu3 code, tiny sizes, the FAST+
tokenizer when the ``fast-plus`` asset resolves. It produces well-formed, meaningless chunks.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from vla_bench.policy import BasePolicy
from vla_bench.types import ActionSpec, EpisodeSpec, Observation, VlaBenchError

# Per-suite camera keys (in layout view order), image transforms and normaliser preset (spec 1.3, 6.4).
SUITE_DEFAULTS = {
    "calvin": {"image_keys": ("rgb_static", "rgb_gripper"), "rotate180": False, "normalizer": "calvin"},
    "libero": {"image_keys": ("agentview", "wrist"), "rotate180": True, "normalizer": "libero"},
    "simpler": {"image_keys": ("3rd_view_camera",), "rotate180": False, "normalizer": "bridge"},
}
DECODERS = ("jd3p", "ar", "jacobi", "id")


def _suite_key(name: str | None) -> str:
    name = (name or "calvin").lower()
    for key in SUITE_DEFAULTS:
        if name.startswith(key):
            return key
    return "calvin"


class UDVLAPolicy(BasePolicy):
    name = "udvla"

    def __init__(self, checkpoint: str | None = None, decoder: str = "jd3p", steps: int | None = None,
                 seed: int = 42, device: str = "cpu", variant: str | None = None, mask: str | None = None,
                 kv_cache: bool | None = None, temperature: float = 1.0, suite: str | None = None,
                 image_keys: list[str] | None = None, fast_tokenizer: str | None = None,
                 normalizer: str | None = None, vq: str | None = None, chunk: int = 10,
                 action_len: int | None = None) -> None:
        if decoder not in DECODERS:
            raise VlaBenchError(f"udvla: unknown decoder {decoder!r}; choose one of {', '.join(DECODERS)}")
        self._options = {k: v for k, v in locals().items() if k not in ("self", "__class__")}
        self.decoder, self.seed, self.device, self.temperature = decoder, int(seed), device, float(temperature)
        self.chunk, self.suite_key = int(chunk), _suite_key(suite)
        self.image_keys = tuple(image_keys) if image_keys else None
        self.normalizer = None
        self.action_spec: ActionSpec | None = None
        self.last_window = None
        self.last_info: dict[str, Any] = {}
        self._normalizer_opt = normalizer
        from vla_bench.adapters.udvla.layout import ByteTextTokenizer

        self.text_tokenizer = ByteTextTokenizer()
        self.kind = "tiny" if checkpoint is None else None
        if checkpoint is None:
            self._build_tiny(len(SUITE_DEFAULTS[self.suite_key]["image_keys"]), action_len)
        else:
            self._load(Path(checkpoint), fast_tokenizer, vq, action_len)
        released = self.kind == "released"
        self.variant = variant or ("released" if released else "paper")
        self.mask_rule = mask or ("released" if released else "token_level")
        # Prefix caching is exact only when the prefix never attends to the gen window (spec 4.8).
        self.kv_cache = (self.mask_rule != "released") if kv_cache is None else bool(kv_cache)
        self.steps = int(steps or (72 if self.kind != "tiny" else 12))
        if normalizer is not None:
            self._set_normalizer(normalizer)

    # ---- construction
    def _build_tiny(self, n_views: int, action_len: int | None) -> None:
        from vla_bench.adapters.udvla.backbone import Backbone, build_lm, tiny_config
        from vla_bench.adapters.udvla.fast import FastTokenizer, load_fast_plus, smooth_chunks
        from vla_bench.adapters.udvla.layout import tiny_layout
        from vla_bench.adapters.udvla.vq import TinyVQ

        try:
            self.fast, self.fast_source = load_fast_plus(), "fast-plus"
        except VlaBenchError:  # no asset folder: a small tokenizer fitted on seeded smooth chunks
            self.fast = FastTokenizer.fit(smooth_chunks(500, self.chunk, 7, seed=self.seed, gripper_index=6),
                                          scale=10, vocab_size=256)
            self.fast_source = "fitted-smooth-256"
        lay = tiny_layout(fast_vocab=self.fast.vocab_size, gripper=(2, 2) if n_views > 1 else None,
                          action_len=action_len or 70)
        self.backbone = Backbone(build_lm(tiny_config(lay), seed=self.seed, device=self.device), lay)
        torch.manual_seed(self.seed)
        self.vq = TinyVQ(codebook_size=lay.codebook).to(self.device).eval()
        self.kind = "tiny"

    def _load(self, folder: Path, fast_tokenizer: str | None, vq: str | None, action_len: int | None) -> None:
        from vla_bench.adapters.udvla.checkpoint import load_bundle, load_released
        from vla_bench.adapters.udvla.fast import FastTokenizer, load_fast_plus

        if not folder.is_dir():
            raise VlaBenchError(f"udvla checkpoint {folder} is not a directory")
        if (folder / "udvla.json").exists():
            self.backbone, meta, self.fast, self.vq = load_bundle(folder, self.device)
            self.kind, self.fast_source = "bundle", str(folder / "fast")
            if meta.get("normalizer"):
                from vla_bench.adapters.udvla.normalize import ActionNormalizer

                self.normalizer = ActionNormalizer.from_dict(meta["normalizer"])
            self.chunk = int(meta.get("policy", {}).get("chunk", self.chunk))
        else:
            if fast_tokenizer is None:
                raise VlaBenchError("udvla: a released checkpoint carries no FAST tokenizer; pass "
                                    "fast_tokenizer=<folder with processor_config.json + tokenizer.json> "
                                    "(e.g. UD-VLA's fast_calvin_abcd_a10_s50) or fast_tokenizer=fast-plus")
            self.fast = load_fast_plus() if fast_tokenizer == "fast-plus" else FastTokenizer.load(fast_tokenizer)
            self.fast_source = fast_tokenizer
            views = None if self.suite_key != "simpler" else (("static", 25, 25),)
            self.backbone, _ = load_released(folder, action_len=action_len or (72 if views else 70),
                                             fast_vocab=self.fast.vocab_size, views=views, device=self.device)
            self.kind, self.vq = "released", None
        if self.vq is None:
            if vq is None:
                raise VlaBenchError("udvla: this checkpoint has no image tokenizer; pass vq=<local folder of an "
                                    "HF-format Emu3VQVAE (BAAI/Emu3-VisionTokenizer converted)>")
            from transformers import Emu3VQVAE

            from vla_bench.adapters.udvla.vq import Emu3ImageTokenizer

            self.vq = Emu3ImageTokenizer(Emu3VQVAE.from_pretrained(vq).to(self.device))

    def _set_normalizer(self, spec) -> None:
        from vla_bench.adapters.udvla.normalize import ActionNormalizer

        if isinstance(spec, str) and Path(spec).suffix == ".json":
            self.normalizer = ActionNormalizer.load(spec)
        else:
            self.normalizer = ActionNormalizer.preset(spec)

    @property
    def layout(self):
        return self.backbone.layout

    # ---- policy API
    def reset(self, episode: EpisodeSpec, action_spec: ActionSpec) -> None:
        super().reset(episode, action_spec)
        key = _suite_key(getattr(episode, "suite", None))
        n_views = len(self.layout.views)
        want = len(self.image_keys or SUITE_DEFAULTS[key]["image_keys"])
        if want != n_views:
            if self.kind != "tiny":
                raise VlaBenchError(f"udvla: suite {key!r} gives {want} camera(s) but the checkpoint layout "
                                    f"has {n_views} views; pass image_keys with {n_views} names")
            self._build_tiny(want, None)
        self.suite_key = key
        if self.normalizer is None or (self._normalizer_opt is None and self.kind != "bundle"):
            self._set_normalizer(self._normalizer_opt or SUITE_DEFAULTS[key]["normalizer"])
        if action_spec.dim != self.normalizer.dim:
            raise VlaBenchError(f"udvla: the suite's actions have {action_spec.dim} dimensions, the action "
                                f"normaliser has {self.normalizer.dim}")

    def _images(self, obs: Observation) -> list[np.ndarray]:
        keys = self.image_keys or SUITE_DEFAULTS[self.suite_key]["image_keys"]
        missing = [k for k in keys if k not in obs.images]
        if missing:
            raise VlaBenchError(f"udvla: observation has no camera {missing[0]!r} (it has "
                                f"{', '.join(sorted(obs.images)) or 'none'}); set image_keys")
        imgs = [np.asarray(obs.images[k]) for k in keys]
        if SUITE_DEFAULTS[self.suite_key]["rotate180"]:
            imgs = [im[::-1, ::-1] for im in imgs]
        return imgs

    @torch.no_grad()
    def encode_observation(self, obs: Observation) -> torch.Tensor:
        """The prefix ids: [BOS, instruction][current views]."""
        from vla_bench.adapters.udvla.vq import preprocess

        lay = self.layout
        codes = []
        for img, (_, h, w) in zip(self._images(obs), lay.views):
            x = preprocess(img, h, w, self.vq.factor)[None].to(self.device)
            codes.append(self.vq.encode(x)[0].reshape(-1).tolist())
        text = self.text_tokenizer.encode(obs.instruction or "", max_len=lay.text_len)
        return torch.tensor(lay.prefix(text, codes))

    @torch.no_grad()
    def generate(self, prefix: torch.Tensor):
        from vla_bench.adapters.udvla.context import PrefixContext
        from vla_bench.adapters.udvla.decoders import ar_decode, id_decode, jacobi_decode
        from vla_bench.adapters.udvla.jd3p import jd3p_decode

        lay = self.layout
        window = torch.tensor(lay.masked_frame() + lay.masked_action_window())
        if self.decoder in ("ar", "jacobi"):
            ctx = PrefixContext(self.backbone, prefix, "causal", use_cache=True)
            return ar_decode(ctx, window) if self.decoder == "ar" else jacobi_decode(ctx, window, seed=self.seed)
        ctx = PrefixContext(self.backbone, prefix, self.mask_rule, use_cache=self.kv_cache,
                            extra_action_id=self.variant == "released")
        if self.decoder == "id":
            return id_decode(ctx, window, image_steps=self.steps, action_steps=max(1, self.steps // 2),
                             seed=self.seed, temperature=self.temperature, variant=self.variant)
        return jd3p_decode(ctx, window, steps=self.steps, seed=self.seed, temperature=self.temperature,
                           variant=self.variant)

    def act(self, obs: Observation) -> np.ndarray:
        if self.action_spec is None:
            raise VlaBenchError("udvla: call reset(episode, action_spec) before act()")
        lay = self.layout
        res = self.generate(self.encode_observation(obs))
        self.last_window = res.window
        tokens = lay.fast_from_action_window(res.window[lay.image_len:].tolist())
        spec = self.action_spec
        norm = np.clip(self.fast.decode(tokens, self.chunk, spec.dim), -1, 1)
        actions = self.normalizer.unnormalize(norm)
        gi = spec.gripper_index
        if gi is not None:
            mid = 0.5 * (self.normalizer.q01[gi] + self.normalizer.q99[gi])
            actions[:, gi] = np.where(actions[:, gi] > mid, 1.0, -1.0)
        self.last_info = {"fast_tokens": len(tokens), "fast_ok": self.fast.last_decode_ok,
                          "positions": res.positions, "forwards": res.forwards, "seconds": res.seconds}
        return actions.astype(np.float64)

    @torch.no_grad()
    def future_images(self) -> dict[str, np.ndarray]:
        """The future frame generated by the last ``act`` call, decoded by the VQ decoder: {camera: uint8 HWC}."""
        if self.last_window is None:
            return {}
        from vla_bench.adapters.udvla.vq import to_uint8

        lay = self.layout
        keys = self.image_keys or SUITE_DEFAULTS[self.suite_key]["image_keys"]
        out = {}
        for key, codes, (_, h, w) in zip(keys, lay.codes_from_frame(self.last_window.tolist()), lay.views):
            grid = torch.tensor([max(c, 0) for c in codes]).view(1, h, w).to(self.device)
            out[key] = to_uint8(self.vq.decode(grid)[0])
        return out

    def config(self) -> dict[str, Any]:
        return {**self._options, "resolved": {
            "kind": self.kind, "variant": self.variant, "mask": self.mask_rule, "kv_cache": self.kv_cache,
            "steps": self.steps, "fast": self.fast_source, "layout": self.layout.to_dict()}}
