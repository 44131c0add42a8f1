"""The ``fast-plus`` asset pack: Physical Intelligence's universal FAST+ action tokenizer files, as
vendored in the UD-VLA repository (``pretrain/fast/``). Metadata only: no torch import here."""
from __future__ import annotations

from vla_bench.assets import ArchivePart, AssetPack, register_pack

UDVLA_REPO = "OpenHelix-Team/Unified-Diffusion-VLA"
UDVLA_COMMIT = "97756cc"  # HEAD recorded by the spec (short hash; GitHub archives accept it)

CHECKSUMS = {
    "tokenizer.json": "6507dd709287fd018882120c0071787f1f62bad9f180f1e8c5235bda1b71fa78",
    "processor_config.json": "f40cfbb1020858fe1d48c0f946b0c1315a90d6e84aa82710036f24f4c167706a",
    "tokenizer_config.json": "b4030e2a13a0dea22e99d54c086fb320c71e66ad034ac4eba4301a0a27d5e5cd",
}

FAST_PLUS = AssetPack(
    name="fast-plus",
    required=tuple(sorted(CHECKSUMS)),
    checksums=CHECKSUMS,
    parts=(ArchivePart(
        url=f"https://github.com/{UDVLA_REPO}/archive/{UDVLA_COMMIT}.tar.gz",
        sha256=None,
        copies=tuple((f"pretrain/fast/{f}", f) for f in (*CHECKSUMS, "special_tokens_map.json")),
    ),),
    note="FAST+ (scale 10, vocab 2048, min_token -354), Apache-2.0; only needed by the UD-VLA adapter.",
)
register_pack(FAST_PLUS)
