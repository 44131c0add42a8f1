"""FAST action tokenizer (own implementation of Pertsch et al.'s pipeline, spec section 6).

encode: DCT-II (ortho) over time per dimension -> round(C*scale) -> frequency-major flatten ->
max(v - min_token, 0) -> one character per coefficient -> byte-level BPE (HF ``tokenizers``).
decode: BPE decode -> code points + min_token -> UD-VLA's truncate / right-pad with 0 to T*D ->
/scale -> inverse DCT. The released tokenizer.json is loaded as is (refitting gives other ids).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.fft import dct, idct

from vla_bench.fileio import read_json
from vla_bench.types import VlaBenchError

REPLACEMENT_CHAR = 0xFFFD


@dataclass(frozen=True)
class FastParams:
    scale: float
    vocab_size: int
    min_token: int | None = None
    time_horizon: int | None = None
    action_dim: int | None = None


# Parameters as published (spec 6.4). Only FAST+ ships its BPE file here (asset pack "fast-plus").
PRESETS = {
    "fast-plus": FastParams(scale=10, vocab_size=2048, min_token=-354),
    "calvin": FastParams(scale=50, vocab_size=1024, min_token=-158, time_horizon=10, action_dim=7),
    "libero": FastParams(scale=50, vocab_size=1024, min_token=-158, time_horizon=10, action_dim=7),
    "calvin-a5": FastParams(scale=50, vocab_size=1024, min_token=-112, time_horizon=5, action_dim=7),
}


def _clean_up_spaces(s: str) -> str:
    # transformers' clean_up_tokenization, applied by the official processor's decode when the
    # tokenizer_config says clean_up_tokenization_spaces=true (FAST+ does).
    for a, b in ((" .", "."), (" ?", "?"), (" !", "!"), (" ,", ","), (" ' ", "'"), (" n't", "n't"),
                 (" 'm", "'m"), (" 's", "'s"), (" 've", "'ve"), (" 're", "'re")):
        s = s.replace(a, b)
    return s


def _bpe_pipeline(model):
    from tokenizers import Tokenizer, decoders, pre_tokenizers, processors

    tok = Tokenizer(model)
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, trim_offsets=True, use_regex=True)
    tok.post_processor = processors.ByteLevel(add_prefix_space=True, trim_offsets=False, use_regex=True)
    tok.decoder = decoders.ByteLevel(add_prefix_space=True, trim_offsets=True, use_regex=True)
    return tok


class FastTokenizer:
    """One FAST tokenizer: ``params`` plus a trained BPE (``tokenizers.Tokenizer``)."""

    def __init__(self, params: FastParams, bpe, clean_up_spaces: bool = False) -> None:
        if params.min_token is None:
            raise VlaBenchError("FastTokenizer needs min_token (fit one, or load a saved tokenizer)")
        self.params = params
        self.bpe = bpe
        self.clean_up_spaces = clean_up_spaces
        self.last_decode_ok = True

    @property
    def vocab_size(self) -> int:
        return self.params.vocab_size

    # ---- coefficients
    def coefficients(self, chunk: np.ndarray) -> np.ndarray:
        """(T, D) normalised actions -> flattened rounded DCT coefficients (frequency-major)."""
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.ndim != 2:
            raise VlaBenchError(f"FAST encodes one action chunk (T, D); got shape {chunk.shape}")
        coeff = np.around(dct(chunk, axis=0, norm="ortho") * self.params.scale)
        return coeff.reshape(-1).astype(np.int64)

    def chunk_string(self, chunk: np.ndarray) -> str:
        v = np.maximum(self.coefficients(chunk) - self.params.min_token, 0)
        return "".join(map(chr, v.tolist()))

    # ---- encode / decode
    def encode(self, chunk: np.ndarray) -> list[int]:
        return list(self.bpe.encode(self.chunk_string(chunk)).ids)

    def encode_batch(self, chunks) -> list[list[int]]:
        return [self.encode(c) for c in chunks]

    def decode(self, tokens, time_horizon: int | None = None, action_dim: int | None = None,
               strict: bool = True) -> np.ndarray:
        """FAST ids -> (T, D) normalised actions.

        UD-VLA behaviour: coefficients truncated to T*D or right-padded with 0. ``strict`` (a harness
        guard, not in the released code) returns zeros when a decoded character is U+FFFD (invalid UTF-8)
        instead of turning it into a huge coefficient. Ids >= vocab are dropped, as BPE decode does.
        ``last_decode_ok`` tells whether the tokens decoded cleanly; ``last_decode_fallback`` whether the zero
        chunk was returned instead of the tokens' own (a length mismatch is padded or truncated, not a fallback).
        """
        T = time_horizon or self.params.time_horizon
        D = action_dim or self.params.action_dim
        if not T or not D:
            raise VlaBenchError("FAST decode needs time_horizon and action_dim (pass them or save them in params)")
        ids = [int(t) for t in tokens if 0 <= int(t) < self.vocab_size]
        self.last_decode_ok = len(ids) == len(tokens)
        self.last_decode_fallback = False
        try:
            text = self.bpe.decode(ids)
            if self.clean_up_spaces:
                text = _clean_up_spaces(text)
            points = np.array([ord(c) for c in text], dtype=np.int64)
            if strict and (points == REPLACEMENT_CHAR).any():
                self.last_decode_ok, self.last_decode_fallback = False, True
                return np.zeros((T, D))
            coeff = points + self.params.min_token
            n = T * D
            if coeff.size != n:
                self.last_decode_ok = False
            coeff = coeff[:n] if coeff.size >= n else np.concatenate([coeff, np.zeros(n - coeff.size, np.int64)])
            return idct(coeff.reshape(T, D) / self.params.scale, axis=0, norm="ortho")
        except Exception:  # the released decode turns any failure into a zero chunk
            self.last_decode_ok, self.last_decode_fallback = False, True
            return np.zeros((T, D))

    # ---- fit / save / load
    @classmethod
    def fit(cls, chunks, scale: float = 10, vocab_size: int = 1024, time_horizon: int | None = None,
            action_dim: int | None = None) -> "FastTokenizer":
        """Train the BPE on normalised action chunks (list of (T, D) arrays), as the official ``fit`` does."""
        from tokenizers import models, trainers

        chunks = [np.asarray(c, dtype=np.float64) for c in chunks]
        if not chunks:
            raise VlaBenchError("FastTokenizer.fit needs at least one action chunk")
        probe = cls(FastParams(scale, vocab_size, 0), bpe=None)
        coeffs = [probe.coefficients(c) for c in chunks]
        lo = int(min(c.min() for c in coeffs))
        hi = int(max(c.max() for c in coeffs))
        if hi - lo > vocab_size:
            raise VlaBenchError(f"FAST fit: coefficient range {hi - lo} exceeds vocab_size {vocab_size}; "
                                f"lower the scale or raise the vocab")
        strings = ["".join(map(chr, (c - lo).tolist())) for c in coeffs]
        trainer = trainers.BpeTrainer(vocab_size=vocab_size, min_frequency=2, show_progress=False,
                                      special_tokens=[], initial_alphabet=[chr(i) for i in range(hi - lo + 1)],
                                      max_token_length=10000)
        bpe = _bpe_pipeline(models.BPE())
        bpe.train_from_iterator(strings, trainer=trainer)
        T = time_horizon or (chunks[0].shape[0] if len({c.shape[0] for c in chunks}) == 1 else None)
        D = action_dim or chunks[0].shape[1]
        # The official fit wraps the BPE with clean_up_tokenization_spaces=False: with clean-up on, a chunk whose
        # string holds " ." (coefficients min_token+32, min_token+46) or " ," etc. loses the space on decode.
        return cls(FastParams(scale, vocab_size, lo, T, D), bpe, clean_up_spaces=False)

    def save(self, folder) -> Path:
        """Directory format of the official processor: processor_config.json + tokenizer.json."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        p = self.params
        cfg = {"scale": p.scale, "vocab_size": p.vocab_size, "min_token": p.min_token,
               "time_horizon": p.time_horizon, "action_dim": p.action_dim,
               "processor_class": "UniversalActionProcessor"}
        (folder / "processor_config.json").write_text(json.dumps(cfg, indent=2))
        (folder / "tokenizer_config.json").write_text(json.dumps(
            {"clean_up_tokenization_spaces": self.clean_up_spaces, "tokenizer_class": "PreTrainedTokenizerFast"},
            indent=2))
        self.bpe.save(str(folder / "tokenizer.json"))
        return folder

    @classmethod
    def load(cls, folder, time_horizon: int | None = None, action_dim: int | None = None) -> "FastTokenizer":
        from tokenizers import Tokenizer

        folder = Path(folder)
        cfg_path, tok_path = folder / "processor_config.json", folder / "tokenizer.json"
        for p in (cfg_path, tok_path):
            if not p.exists():
                raise VlaBenchError(f"FAST tokenizer folder {folder} has no {p.name}")
        cfg = read_json(cfg_path, "FAST tokenizer file")
        clean = False  # transformers' default when tokenizer_config.json does not say
        if (folder / "tokenizer_config.json").exists():
            clean = bool(read_json(folder / "tokenizer_config.json", "FAST tokenizer file")
                         .get("clean_up_tokenization_spaces", False))
        params = FastParams(scale=cfg["scale"], vocab_size=cfg["vocab_size"], min_token=cfg["min_token"],
                            time_horizon=time_horizon or cfg.get("time_horizon"),
                            action_dim=action_dim or cfg.get("action_dim"))
        try:
            tok = Tokenizer.from_file(str(tok_path))
        except Exception as exc:  # tokenizers raises a bare Exception for a damaged file
            raise VlaBenchError(f"FAST tokenizer file {tok_path} is damaged: {str(exc).splitlines()[0]}") from None
        return cls(params, tok, clean_up_spaces=clean)


