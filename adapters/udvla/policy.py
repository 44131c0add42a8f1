"""``UDVLAPolicy``: observation -> tokens -> JD3P (or AR / Jacobi / ID) -> FAST decode -> unnormalise ->
the suite's action chunk (k, dim). The last generated future image is kept (``future_images()``).

The suite comes from the ``suite`` option (a suite or a preset of ``settings.PRESETS``, e.g. ``libero-96``)
or, when it is not given, from each episode (``EpisodeSpec.suite`` in ``reset``). Its released settings
(steps, ID steps, chunk, action window, header ids, gripper and rotation conversion) are the defaults;
every one can be overridden by an option. ``act_batch`` decodes B observations with one batched forward per
JD3P step (per-sample masks, EOA and generators); it returns what B ``act`` calls return.

Decoding knobs, the same names for every decoder (docs/udvla.md, "Decoding options"): ``temperature`` (0 =
greedy; AR/Jacobi default 0, JD3P/ID 1.0), ``confidence``, ``schedule``, ``after_eoa``, ``noise`` (defaults from
``variant``, ``jd3p.DEFAULTS``). ``decoding()`` records them in ``config()`` and in every call's ``last_info``,
beside the call's ``forwards``, ``committed_per_step``, ``eoa_step`` and ``after_eoa_commits``.

Without a checkpoint a tiny random model is built (seeded): real Emu3 code, tiny sizes, the FAST+
tokenizer when the ``fast-plus`` asset resolves, byte-level instruction tokens. It produces well-formed,
meaningless chunks.
"""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vla_bench.adapters.udvla.settings import PRESETS, SuiteSettings, settings_for
from vla_bench.policy import BasePolicy
from vla_bench.types import ActionSpec, EpisodeSpec, Observation, VlaBenchError

DECODERS = ("jd3p", "ar", "jacobi", "id")
DTYPES = {"float32": torch.float32, "fp32": torch.float32, "float64": torch.float64, "bfloat16": torch.bfloat16,
          "bf16": torch.bfloat16, "float16": torch.float16, "fp16": torch.float16}
TINY_STEPS = 12


def _dtype(name) -> torch.dtype:
    if name is None:
        return torch.float32
    if isinstance(name, torch.dtype):
        return name
    if str(name).lower() not in DTYPES:
        raise VlaBenchError(f"udvla: unknown dtype {name!r}; choose one of {', '.join(DTYPES)}")
    return DTYPES[str(name).lower()]


RANDOM_TINY_LABEL = "udvla-random-tiny"


