"""UD-VLA token layout: special ids, image/action id ranges, image framing and the full sequences.

All ids derive from a base S (the first special id, PAD) and a codebook size K with the real offsets
(spec 7.4): real Emu3 is S=151643, K=32768 -> vocab 184622. Action ids count down from S-1.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

from vla_bench.types import VlaBenchError

# Offsets from S (spec 1.2 / 7.4).
_OFF = {"pad": 0, "bot": 199, "eot": 200, "boa": 201, "eoa": 202, "eol": 203, "eof": 204, "mask": 205, "bos": 206, "eos": 207,
        "img": 208, "boi": 209, "eoi": 210}
CODE_OFFSET = 211
# Qwen byte-level ids of the header characters (single-byte tokens, GPT-2 byte order).
DIGIT_IDS = {str(d): 15 + d for d in range(10)}
STAR_ID = 9


@dataclass(frozen=True)
class TokenLayout:
    """Sizes and ids of one UD-VLA sequence layout.

    ``views``: (name, grid_h, grid_w) per camera, in sequence order. ``action_len``: the action window
    (BOA + slots). ``fast_vocab``: V_a. ``text_len``: instruction budget in tokens (BOS excluded).
    """

    base: int = 151643
    codebook: int = 32768
    views: tuple[tuple[str, int, int], ...] = (("static", 25, 25), ("gripper", 10, 10))
    action_len: int = 70
    fast_vocab: int = 1024
    text_len: int = 64
    header_chars: str = ""  # header characters allowed at image positions ("" = those of this layout's views)
    future_image: bool = True  # False: no visual chain of thought, the gen window is the action window only

    def __post_init__(self) -> None:
        if self.base <= 24:
            raise VlaBenchError(f"TokenLayout.base must exceed 24 (the header digit ids), got {self.base}")
        if self.fast_vocab > self.base:
            raise VlaBenchError(f"TokenLayout: fast_vocab {self.fast_vocab} does not fit below base {self.base}")
        if self.action_len < 2:
            raise VlaBenchError("TokenLayout.action_len must hold at least BOA and EOA")

    # ---- ids
    def __getattr__(self, name: str) -> int:
        if name.isupper() and name.lower() in _OFF:
            return self.base + _OFF[name.lower()]
        raise AttributeError(name)

    @property
    def vocab_size(self) -> int:
        return self.base + CODE_OFFSET + self.codebook

    @property
    def code_start(self) -> int:
        return self.base + CODE_OFFSET

    def code_id(self, c):
        return self.code_start + c

    def action_id(self, f):
        """FAST token f in [0, V_a) -> LM id (S-1-f)."""
        return self.base - 1 - f

    def fast_token(self, action_id):
        return self.base - 1 - action_id

    @property
    def action_id_range(self) -> tuple[int, int]:
        """Inclusive [lo, hi] of the V_a action ids."""
        return self.base - self.fast_vocab, self.base - 1

    # ---- images
    def header(self, h: int, w: int) -> list[int]:
        return [DIGIT_IDS[ch] if ch != "*" else STAR_ID for ch in f"1*{h}*{w}"]

    def header_ids(self) -> list[int]:
        """Header character ids allowed at image positions: ``header_chars`` when set (the released per-suite
        sets, e.g. CALVIN '1*025'), else every character of this layout's view headers."""
        ids = set()
        for _, h, w in self.views:
            ids.update(self.header(h, w))
        if self.header_chars:
            chosen = {DIGIT_IDS[c] if c != "*" else STAR_ID for c in self.header_chars}
            if not ids <= chosen:
                raise VlaBenchError(f"header_chars {self.header_chars!r} lack characters of this layout's headers")
            return sorted(chosen)
        return sorted(ids)

    def frame_image(self, codes, h: int, w: int) -> list[int]:
        """One view in UD-VLA's video format: BOI, '1*H*W', IMG, codes row-major, EOF, EOI."""
        codes = [int(c) for c in codes]
        if len(codes) != h * w:
            raise VlaBenchError(f"image has {len(codes)} codes, the layout expects {h}x{w}={h * w}")
        if codes and (min(codes) < 0 or max(codes) >= self.codebook):
            raise VlaBenchError(f"image code out of range [0, {self.codebook})")
        return [self.BOI, *self.header(h, w), self.IMG, *(self.code_start + c for c in codes), self.EOF, self.EOI]

    def view_len(self, h: int, w: int) -> int:
        return len(self.header(h, w)) + h * w + 4

    @property
    def image_len(self) -> int:
        """Positions of one frame (all views), framing included (747 for CALVIN)."""
        return sum(self.view_len(h, w) for _, h, w in self.views)

    @property
    def future_len(self) -> int:
        """Positions of the generated future frame in the gen window (0 without ``future_image``)."""
        return self.image_len if self.future_image else 0

    @property
    def gen_len(self) -> int:
        return self.future_len + self.action_len

    def gen_window(self) -> list[int]:
        """The init gen window: the masked future frame (when the layout has one) + the masked action window."""
        return (self.masked_frame() if self.future_image else []) + self.masked_action_window()

    def frame(self, codes_per_view) -> list[int]:
        if len(codes_per_view) != len(self.views):
            raise VlaBenchError(f"expected codes for {len(self.views)} views, got {len(codes_per_view)}")
        out: list[int] = []
        for codes, (_, h, w) in zip(codes_per_view, self.views):
            out += self.frame_image(codes, h, w)
        return out

    def masked_frame(self) -> list[int]:
        """Future-image window at inference: BOI/EOI pre-filled, everything between them MASK."""
        out: list[int] = []
        for _, h, w in self.views:
            out += [self.BOI] + [self.MASK] * (self.view_len(h, w) - 2) + [self.EOI]
        return out

    def codes_from_frame(self, ids) -> list[list[int]]:
        """Inverse of ``frame``: per view, the h*w codes (non-code ids become -1)."""
        out, pos = [], 0
        for _, h, w in self.views:
            start = pos + 1 + len(self.header(h, w)) + 1
            seg = [int(i) - self.code_start for i in ids[start:start + h * w]]
            out.append([c if 0 <= c < self.codebook else -1 for c in seg])
            pos += self.view_len(h, w)
        return out

    # ---- actions
    def action_window(self, fast_tokens) -> list[int]:
        """[BOA, a_1..a_n, EOA, MASK...] padded to action_len (training form)."""
        n = len(fast_tokens)
        if n > self.action_len - 2:
            raise VlaBenchError(f"{n} FAST tokens do not fit the action window ({self.action_len - 2} max)")
        if n and (min(fast_tokens) < 0 or max(fast_tokens) >= self.fast_vocab):
            raise VlaBenchError(f"FAST token out of range [0, {self.fast_vocab})")
        ids = [self.BOA, *(self.action_id(int(f)) for f in fast_tokens), self.EOA]
        return ids + [self.MASK] * (self.action_len - len(ids))

    def masked_action_window(self) -> list[int]:
        return [self.BOA] + [self.MASK] * (self.action_len - 1)

    def fast_from_action_window(self, ids) -> list[int]:
        """Tokens strictly between BOA and the first EOA (all after BOA when there is none) -> FAST ids.

        Ids outside the action range are dropped, as FAST's BPE decode silently drops unknown ids.
        """
        ids = [int(i) for i in ids]
        if ids and ids[0] == self.BOA:
            ids = ids[1:]
        if self.EOA in ids:
            ids = ids[:ids.index(self.EOA)]
        lo, hi = self.action_id_range
        return [self.fast_token(i) for i in ids if lo <= i <= hi]

    # ---- text and sequences
    def prefix(self, text_ids, current_codes) -> list[int]:
        return [self.BOS, *text_ids, *self.frame(current_codes)]

    def to_dict(self) -> dict:
        d = asdict(self)
        d["views"] = [list(v) for v in self.views]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TokenLayout":
        d = dict(d)
        d["views"] = tuple(tuple(v) for v in d.get("views", ()))
        return cls(**d)