def load_fast_plus(time_horizon: int | None = None, action_dim: int | None = None) -> FastTokenizer:
    """The universal FAST+ tokenizer from the ``fast-plus`` asset pack (resolved, never copied)."""
    from vla_bench.adapters.udvla.assets import FAST_PLUS
    from vla_bench.assets import resolve

    return FastTokenizer.load(resolve(FAST_PLUS), time_horizon=time_horizon, action_dim=action_dim)


def smooth_chunks(n: int, T: int, D: int, seed: int = 0, gripper_index: int | None = None) -> list[np.ndarray]:
    """Random smooth normalised trajectories in [-1, 1] (sums of a few low-frequency sines), for fitting
    small tokenizers and tests. A binary +-1 gripper column with at most one switch when gripper_index is set."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, T)[:, None]
    out = []
    for _ in range(n):
        amp = rng.uniform(0, 0.5, (3, D))
        freq = rng.uniform(0.2, 1.5, (3, D))
        phase = rng.uniform(0, 2 * np.pi, (3, D))
        x = sum(amp[i] * np.sin(2 * np.pi * freq[i] * t + phase[i]) for i in range(3))
        x = np.clip(x + rng.uniform(-0.3, 0.3, (1, D)), -1, 1)
        if gripper_index is not None:
            g = np.full(T, rng.choice([-1.0, 1.0]))
            if rng.random() < 0.3:
                g[rng.integers(1, T):] *= -1
            x[:, gripper_index] = g
        out.append(x)
    return out
