"""Emu3's tiktoken instruction tokenizer with the released special ids (spec 1.2), on a small file."""
import pytest

from vla_bench.adapters.udvla.layout import ByteTextTokenizer, TokenLayout, tiny_layout
from vla_bench.adapters.udvla.text import (Emu3TextTokenizer, byte_ranks, read_tiktoken_ranks, write_emu3_tokenizer)
from vla_bench.types import VlaBenchError

pytestmark = pytest.mark.udvla

MERGES = [b"pu", b"sh", b"th", b"he", b" t", b" the", b"push", b"dr", b"aw", b"er", b"draw", b"drawer", b" drawer"]


def _ranks():
    ranks = byte_ranks()
    for m in MERGES:
        ranks[m] = len(ranks)
    return ranks


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    lay = tiny_layout(fast_vocab=64, codebook=16)
    return lay, write_emu3_tokenizer(tmp_path_factory.mktemp("emu3tok"), _ranks(), lay.codebook)


def test_file_round_trip_and_bpe_merges(folder):
    lay, path = folder
    assert read_tiktoken_ranks(path / "emu3.tiktoken") == _ranks()
    tok = Emu3TextTokenizer.from_folder(path, special_start=lay.base)
    ids = tok.encode("push the drawer")
    r = _ranks()
    assert ids == [r[b"push"], r[b" the"], r[b" drawer"]]             # merged, not one id per byte
    assert tok.decode(ids) == "push the drawer"
    assert tok.encode("1*25*25") == ByteTextTokenizer().encode("1*25*25")   # digits split, Qwen byte ids
    assert tok.encode("café") == tok.encode("cafe\u0301")              # NFC-normalised
    assert tok.encode("push the drawer", max_len=2) == ids[:2]


def test_special_ids_follow_the_released_numbering(folder):
    lay, path = folder
    tok = Emu3TextTokenizer.from_folder(path, special_start=lay.base)
    S = lay.base
    assert tok.token_id("<|endoftext|>") == S and tok.token_id("<|im_end|>") == S + 2
    assert tok.token_id("<|extra_0|>") == S + 3 and tok.token_id("<|extra_204|>") == S + 207
    for name in ("PAD", "BOA", "EOA", "EOL", "EOF", "MASK", "BOS", "EOS", "IMG", "BOI", "EOI"):
        assert tok.token_id(name) == getattr(lay, name)
    assert tok.token_id("<|visual token 000005|>") == lay.code_id(5)
    assert tok.vocab_size == lay.vocab_size
    # bos_token + prompt, as the released wrapper encodes it: the special string becomes BOS
    assert tok.encode("<|extra_203|>push") == [lay.BOS, _ranks()[b"push"]]
    tok.check_layout(lay)
    with pytest.raises(VlaBenchError, match="base"):
        tok.check_layout(TokenLayout(base=lay.base + 1, codebook=16, fast_vocab=64))


def test_released_numbering_constants():
    # the released model: S = 151643 gives BOS 151849, EOA 151845, IMG 151851 and the first code 151854
    tok = Emu3TextTokenizer(byte_ranks(), ["<|image token|>", "<|image start|>", "<|image end|>",
                                           "<|visual token 000000|>"])
    assert (tok.token_id("BOS"), tok.token_id("EOA"), tok.token_id("MASK"), tok.token_id("IMG"),
            tok.token_id("<|visual token 000000|>")) == (151849, 151845, 151848, 151851, 151854)
    with pytest.raises(VlaBenchError, match="no Emu3 text tokenizer"):
        Emu3TextTokenizer.from_folder("/nonexistent")