def calvin_layout() -> TokenLayout:
    """The released CALVIN/LIBERO layout: 25x25 static + 10x10 gripper, 70 action positions (L=817)."""
    return TokenLayout()


def bridge_layout() -> TokenLayout:
    """SimplerEnv/Bridge: static view only, 72 action positions (L=708)."""
    return TokenLayout(views=(("static", 25, 25),), action_len=72)


def tiny_layout(fast_vocab: int = 2048, codebook: int = 256, static=(5, 5), gripper=(2, 2),
                action_len: int = 70) -> TokenLayout:
    """A scaled-down layout for tests and smoke runs: real offsets, small codebook and grids.

    base = 256 + fast_vocab so byte-level text ids (0..255) and action ids never overlap.
    """
    views = [("static", *static)] + ([("gripper", *gripper)] if gripper else [])
    return TokenLayout(base=256 + fast_vocab, codebook=codebook, views=tuple(views), action_len=action_len,
                       fast_vocab=fast_vocab, text_len=32)


PRESETS = {"calvin": calvin_layout, "libero": calvin_layout, "bridge": bridge_layout, "tiny": tiny_layout}


class ByteTextTokenizer:
    """Instruction -> ids with Qwen's single-byte token ids (GPT-2 byte order: '!'=0, '0'=15, '*'=9).

    The real Emu3 tokenizer merges bytes into larger BPE tokens (emu3.tiktoken, not available here);
    single-byte tokens are valid Emu3 ids, so this is a non-canonical but in-vocabulary encoding.
    """

    def __init__(self) -> None:
        order = list(range(33, 127)) + list(range(161, 173)) + list(range(174, 256))
        rest = [b for b in range(256) if b not in order]
        self._byte_to_id = {b: i for i, b in enumerate(order + rest)}

    def encode(self, text: str, max_len: int | None = None) -> list[int]:
        ids = [self._byte_to_id[b] for b in text.encode("utf-8")]
        return ids[:max_len] if max_len is not None else ids
