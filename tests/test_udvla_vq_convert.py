"""BAAI Emu3-VisionTokenizer weights (original remote-code names) -> transformers' Emu3VQVAE."""
import json
import re

import pytest
import torch

from vla_bench.adapters.udvla.vq import (BAAI_VQ_RENAMES, baai_vq_key_to_hf, convert_baai_vq_state_dict,
                                         hf_vq_config_from_baai, load_vq)
from vla_bench.types import VlaBenchError

pytestmark = pytest.mark.udvla

# transformers' models/emu3/convert_emu3_weights_to_hf.py, KEYS_TO_MODIFY_MAPPING, VQ entries in its order,
# with the model.vqmodel. prefix it adds for Emu3ForConditionalGeneration left out.
TRANSFORMERS_MAPPING = [
    (r"\.q\.", ".q_proj."), (r"\.k\.", ".k_proj."), (r"\.v\.", ".v_proj."), (r"\.proj_out\.", ".out_proj."),
    (r"mid\.attn_1\.norm\.", "mid.attn_norm."), (r"attn\.0\.norm\.", "attn_norms.0."),
    (r"attn\.1\.norm\.", "attn_norms.1."), (r"attn\.2\.norm\.", "attn_norms.2."), (r"attn\.3\.norm\.", "attn_norms.3."),
    (r"\.down\.", ".down_block.down."), (r"\.up\.", ".up_block.up."), (r"\.mid\.", ".middle_block."),
]

# Parameter names of BAAI's Emu3VisionVQModel (ch 32, ch_mult [1, 2, 1, 2], attention at levels 1 and 3,
# 2 res blocks, temporal factor 4), read off an instance of the remote-code class, and the Emu3VQVAE names.
BAAI_EXAMPLES = {
    "encoder.down.0.block.0.conv1.weight": "encoder.down_block.down.0.block.0.conv1.weight",
    "encoder.down.0.downsample.conv.weight": "encoder.down_block.down.0.downsample.conv.weight",
    "encoder.down.1.block.0.nin_shortcut.weight": "encoder.down_block.down.1.block.0.nin_shortcut.weight",
    "encoder.down.1.attn.0.norm.weight": "encoder.down_block.down.1.attn_norms.0.weight",
    "encoder.down.1.attn.0.q.weight": "encoder.down_block.down.1.attn.0.q_proj.weight",
    "encoder.down.1.attn.0.proj_out.bias": "encoder.down_block.down.1.attn.0.out_proj.bias",
    "encoder.mid.attn_1.norm.bias": "encoder.middle_block.attn_norm.bias",
    "encoder.mid.attn_1.k.weight": "encoder.middle_block.attn_1.k_proj.weight",
    "encoder.mid.block_2.conv2.weight": "encoder.middle_block.block_2.conv2.weight",
    "encoder.time_conv.0.conv.conv.weight": "encoder.time_conv.0.conv.conv.weight",
    "encoder.time_res_stack.0.norm1.running_mean": "encoder.time_res_stack.0.norm1.running_mean",
    "decoder.mid.attn_1.norm.conv_y.weight": "decoder.middle_block.attn_norm.conv_y.weight",
    "decoder.up.1.attn.2.norm.norm_layer.weight": "decoder.up_block.up.1.attn_norms.2.norm_layer.weight",
    "decoder.up.1.attn.0.v.weight": "decoder.up_block.up.1.attn.0.v_proj.weight",
    "decoder.up.1.upsample.conv.weight": "decoder.up_block.up.1.upsample.conv.weight",
    "decoder.up.0.block.0.norm1.conv_b.bias": "decoder.up_block.up.0.block.0.norm1.conv_b.bias",
    "decoder.norm_out.norm_layer.weight": "decoder.norm_out.norm_layer.weight",
    "quantize.embedding.weight": "quantize.embedding.weight",
    "quant_conv.conv.weight": "quant_conv.conv.weight",
    "post_quant_conv.conv.bias": "post_quant_conv.conv.bias",
}