class UDVLAPolicy(BasePolicy):
    name = "udvla"

    def __init__(self, checkpoint: str | None = None, decoder: str = "jd3p", steps: int | None = None,
                 image_steps: int | None = None, action_steps: int | None = None, seed: int = 42,
                 device: str = "cpu", dtype: str | None = None, variant: str | None = None, mask: str | None = None,
                 kv_cache: bool | None = None, temperature: float | None = None, suite: str | None = None,
                 image_keys: list[str] | None = None, fast_tokenizer: str | None = None,
                 normalizer: str | None = None, vq: str | None = None, tokenizer: str | None = None,
                 chunk: int | None = None, action_len: int | None = None, rotation: str = "maniskill3",
                 on_decode_failure: str = "released", confidence: str | None = None, schedule: str | None = None,
                 after_eoa: str | None = None, noise: float | None = None) -> None:
        if decoder not in DECODERS:
            raise VlaBenchError(f"udvla: unknown decoder {decoder!r}; choose one of {', '.join(DECODERS)}")
        if str(device).startswith("cuda") and not torch.cuda.is_available():
            raise VlaBenchError(f"udvla: device={device!r} but torch sees no CUDA device")
        if on_decode_failure not in ("released", "hold"):
            raise VlaBenchError(f"udvla: on_decode_failure must be 'released' (the zero chunk, unnormalised) or "
                                f"'hold' (no motion, gripper unchanged), got {on_decode_failure!r}")
        # "hold" is a diagnostic: what the model's own decodes achieve, without the fallback chunk's motion
        self.on_decode_failure, self._last_gripper = on_decode_failure, None
        # temperature of the committed token (0 = greedy): AR and Jacobi default to greedy, JD3P and ID to 1.0
        if temperature is None:
            temperature = 0.0 if decoder in ("ar", "jacobi") else 1.0
        if float(temperature) < 0:
            raise VlaBenchError(f"udvla: temperature must be >= 0, got {temperature!r}")
        self.decoder, self.seed, self.device, self.temperature = decoder, int(seed), device, float(temperature)
        self.dtype = _dtype(dtype)
        self._suite_opt = suite
        self.settings: SuiteSettings = settings_for(suite)
        self._steps_opt, self._image_steps_opt, self._action_steps_opt = steps, image_steps, action_steps
        self._chunk_opt, self._action_len_opt, self._tokenizer_opt = chunk, action_len, tokenizer
        self.rotation = rotation
        self.image_keys_opt = tuple(image_keys) if image_keys else None
        self.normalizer = None
        self.action_spec: ActionSpec | None = None
        self.last_window, self.last_windows = None, []
        self.last_info: dict[str, Any] = {}
        self._normalizer_opt = normalizer
        self._bundle_chunk = None
        self._released_cfg: dict | None = None
        self._train_config: dict = {}  # a bundle's TrainConfig (udvla.json -> policy.train_config)
        self.kind = "tiny" if checkpoint is None else None
        self._folder = None if checkpoint is None else Path(checkpoint)
        if checkpoint is None:
            self._build_tiny(len(self.settings.views), action_len)
        else:
            self._load(Path(checkpoint), fast_tokenizer, vq)
        released = self.kind == "released"
        self.variant = variant or ("released" if released else "paper")
        if self.variant not in ("paper", "released"):
            raise VlaBenchError(f"udvla: variant must be 'paper' or 'released', got {self.variant!r}")
        from vla_bench.adapters.udvla.jd3p import resolve_knobs

        try:  # JD3P / ID knobs: each given value, else the variant's default (jd3p.DEFAULTS)
            self.schedule, self.confidence, self.after_eoa = resolve_knobs(self.variant, schedule, confidence,
                                                                           after_eoa)
        except ValueError as exc:
            raise VlaBenchError(f"udvla: {exc}") from None
        if decoder == "id" and after_eoa is None:
            self.after_eoa = "freeze"  # the two-stage decoder's action phase (as before)
        self.noise = 1.0 if noise is None else float(noise)
        # A bundle trained under another rule (vla-bench ablate) decodes under it unless ``mask`` is given.
        trained_rule = self._train_config.get("mask_rule")
        self.mask_rule = mask or trained_rule or ("released" if released else "token_level")
        # Prefix caching is exact only when the prefix never attends to the gen window (spec 4.8).
        self.kv_cache = (self.mask_rule != "released") if kv_cache is None else bool(kv_cache)
        self._apply_settings(self.settings)
        if normalizer is not None:
            self._set_normalizer(normalizer)

    # ---- construction
    def _build_tiny(self, n_views: int, action_len: int | None) -> None:
        from vla_bench.adapters.udvla.backbone import Backbone, build_lm, tiny_config
        from vla_bench.adapters.udvla.fast import FastTokenizer, load_fast_plus, smooth_chunks
        from vla_bench.adapters.udvla.layout import ByteTextTokenizer, tiny_layout
        from vla_bench.adapters.udvla.vq import TinyVQ

        if not hasattr(self, "fast"):
            try:
                self.fast, self.fast_source = load_fast_plus(), "fast-plus"
            except VlaBenchError:  # no asset folder: a small tokenizer fitted on seeded smooth chunks
                self.fast = FastTokenizer.fit(smooth_chunks(500, 10, 7, seed=self.seed, gripper_index=6),
                                              scale=10, vocab_size=256)
                self.fast_source = "fitted-smooth-256"
        lay = tiny_layout(fast_vocab=self.fast.vocab_size, gripper=(2, 2) if n_views > 1 else None,
                          action_len=action_len or 70)
        self.backbone = Backbone(build_lm(tiny_config(lay), seed=self.seed, device=self.device, dtype=self.dtype), lay)
        torch.manual_seed(self.seed)
        self.vq = TinyVQ(codebook_size=lay.codebook).to(self.device).eval()
        self.text_tokenizer, self.tokenizer_source = ByteTextTokenizer(), "bytes"
        self.kind = "tiny"

    def _load(self, folder: Path, fast_tokenizer: str | None, vq: str | None) -> None:
        from vla_bench.adapters.udvla.checkpoint import load_bundle, load_released
        from vla_bench.adapters.udvla.fast import FastTokenizer, load_fast_plus

        if not folder.is_dir():
            raise VlaBenchError(f"udvla checkpoint {folder} is not a directory")
        if not (folder / "udvla.json").exists() and not (folder / "config.json").exists():
            held = sorted(p.name for p in folder.iterdir())[:8]
            raise VlaBenchError(
                f"udvla checkpoint {folder} is not a checkpoint: expected udvla.json + model.safetensors (a bundle "
                "from vla-bench train) or config.json + model.safetensors[.index.json] (a released UD-VLA "
                f"checkpoint); it holds {', '.join(held) if held else 'nothing'}")
        if (folder / "udvla.json").exists():
            self.backbone, meta, self.fast, self.vq = load_bundle(folder, self.device)
            self.backbone.lm.to(dtype=self.dtype)
            self.kind, self.fast_source = "bundle", str(folder / "fast")
            if meta.get("normalizer"):
                from vla_bench.adapters.udvla.normalize import ActionNormalizer

                self.normalizer = ActionNormalizer.from_dict(meta["normalizer"])
            self._bundle_chunk = meta.get("policy", {}).get("chunk")
            self._train_config = dict(meta.get("policy", {}).get("train_config") or {})
        else:
            if fast_tokenizer is None:
                raise VlaBenchError("udvla: a released checkpoint carries no FAST tokenizer; pass "
                                    "fast_tokenizer=<folder with processor_config.json + tokenizer.json> (the "
                                    f"release's {self.settings.fast_tokenizer} for {self.settings.suite}) or "
                                    "fast_tokenizer=fast-plus")
            self.fast = load_fast_plus() if fast_tokenizer == "fast-plus" else FastTokenizer.load(fast_tokenizer)
            self.fast_source = fast_tokenizer
            s = self.settings
            self.backbone, self._released_cfg = load_released(
                folder, action_len=self._action_len_opt or s.action_len, fast_vocab=self.fast.vocab_size,
                views=s.views, device=self.device, dtype=self.dtype)
            self.kind, self.vq = "released", None
        self._set_text_tokenizer(folder)
        if self.vq is None:
            if vq is None:
                raise VlaBenchError("udvla: this checkpoint has no image tokenizer; pass vq=<local folder of "
                                    "BAAI/Emu3-VisionTokenizer (original names, converted on load) or an "
                                    "HF-format Emu3VQVAE>")
            from vla_bench.adapters.udvla.vq import load_vq

            self.vq = load_vq(vq, device=self.device)

    def _set_text_tokenizer(self, folder: Path | None) -> None:
        from vla_bench.adapters.udvla.layout import ByteTextTokenizer
        from vla_bench.adapters.udvla.text import Emu3TextTokenizer, has_emu3_tokenizer

        opt = self._tokenizer_opt
        if opt == "bytes":
            self.text_tokenizer, self.tokenizer_source = ByteTextTokenizer(), "bytes"
            return
        src = Path(opt) if opt else (folder if folder is not None and has_emu3_tokenizer(folder) else None)
        if src is None:
            if self.kind == "released":
                raise VlaBenchError("udvla: the released model reads Emu3's tiktoken BPE and the checkpoint folder "
                                    "has no emu3.tiktoken + emu3_vision_tokens.txt; pass tokenizer=<folder with "
                                    "them> (BAAI/Emu3-Stage1) or tokenizer=bytes (byte tokens, not the released "
                                    "encoding)")
            self.text_tokenizer, self.tokenizer_source = ByteTextTokenizer(), "bytes"
            return
        tok = Emu3TextTokenizer.from_folder(src, special_start=self.layout.base)
        tok.check_layout(self.layout)
        self.text_tokenizer, self.tokenizer_source = tok, f"emu3-tiktoken:{src}"

    def _set_normalizer(self, spec) -> None:
        from vla_bench.adapters.udvla.normalize import ActionNormalizer

        if isinstance(spec, str) and Path(spec).suffix == ".json":
            self.normalizer = ActionNormalizer.load(spec)
        else:
            self.normalizer = ActionNormalizer.preset(spec)

    def _apply_settings(self, s: SuiteSettings) -> None:
        """Make ``s`` the active suite settings: layout (released: views, action window, header ids),
        steps, ID steps and chunk, each unless an option fixed it."""
        from vla_bench.adapters.udvla.backbone import Backbone

        self.settings = s
        if self.kind == "released":
            from vla_bench.adapters.udvla.checkpoint import layout_from_released_config

            lay = layout_from_released_config(self._released_cfg, self._action_len_opt or s.action_len,
                                              self.fast.vocab_size, s.views)
            lay = replace(lay, header_chars=s.header_chars)
            if lay != self.layout:
                self.backbone = Backbone(self.backbone.lm, lay)
        elif self.kind == "tiny" and len(self.layout.views) != len(s.views):
            self._build_tiny(len(s.views), self._action_len_opt)
        tiny = self.kind == "tiny"
        if str(self._steps_opt) == "window":  # T = the generated window's length (one slot per step at most)
            self.steps = self.layout.gen_len
        else:
            try:
                self.steps = int(self._steps_opt or (TINY_STEPS if tiny else s.steps))
            except ValueError:
                raise VlaBenchError(f"udvla: steps must be a whole number or 'window' (the generated window's "
                                    f"length), got {self._steps_opt!r}") from None
        if tiny:
            img, act = self.steps, max(1, round(self.steps * s.id_action_steps / s.id_image_steps))
        else:
            img, act = s.id_image_steps, s.id_action_steps
        self.image_steps = int(self._image_steps_opt or img)
        self.action_steps = int(self._action_steps_opt or act)
        self.chunk = int(self._chunk_opt or self._bundle_chunk or s.chunk)

    @property
    def layout(self):
        return self.backbone.layout

    @property
    def image_keys(self) -> tuple[str, ...]:
        # a bundle reads the cameras it was trained on, in its training order
        trained = tuple(self._train_config.get("cameras") or ()) if self.kind == "bundle" else ()
        return self.image_keys_opt or trained or self.settings.image_keys

    @property
    def rotate180(self) -> bool:
        # the release flips LIBERO's frames (its training data was flipped); a bundle trained here saw the
        # frames as the env gives them
        return self.settings.rotate180 and self.kind != "bundle"

    # ---- policy API
    def reset(self, episode: EpisodeSpec, action_spec: ActionSpec) -> None:
        super().reset(episode, action_spec)
        if self.on_decode_failure == "hold" and action_spec.mode != "relative":
            raise VlaBenchError("udvla: on_decode_failure=hold needs relative (delta) actions; this suite's are "
                                f"{action_spec.mode} (a zero action is not 'no motion' there)")
        self._last_gripper = None
        if self._suite_opt is None:  # the suite of the episode decides
            episode_suite = getattr(episode, "suite", None)
            s = settings_for(episode_suite) if episode_suite else self.settings
            if s is not self.settings:
                self._apply_settings(s)
        n_views = len(self.layout.views)
        if len(self.image_keys) != n_views:
            raise VlaBenchError(f"udvla: suite {self.settings.suite!r} gives {len(self.image_keys)} camera(s) but "
                                f"the checkpoint layout has {n_views} views; pass image_keys with {n_views} names")
        if self.normalizer is None or (self._normalizer_opt is None and self.kind != "bundle"):
            self._set_normalizer(self._normalizer_opt or self.settings.normalizer)
        if action_spec.dim != self.normalizer.dim:
            raise VlaBenchError(f"udvla: the suite's actions have {action_spec.dim} dimensions, the action "
                                f"normaliser has {self.normalizer.dim}")

    def _images(self, obs: Observation) -> list[np.ndarray]:
        keys = self.image_keys
        missing = [k for k in keys if k not in obs.images]
        if missing:
            raise VlaBenchError(f"udvla: observation has no camera {missing[0]!r} (it has "
                                f"{', '.join(sorted(obs.images)) or 'none'}); set image_keys")
        imgs = [np.asarray(obs.images[k]) for k in keys]
        if self.rotate180:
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

    def _window(self) -> torch.Tensor:
        return torch.tensor(self.layout.gen_window())

    @torch.no_grad()
    def generate(self, prefix: torch.Tensor):
        from vla_bench.adapters.udvla.context import PrefixContext
        from vla_bench.adapters.udvla.decoders import ar_decode, id_decode, jacobi_decode
        from vla_bench.adapters.udvla.jd3p import jd3p_decode

        window = self._window()
        if self.decoder in ("ar", "jacobi"):
            ctx = PrefixContext(self.backbone, prefix, "causal", use_cache=True)
            if self.decoder == "ar":
                return ar_decode(ctx, window, temperature=self.temperature, seed=self.seed)
            return jacobi_decode(ctx, window, seed=self.seed, temperature=self.temperature)
        ctx = PrefixContext(self.backbone, prefix, self.mask_rule, use_cache=self.kv_cache,
                            extra_action_id=self.extra_action_id)
        if self.decoder == "id":
            return id_decode(ctx, window, image_steps=self.image_steps, action_steps=self.action_steps,
                             seed=self.seed, temperature=self.temperature, variant=self.variant, **self._knobs())
        return jd3p_decode(ctx, window, steps=self.steps, seed=self.seed, temperature=self.temperature,
                           variant=self.variant, **self._knobs())

    @property
    def extra_action_id(self) -> bool:
        """The release allows V_a + 1 action ids (one below the FAST range, which no FAST string uses). Only a
        released checkpoint gets it: in a bundle's layout that id is byte token 255 (text), never an action."""
        return self.variant == "released" and self.kind == "released"

    def _knobs(self) -> dict[str, Any]:
        return {"schedule": self.schedule, "confidence": self.confidence, "after_eoa": self.after_eoa,
                "noise": self.noise}

    def decoding(self) -> dict[str, Any]:
        """The decoding settings this policy runs with (recorded in ``config()`` and in every call's stats).
        AR and Jacobi decode left to right and stop at EOA: no schedule, confidence or EOA rule applies."""
        if self.decoder in ("ar", "jacobi"):
            return {"decoder": self.decoder, "temperature": self.temperature, "schedule": None, "confidence": None,
                    "after_eoa": None, "noise": None}
        return {"decoder": self.decoder, "variant": self.variant, "temperature": self.temperature,
                **self._knobs(), "noise": self.noise if self.variant == "released" else None}

    @torch.no_grad()
    def generate_batch(self, prefixes: list[torch.Tensor]):
        """JD3P: one batched forward per step over all prefixes. Other decoders: one call per prefix."""
        if self.decoder != "jd3p" or len(prefixes) == 1:
            return [self.generate(p) for p in prefixes]
        from vla_bench.adapters.udvla.context import BatchContext
        from vla_bench.adapters.udvla.jd3p import jd3p_decode_batch

        bctx = BatchContext(self.backbone, prefixes, self.mask_rule, use_cache=self.kv_cache,
                            extra_action_id=self.extra_action_id)
        window = self._window()
        return jd3p_decode_batch(bctx, [window] * len(prefixes), steps=self.steps, seeds=self.seed,
                                 temperature=self.temperature, variant=self.variant, **self._knobs())

    def _to_actions(self, res) -> tuple[np.ndarray, dict]:
        lay, spec, s = self.layout, self.action_spec, self.settings
        tokens = lay.fast_from_action_window(res.window[lay.future_len:].tolist())
        norm = np.clip(self.fast.decode(tokens, self.chunk, spec.dim), -1, 1)
        ok = self.fast.last_decode_ok
        actions = self.normalizer.unnormalize(norm)
        gi = spec.gripper_index
        preset_norm = self._normalizer_opt is None and self.kind != "bundle"
        threshold = s.gripper_threshold if preset_norm else None
        if s.rotation == "rpy->axangle" and spec.dim == 7 and gi == 6:
            from vla_bench.adapters.udvla.actions import bridge_to_simpler

            mid = 0.5 * (self.normalizer.q01[gi] + self.normalizer.q99[gi])
            actions = bridge_to_simpler(actions, self.rotation, threshold if threshold is not None else mid)
        elif gi is not None:
            if threshold is None:
                threshold = 0.5 * (self.normalizer.q01[gi] + self.normalizer.q99[gi])
            actions[:, gi] = np.where(actions[:, gi] > threshold, 1.0, -1.0)
        fallback = bool(getattr(self.fast, "last_decode_fallback", False))
        if fallback and self.on_decode_failure == "hold":
            held = np.zeros_like(actions)
            if gi is not None:  # the last executed gripper command (the fallback's own in an episode's first call)
                held[:, gi] = actions[0, gi] if self._last_gripper is None else self._last_gripper
            actions = held
        if gi is not None:
            self._last_gripper = float(actions[-1, gi])
        per = list(res.info.get("committed_per_step") or [])
        info = {"fast_tokens": len(tokens), "fast_ok": ok, "fast_fallback": fallback, "positions": res.positions,
                "forwards": res.forwards, "seconds": res.seconds, "committed_per_step": per,
                "max_committed_per_step": max(per, default=0), "eoa_step": res.info.get("eoa_step"),
                "after_eoa_commits": res.info.get("after_eoa_commits", 0), "decoding": self.decoding()}
        return actions.astype(np.float64), info

    def act(self, obs: Observation) -> np.ndarray:
        return self.act_batch([obs])[0]

    def act_batch(self, observations: list[Observation]) -> list[np.ndarray]:
        if self.action_spec is None:
            raise VlaBenchError("udvla: call reset(episode, action_spec) before act()")
        results = self.generate_batch([self.encode_observation(o) for o in observations])
        out, infos = [], []
        for res in results:
            a, info = self._to_actions(res)
            out.append(a)
            infos.append(info)
        self.last_windows = [r.window for r in results]
        self.last_window = self.last_windows[-1]
        self.last_info = infos[-1] if len(infos) == 1 else {**infos[-1], "batch": len(infos), "per_sample": infos}
        return out

    @classmethod
    def auto_label(cls, options: dict[str, Any]) -> tuple[str, str] | None:
        """Without a checkpoint this is a tiny randomly initialised model (a harness test): its rows are labelled
        so that nobody takes them for the paper's UD-VLA (``vla_bench.runner.auto_label``)."""
        if options.get("checkpoint"):
            return None
        return (RANDOM_TINY_LABEL, "--policy udvla without --policy-arg checkpoint=DIR builds a tiny random model "
                                   "(a harness test); not the paper's UD-VLA")

    @classmethod
    def training_episodes(cls, checkpoint: str | None = None, **_: Any) -> dict[str, Any] | None:
        """The episodes a bundle trained by ``vla-bench train udvla`` saw (udvla.json -> policy.training_data:
        suite, split, protocol fingerprint, episode ids); None for a released checkpoint or the tiny model.
        Read without loading the model: the runner refuses to evaluate on them (``--allow-train-episodes``)."""
        if not checkpoint:
            return None
        path = Path(checkpoint) / "udvla.json"
        try:
            meta = json.loads(path.read_text())
        except (OSError, ValueError):
            return None  # not a bundle (a released checkpoint), or unreadable: loading it says why
        data = (meta.get("policy") or {}).get("training_data") if isinstance(meta, dict) else None
        return data if isinstance(data, dict) and isinstance(data.get("episode_ids"), list) else None

    @staticmethod
    def act_many(policies: list["UDVLAPolicy"], observations: list[Observation]) -> list[np.ndarray]:
        """One batched decode for several episodes, each a per-session copy of one policy (shared model,
        own action spec and last window): what the policy service calls for concurrent episodes."""
        head = policies[0]
        same = all(p.backbone is head.backbone and (p.decoder, p.steps, p.chunk, p.settings, p.decoding()) ==
                   (head.decoder, head.steps, head.chunk, head.settings, head.decoding()) for p in policies)
        if not same:
            return [p.act(o) for p, o in zip(policies, observations)]
        for p in policies:
            if p.action_spec is None:
                raise VlaBenchError("udvla: call reset(episode, action_spec) before act()")
        results = head.generate_batch([p.encode_observation(o) for p, o in zip(policies, observations)])
        out = []
        for p, res in zip(policies, results):
            a, info = p._to_actions(res)
            p.last_window, p.last_windows, p.last_info = res.window, [res.window], {**info, "batch": len(results)}
            out.append(a)
        return out

    @torch.no_grad()
    def future_images(self) -> dict[str, np.ndarray]:
        """The future frame generated by the last ``act`` call, decoded by the VQ decoder: {camera: uint8 HWC}."""
        if self.last_window is None or not self.layout.future_image:
            return {}
        from vla_bench.adapters.udvla.vq import to_uint8

        lay = self.layout
        out = {}
        for key, codes, (_, h, w) in zip(self.image_keys, lay.codes_from_frame(self.last_window.tolist()), lay.views):
            grid = torch.tensor([max(c, 0) for c in codes]).view(1, h, w).to(self.device)
            out[key] = to_uint8(self.vq.decode(grid)[0])
        return out

    def config(self) -> dict[str, Any]:
        preset = next((k for k, v in PRESETS.items() if v is self.settings), self.settings.suite)
        return {**self._options, "resolved": {
            "kind": self.kind, "suite": preset, "variant": self.variant, "mask": self.mask_rule,
            "kv_cache": self.kv_cache, "visual_cot": self.layout.future_image, "steps": self.steps,
            "id_steps": [self.image_steps, self.action_steps], "decoding": self.decoding(),
            "chunk": self.chunk, "dtype": str(self.dtype).replace("torch.", ""), "fast": self.fast_source,
            "tokenizer": self.tokenizer_source, "layout": self.layout.to_dict()}}
