"""Instruction tokenizers.

``Emu3TextTokenizer`` reads Emu3's Qwen-style tiktoken BPE as the released model does: the regular tokens
from ``emu3.tiktoken`` (one ``base64(bytes) rank`` per line), then the special tokens numbered from the
first special id S (151643 for the released model) in this order: ``<|endoftext|>``, ``<|im_start|>``,
``<|im_end|>``, ``<|extra_0|>`` ... ``<|extra_204|>``, then every line of ``emu3_vision_tokens.txt``
(``<|image token|>``, ``<|image start|>``, ``<|image end|>``, ``<|visual token 000000|>`` ...). Text is
NFC-normalised and special-token strings inside it are encoded as the special ids (the released tokenizer
passes ``allowed_special="all"``). The released evaluation encodes ``bos_token + instruction`` with no
chat template and no EOS, so a prompt is ``[BOS] + encode(instruction)``.

``ByteTextTokenizer`` (in ``layout``) stays the tokenizer of the tiny random model.
"""
from __future__ import annotations

import base64
import unicodedata
from pathlib import Path

from vla_bench.types import VlaBenchError

VOCAB_FILE = "emu3.tiktoken"
SPECIAL_FILE = "emu3_vision_tokens.txt"
RELEASED_SPECIAL_START = 151643
# The released pre-tokenisation regex (Qwen's).
PAT_STR = (r"""(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|"""
           r"""\s*[\r\n]+|\s+(?!\S)|\s+""")
N_EXTRAS = 205
# Special-token names of the released tokenizer (their id is S + the offset in the special list).
SPECIAL_NAMES = {"PAD": "<|endoftext|>", "BOT": "<|extra_196|>", "EOT": "<|extra_197|>", "BOA": "<|extra_198|>",
                 "EOA": "<|extra_199|>", "EOL": "<|extra_200|>", "EOF": "<|extra_201|>", "MASK": "<|extra_202|>",
                 "BOS": "<|extra_203|>", "EOS": "<|extra_204|>", "IMG": "<|image token|>",
                 "BOI": "<|image start|>", "EOI": "<|image end|>"}


def special_token_list(vision_tokens) -> list[str]:
    return ["<|endoftext|>", "<|im_start|>", "<|im_end|>", *(f"<|extra_{i}|>" for i in range(N_EXTRAS)),
            *vision_tokens]


def read_tiktoken_ranks(path) -> dict[bytes, int]:
    ranks: dict[bytes, int] = {}
    for n, line in enumerate(Path(path).read_bytes().splitlines(), 1):
        if not line.strip():
            continue
        try:
            tok, rank = line.split()
            ranks[base64.b64decode(tok)] = int(rank)
        except ValueError as exc:
            raise VlaBenchError(f"{path}:{n}: not a tiktoken line (base64 token, rank)") from exc
    return ranks


def write_tiktoken_ranks(path, ranks: dict[bytes, int]) -> None:
    with open(path, "w", encoding="utf8") as f:
        for tok, rank in ranks.items():
            f.write(f"{base64.b64encode(tok).decode('utf8')} {rank}\n")


def has_emu3_tokenizer(folder) -> bool:
    folder = Path(folder)
    return (folder / VOCAB_FILE).exists() and (folder / SPECIAL_FILE).exists()


class Emu3TextTokenizer:
    """Emu3's tiktoken BPE with the released special tokens (see module docstring)."""

    def __init__(self, ranks: dict[bytes, int], vision_tokens, special_start: int = RELEASED_SPECIAL_START) -> None:
        import tiktoken

        if ranks and max(ranks.values()) >= special_start:
            raise VlaBenchError(f"Emu3 tokenizer: regular token ranks reach {max(ranks.values())}, at or above the "
                                f"first special id {special_start}")
        self.special_tokens = {tok: special_start + i for i, tok in enumerate(special_token_list(vision_tokens))}
        self.special_start = special_start
        self.n_regular = len(ranks)
        self.enc = tiktoken.Encoding("Emu3", pat_str=PAT_STR, mergeable_ranks=ranks,
                                     special_tokens=self.special_tokens)

    @classmethod
    def from_folder(cls, folder, special_start: int = RELEASED_SPECIAL_START) -> "Emu3TextTokenizer":
        folder = Path(folder)
        if not has_emu3_tokenizer(folder):
            raise VlaBenchError(f"{folder} has no Emu3 text tokenizer ({VOCAB_FILE} + {SPECIAL_FILE}; they come "
                                f"with BAAI/Emu3-Stage1 or the UD-VLA checkpoint)")
        vision = [t.strip() for t in (folder / SPECIAL_FILE).read_text(encoding="utf8").splitlines() if t.strip()]
        return cls(read_tiktoken_ranks(folder / VOCAB_FILE), vision, special_start)

    @property
    def vocab_size(self) -> int:
        return self.special_start + len(self.special_tokens)

    def token_id(self, name_or_string: str) -> int:
        """Id of a special token, by layout name (``"BOS"``) or by its string (``"<|extra_203|>"``)."""
        s = SPECIAL_NAMES.get(name_or_string, name_or_string)
        if s not in self.special_tokens:
            raise VlaBenchError(f"Emu3 tokenizer has no special token {name_or_string!r}")
        return self.special_tokens[s]

    def encode(self, text: str, max_len: int | None = None) -> list[int]:
        ids = self.enc.encode(unicodedata.normalize("NFC", text), allowed_special="all", disallowed_special=())
        return ids[:max_len] if max_len is not None else ids

    def decode(self, ids) -> str:
        return self.enc.decode([int(i) for i in ids], errors="replace")

    def check_layout(self, layout) -> None:
        """Every special id the layout uses must be the tokenizer's id for that token."""
        if self.special_start != layout.base:
            raise VlaBenchError(f"Emu3 tokenizer specials start at {self.special_start}, the layout base is {layout.base}")
        for name in SPECIAL_NAMES:
            if self.token_id(name) != getattr(layout, name):
                raise VlaBenchError(f"Emu3 tokenizer id of {name} is {self.token_id(name)}, layout says "
                                    f"{getattr(layout, name)}")
        first_code = self.special_tokens.get("<|visual token 000000|>")
        if first_code is not None and first_code != layout.code_start:
            raise VlaBenchError(f"Emu3 tokenizer visual token 0 is {first_code}, layout code_start {layout.code_start}")


def byte_ranks() -> dict[bytes, int]:
    """The 256 single-byte tokens in Qwen/GPT-2 byte order ('!' = 0, '0' = 15, '*' = 9), as the first ranks
    of emu3.tiktoken; a base vocabulary for small test tokenizers."""
    order = list(range(33, 127)) + list(range(161, 173)) + list(range(174, 256))
    order += [b for b in range(256) if b not in order]
    return {bytes([b]): i for i, b in enumerate(order)}


def write_emu3_tokenizer(folder, ranks: dict[bytes, int], codebook: int) -> Path:
    """Write emu3.tiktoken + emu3_vision_tokens.txt (image token/start/end + ``codebook`` visual tokens)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_tiktoken_ranks(folder / VOCAB_FILE, ranks)
    vision = ["<|image token|>", "<|image start|>", "<|image end|>",
              *(f"<|visual token {c:06d}|>" for c in range(codebook))]
    (folder / SPECIAL_FILE).write_text("\n".join(vision) + "\n", encoding="utf8")
    return folder