BAAI_CONFIG = {"architectures": ["Emu3VisionVQModel"], "model_type": "Emu3VisionVQ", "codebook_size": 16,
               "embed_dim": 4, "z_channels": 4, "double_z": False, "in_channels": 3, "out_channels": 3,
               "temporal_downsample_factor": 2, "ch": 32, "ch_mult": [1, 2, 1, 2], "num_res_blocks": 2,
               "attn_resolutions": [1, 3], "dropout": 0.0}


def _hf_to_baai(key: str) -> str:
    """Inverse of the renames, written per module kind (BAAI: down/up/mid, attn[i].norm, 1x1-conv q/k/v/proj_out)."""
    key = key.replace(".down_block.down.", ".down.").replace(".up_block.up.", ".up.")
    key = key.replace(".middle_block.attn_norm.", ".mid.attn_1.norm.").replace(".middle_block.", ".mid.")
    key = re.sub(r"\.attn_norms\.(\d+)\.", r".attn.\1.norm.", key)
    for a, b in ((".q_proj.", ".q."), (".k_proj.", ".k."), (".v_proj.", ".v."), (".out_proj.", ".proj_out.")):
        key = key.replace(a, b)
    return key


def test_renames_are_the_transformers_mapping():
    assert list(BAAI_VQ_RENAMES) == TRANSFORMERS_MAPPING
    for baai, hf in BAAI_EXAMPLES.items():
        assert baai_vq_key_to_hf(baai) == hf


@pytest.fixture(scope="module")
def tiny_hf():
    from transformers import Emu3VQVAE

    torch.manual_seed(0)
    return Emu3VQVAE(hf_vq_config_from_baai(BAAI_CONFIG)).eval()


def _baai_state(model):
    state = {}
    for k, v in model.state_dict().items():
        name = _hf_to_baai(k)
        if name.split(".")[-2] in ("q", "k", "v", "proj_out") and name.endswith(".weight"):
            v = v[:, :, None, None]                                     # BAAI stores 1x1 convolutions
        state[name] = v.clone()
    return state


def test_tiny_vq_saved_under_baai_names_loads_strictly(tmp_path, tiny_hf):
    from safetensors.torch import save_file

    state = _baai_state(tiny_hf)
    assert set(BAAI_EXAMPLES) <= set(state)                             # the fixture really uses BAAI names
    assert state["encoder.mid.attn_1.q.weight"].ndim == 4
    conv = convert_baai_vq_state_dict(state)
    assert set(conv) == set(tiny_hf.state_dict())
    assert all(torch.equal(conv[k], v) for k, v in tiny_hf.state_dict().items())
    (tmp_path / "vq").mkdir()
    (tmp_path / "vq" / "config.json").write_text(json.dumps(BAAI_CONFIG))
    save_file({k: v.contiguous() for k, v in state.items()}, str(tmp_path / "vq" / "model.safetensors"))
    tok = load_vq(tmp_path / "vq")
    assert tok.codebook_size == 16 and tok.factor == 8
    x = torch.rand(2, 3, 32, 24) * 2 - 1
    sizes = torch.tensor([[32, 24]] * 2)
    with torch.no_grad():
        want = torch.stack(list(tiny_hf.encode(x, sizes).image_tokens))
    assert torch.equal(tok.encode(x), want.long()) and tok.encode(x).shape == (2, 4, 3)
    # the HF-format folder loads through the same entry point
    tiny_hf.save_pretrained(tmp_path / "hf")
    assert torch.equal(load_vq(tmp_path / "hf").encode(x), want.long())


def test_conversion_guards():
    with pytest.raises(VlaBenchError, match="1x1"):
        convert_baai_vq_state_dict({"encoder.mid.attn_1.q.weight": torch.zeros(4, 4, 3, 3)})
    with pytest.raises(VlaBenchError, match="widths"):
        hf_vq_config_from_baai({**BAAI_CONFIG, "ch_mult": [1, 2, 1, 4]})
    # a 3x3 conv whose name merely ends in "v.weight" is not an attention projection
    assert convert_baai_vq_state_dict({"encoder.conv_in.weight": torch.zeros(4, 3, 3, 3)})[
        "encoder.conv_in.weight"].shape == (4, 3, 3, 3)
