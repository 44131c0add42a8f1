"""`vla-bench ablate` in miniature, and the pieces it adds: the ``bidirectional`` mask rule, the actions-only
layout (``visual_cot: false``), a policy that decodes with its bundle's training rule.

The end-to-end test records a few toy-suite episodes (``vla_bench.testing:ToySuite``: a 16 px top view, 12-step
subtasks, so an episode takes milliseconds), then runs the whole ablation (shared prep, every model variant
trained a few steps, every cell evaluated through ``runner.evaluate`` on the same episodes, calls/s, tables),
and reruns it to check that nothing finished is redone. ``test_ablate_calvin_cell`` does one cell on CALVIN
recorded data, as the real run does (marked calvin/slow, like tests/test_train_pipeline.py).
"""
from __future__ import annotations

import json

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("pyarrow")

pytestmark = [pytest.mark.udvla]

from vla_bench.adapters.udvla.layout import TokenLayout, tiny_layout
from vla_bench.adapters.udvla.masks import build_allowed, token_levels
from vla_bench.types import VlaBenchError

TOY = "vla_bench.testing:ToySuite"
TOY_EXPERT = "vla_bench.testing:ToyExpert"


# ---------------------------------------------------------------------------------------------- masks


def _sequence(lay: TokenLayout, future: bool = True):
    text = [1, 2, 3]
    cur = [[0] * (h * w) for _, h, w in lay.views]
    prefix = lay.prefix(text, cur)
    fut = lay.frame([[1] * (h * w) for _, h, w in lay.views]) if future else []
    act = lay.action_window([4, 5, 6])
    ids = torch.tensor(prefix + fut + act)
    return ids, len(prefix), len(prefix) + len(fut)


def test_bidirectional_mask_one_generated_block():
    lay = tiny_layout(fast_vocab=64, codebook=16, static=(2, 2), gripper=(1, 1), action_len=8)
    ids, p_end, a0 = _sequence(lay)
    bi = build_allowed("bidirectional", ids[None], lay)[0]
    hy = build_allowed("token_level", ids[None], lay)[0]
    fut = slice(p_end, a0)
    act = slice(a0, len(ids))
    # the generated block is bidirectional across the future image and the action window ...
    assert bi[fut, act].all() and bi[act, fut].all() and bi[fut, fut].all() and bi[act, act].all()
    # ... where the hybrid mask keeps the future image from seeing the actions
    assert not hy[fut, act].any() and hy[act, fut].all()
    # the prefix is as in token_level: it never sees the generated block, text is causal
    assert torch.equal(bi[:p_end, :p_end], hy[:p_end, :p_end])
    assert not bi[:p_end, p_end:].any()
    assert bi[fut, :p_end].all() and bi[act, :p_end].all()
    assert not bi[1, 2] and bi[2, 1]
    # padded keys are blocked
    padded = torch.cat([ids, torch.tensor([lay.PAD, lay.PAD])])
    bp = build_allowed("bidirectional", padded[None], lay)[0]
    assert not bp[:, -2:].any() and torch.equal(bp[:len(ids), :len(ids)], bi)


def test_bidirectional_mask_window_after_cached_prefix_matches_full():
    """What the decoders build (the window after a cached prefix, levels from the whole sequence) is the slice of
    the full-sequence mask, so prefix KV caching is exact under the new rule."""
    from vla_bench.adapters.udvla.context import PrefixContext

    lay = tiny_layout(fast_vocab=64, codebook=16, static=(2, 2), gripper=(1, 1), action_len=8)
    ids, p_end, _ = _sequence(lay)
    full = build_allowed("bidirectional", ids[None], lay)[0]
    levels = token_levels(ids, lay)[p_end:][None]
    seg = build_allowed("bidirectional", ids[p_end:][None], lay, past_len=p_end, levels=levels)[0]
    assert torch.equal(seg, full[p_end:])
    ctx = PrefixContext.__new__(PrefixContext)
    ctx.layout, ctx.rule = lay, "bidirectional"
    assert torch.equal(ctx._allowed(ids, p_end)[0], full[p_end:])


def test_bidirectional_equals_hybrid_without_future_image():
    lay = tiny_layout(fast_vocab=64, codebook=16, static=(2, 2), gripper=(1, 1), action_len=8)
    ids, _, _ = _sequence(lay, future=False)
    assert torch.equal(build_allowed("bidirectional", ids[None], lay), build_allowed("token_level", ids[None], lay))


def test_unknown_rule_is_a_clear_error():
    lay = tiny_layout(fast_vocab=64, codebook=16, action_len=8)
    with pytest.raises(VlaBenchError, match="bidirectional"):
        build_allowed("bidir", torch.tensor([[lay.BOS]]), lay)


# ---------------------------------------------------------------------------------------------- layout


def test_actions_only_layout_and_sample():
    from vla_bench.adapters.udvla.training import corrupt, stage2_sample

    base = tiny_layout(fast_vocab=64, codebook=16, static=(2, 2), gripper=(1, 1), action_len=8)
    lay = TokenLayout.from_dict({**base.to_dict(), "future_image": False})
    assert lay.future_len == 0 and lay.gen_len == lay.action_len and lay.gen_window() == lay.masked_action_window()
    assert base.future_len == base.image_len and base.gen_window() == base.masked_frame() + base.masked_action_window()
    old = base.to_dict()
    old.pop("future_image")
    assert TokenLayout.from_dict(old).future_image is True  # bundles written before the field: a future image
    cur = [[0] * (h * w) for _, h, w in lay.views]
    s = stage2_sample(lay, [1, 2], cur, cur, [4, 5])
    assert s.image_span is None
    assert int((s.ids == lay.BOI).sum()) == len(lay.views)  # the current views only: no future-image tokens
    assert int((s.ids >= lay.code_start).sum()) == sum(h * w for _, h, w in lay.views)
    assert len(s.ids) == 1 + 2 + lay.image_len + lay.action_len
    inputs, labels = corrupt(s, lay, torch.Generator().manual_seed(0))
    assert (labels[:s.action_span[0]] == -100).all() and (labels != -100).any()  # only actions are targets
    s2 = stage2_sample(base, [1, 2], cur, cur, [4, 5])
    assert s2.image_span is not None and int((s2.ids == base.BOI).sum()) == 2 * len(base.views)


# ---------------------------------------------------------------------------------------------- config


def _toy_data(tmp_path_factory):
    from vla_bench.record import RecordConfig, record

    data = tmp_path_factory.mktemp("toydata") / "data"
    record(RecordConfig(suite=TOY, policy=TOY_EXPERT, out=str(data), episodes=6, image_size=16, progress=False,
                        suite_options={"chain": 1, "max_steps": 12}))
    return data


@pytest.fixture(scope="module")
def toy_data(tmp_path_factory):
    return _toy_data(tmp_path_factory)


TINY_TRAIN = {"cameras": ["top"], "grids": [2], "vq_steps": 10, "vq_batch": 16, "vq_codebook": 32,
              "hidden_size": 32, "layers": 1, "heads": 2, "kv_heads": 1, "intermediate_size": 64, "batch_size": 4,
              "warmup": 2, "checkpoint_every": 4, "fast_vocab": 64, "chunk": 4, "future_offset": 4, "steps": 4}


def _cfg(data, out, **kw):
    from vla_bench.adapters.udvla.ablate_config import AblateConfig

    d = {"dataset": str(data), "out": str(out), "train": dict(TINY_TRAIN), "seeds": [0],
         "eval": {"suite": TOY, "split": "main", "suite_args": {"chain": 1, "max_steps": 12, "num_episodes": 8},
                  "episodes_per_task": 1, "tasks": ["left", "right"], "workers": 0, "steps": 3,
                  "policy_args": {"suite": "calvin", "image_keys": ["top"]}},
         "speed_calls": 2}
    d.update(kw)
    return AblateConfig.from_dict(d)


def test_config_errors(tmp_path, toy_data, capsys):
    from vla_bench.adapters.udvla.ablate_config import AblateConfig
    from vla_bench.cli import main

    with pytest.raises(VlaBenchError, match="unknown variant 'sideways' of ablation 'attention'"):
        _cfg(toy_data, tmp_path, ablations={"attention": ["causal", "sideways"]})
    with pytest.raises(VlaBenchError, match="unknown ablation"):
        _cfg(toy_data, tmp_path, ablations={"colour": ["red"]})
    with pytest.raises(VlaBenchError, match="missing or incomplete"):
        _cfg(tmp_path / "nothing", tmp_path)
    with pytest.raises(VlaBenchError, match="unknown field"):
        _cfg(toy_data, tmp_path, train={"stepz": 3})
    with pytest.raises(VlaBenchError, match="the variants set"):
        _cfg(toy_data, tmp_path, train={"mask_rule": "causal"})
    with pytest.raises(VlaBenchError, match="unknown baseline"):
        _cfg(toy_data, tmp_path, baselines=["oracle"])
    with pytest.raises(VlaBenchError, match="unknown eval field"):
        AblateConfig.from_dict({"dataset": str(toy_data), "eval": {"episodez": 1}})
    y = tmp_path / "a.yaml"
    y.write_text(f"dataset: {toy_data}\nablations:\n  decoding: [jd3p, beam]\n")
    assert main(["ablate", "--config", str(y)]) == 2
    err = capsys.readouterr().err
    assert "unknown variant 'beam'" in err and "Traceback" not in err
    assert main(["ablate", "--preset", "small", "--data", str(tmp_path / "none")]) == 2
    assert "missing or incomplete" in capsys.readouterr().err
    cfg = AblateConfig.from_yaml(None, {"dataset": str(toy_data), "eval.episodes_per_task": "2", "seeds": "0,1"},
                                 preset="small")
    assert cfg.eval.episodes_per_task == 2 and cfg.seeds == [0, 1] and cfg.train["hidden_size"] == 96
    assert cfg.eval.suite_options == {"chain_length": 1} and len(cfg.eval.tasks) == 8


# ---------------------------------------------------------------------------------------------- end to end


def test_ablate_end_to_end_and_resume(tmp_path, toy_data):
    from vla_bench.adapters.udvla.ablate import ABLATIONS, Ablation, plan
    from vla_bench.adapters.udvla.policy import UDVLAPolicy

    out = tmp_path / "ab"
    cfg = _cfg(toy_data, out)
    cells = plan(cfg)
    assert len(cells) == 8 and cells[-1].decoder == "jacobi"
    paths = Ablation(cfg, log=lambda m: None).run()
    assert {p.name for p in paths} >= {"attention.md", "attention.json", "visual_cot.md", "decoding.json"}
    n_eps = 2
    expected_mask = {"hybrid": "token_level", "causal": "causal", "bidirectional": "bidirectional",
                     "actions_only": "token_level", "released": "released"}
    for ablation, variants in cfg.ablations.items():
        rep = json.loads((out / f"{ablation}.json").read_text())
        rows = [r for r in rep["rows"] if not r.get("baseline")]
        assert [r["variant"] for r in rows] == variants  # one row per variant (one seed)
        (base,) = [r for r in rep["rows"] if r.get("baseline")]  # the constant-chunk baseline, same episodes
        assert base["variant"] == "baseline:midpoint" and base["n"] == n_eps and base["errors"] == 0
        for r in rows:
            assert r["n"] == n_eps and not r.get("pending") and r["errors"] == 0, r
            assert 0.0 <= r["ci95"][0] <= r["ci95"][1] <= 1.0
            model, dec, _ = ABLATIONS[ablation][r["variant"]]
            assert r["trained_mask"] == expected_mask[model]
            assert r["trained_visual_cot"] is (model != "actions_only")
            # the policy decoded with the rule it was trained with (AR / Jacobi: causal by definition)
            assert r["decode_mask"] == ("causal" if dec in ("ar", "jacobi") else expected_mask[model])
            assert r["decode_visual_cot"] is (model != "actions_only")
            assert r["speed"]["calls_per_s"] > 0 and r["speed"]["calls"] == 2
            assert r["speed"]["fast_decodes"] == 3 and 0 <= r["speed"]["fast_fallbacks"] <= 3
            if r.get("paper_row"):
                assert r["paper_avg_len"] > 4
        k = len(variants)
        assert len(rep["paired"]) == k * (k - 1) // 2 + k  # every pair of variants, and the baseline vs each
        for p in rep["paired"]:
            assert p["n"] == n_eps and 0 <= p["p_value"] <= 1 and "error" not in p
            assert p["b"] == rep["paper_choice"] or rep["paper_choice"] not in (p["a"], p["b"])
        md = (out / f"{ablation}.md").read_text()
        assert all(f"| {v} | 0 |" in md for v in variants)
    att = {r["variant"]: r for r in json.loads((out / "attention.json").read_text())["rows"]}
    assert [att[v]["paper_avg_len"] for v in ("causal", "bidirectional", "hybrid")] == [4.04, 4.32, 4.64]
    assert "build_blockwise_attn_mask" in (out / "attention.md").read_text()  # which mask the paper's 4.64 is
    dec = {r["variant"]: r for r in json.loads((out / "decoding.json").read_text())["rows"]}
    assert dec["ar"]["paper_tokens_per_s"] == 50.2 and dec["jd3p"]["speed"]["forwards_per_call"] <= 3

    # the bundles: each variant's rule / visual CoT is recorded, and a policy built from it decodes with it
    models = out / "models"
    for name, rule in expected_mask.items():
        meta = json.loads((models / f"{name}-s0" / "udvla.json").read_text())
        tc = meta["policy"]["train_config"]
        assert tc["mask_rule"] == rule and tc["visual_cot"] is (name != "actions_only")
        assert meta["layout"]["future_image"] is (name != "actions_only")
        pol = UDVLAPolicy(checkpoint=str(models / f"{name}-s0"))
        assert pol.mask_rule == rule and pol.config()["resolved"]["mask"] == rule
    assert UDVLAPolicy(checkpoint=str(models / "bidirectional-s0"), mask="token_level").mask_rule == "token_level"
    # all variants share the one prep (same VQ, FAST and normaliser)
    vq = {(models / f"{n}-s0" / "prep" / "vq.safetensors").read_bytes() for n in expected_mask}
    assert len(vq) == 1

    # the actions-only model: no future image in its training sequence, and it generates the action window only
    from vla_bench.adapters.udvla.train_udvla import TrainConfig, make_samples, prepare

    tc = json.loads((models / "actions_only-s0" / "udvla.json").read_text())["policy"]["train_config"]
    p = prepare(TrainConfig(**tc), str(toy_data), models / "actions_only-s0", log=lambda m: None)
    s = make_samples(p, [0])[0]
    lay = p["layout"]
    assert s.image_span is None and int((s.ids == lay.BOI).sum()) == len(lay.views)
    pol = UDVLAPolicy(checkpoint=str(models / "actions_only-s0"), steps=3, suite="calvin", image_keys=["top"])
    from vla_bench.testing import ToyEnv, ToySuite

    ep = ToySuite(chain=1).episodes("main")[0]
    env = ToyEnv(type("C", (), {"cameras": None, "privileged": False})())
    pol.reset(ep, ToyEnv.action_spec)
    a = pol.act(env.reset(ep))
    assert a.shape == (4, 3) and len(pol.last_window) == pol.layout.action_len == pol.layout.gen_len
    assert not (pol.last_window >= pol.layout.code_start).any() and pol.future_images() == {}

    # rerun with the same config: every training and evaluation is skipped
    def stamp():
        return {f: f.stat().st_mtime_ns for f in list(models.glob("*/train_state.pt")) +
                list((out / "runs").glob("*/episodes.jsonl"))}

    before = stamp()
    log = []
    Ablation(cfg, log=log.append).run()
    assert stamp() == before and not any(" train " in m or " eval " in m for m in log), log

    # one process per seed (make ablate): seed 1 alone into the same folder reuses the prep of the fixed prep
    # seed, and a run over both seeds then finds everything done and reports both
    one = {"attention": ["hybrid"]}
    log1 = []
    Ablation(_cfg(toy_data, out, seeds=[1], ablations=one, baselines=[]), log=log1.append).run()
    assert not any("prep: normaliser" in m for m in log1) and any("train hybrid-s1" in m for m in log1), log1
    assert (models / "hybrid-s1" / "prep" / "vq.safetensors").read_bytes() in vq
    w0 = (models / "hybrid-s0" / "model.safetensors").read_bytes()
    assert (models / "hybrid-s1" / "model.safetensors").read_bytes() != w0  # another seed, another model
    log2 = []
    Ablation(_cfg(toy_data, out, seeds=[0, 1], ablations=one, baselines=[]), log=log2.append).run()
    assert not any(" train " in m or " eval " in m for m in log2), log2
    rep = json.loads((out / "attention.json").read_text())
    rows = rep["rows"]
    assert sorted((r["variant"], r["seed"]) for r in rows) == [("hybrid", 0), ("hybrid", 1)]
    assert all(r["n"] == n_eps for r in rows)
    (pooled,) = rep["pooled"]["rows"]  # both seeds' episodes together
    assert pooled["n"] == 2 * n_eps and pooled["successes"] == sum(r["successes"] for r in rows)
    assert "Seeds 0, 1 pooled" in (out / "attention.md").read_text()


def test_decoding_matched_cells_and_options(tmp_path, toy_data):
    """The matched decoding arms: all on the causal model, each a decoder with explicit settings."""
    from vla_bench.adapters.udvla.ablate_config import ABLATIONS, plan, policy_options

    cfg = _cfg(toy_data, tmp_path, ablations={"decoding_matched": list(ABLATIONS["decoding_matched"])})
    cells = plan(cfg)
    assert len(cells) == 10 and {c.model for c in cells} == {"causal"}
    assert [c.decoder_kind for c in cells].count("jd3p") == 7 and cells[-1].decoder_kind != "jacobi"
    opts = {c.decoder: policy_options(cfg, tmp_path, c.decoder) for c in cells}
    assert opts["ar"]["decoder"] == "ar" and "temperature" not in opts["ar"]  # AR's default: greedy
    assert opts["ar-t1"] == {**opts["ar"], "temperature": 1.0}
    assert opts["jd3p"]["steps"] == 3 and "temperature" not in opts["jd3p"]  # the decoding ablation's own cell
    w = opts["jd3p-greedy-window-release"]
    assert (w["decoder"], w["temperature"], w["steps"], w["schedule"]) == ("jd3p", 0.0, "window", "release")
    assert opts["jd3p-greedy-48-literal"]["steps"] == 48 and opts["id-greedy"]["temperature"] == 0.0


def test_decoding_matched_run_pairs_against_ar(tmp_path, toy_data):
    """A matched-settings run: each arm paired with greedy AR (A), its settings and forwards in the table, the
    action L1 on the same frames; then the same models on other episodes beside the floors, not retrained."""
    from vla_bench.adapters.udvla.ablate import Ablation

    out = tmp_path / "ab"
    arms = ["ar", "ar_t1", "jd3p_greedy_window_release", "jd3p_greedy_24_literal"]
    cfg = _cfg(toy_data, out, ablations={"decoding_matched": arms}, l1_samples=3, baselines=[])
    Ablation(cfg, log=lambda m: None).run()
    rep = json.loads((out / "decoding_matched.json").read_text())
    rows = {r["variant"]: r for r in rep["rows"]}
    assert [p["a"] for p in rep["paired"]] == ["ar"] * 3 and sorted(p["b"] for p in rep["paired"]) == sorted(arms[1:])
    win = rows["jd3p_greedy_window_release"]
    assert win["decoding"]["temperature"] == 0 and win["decoding"]["schedule"] == "release"
    assert win["decode_steps"] == win["gen_window"] > 3  # steps=window: T = the generated window's length
    assert win["speed"]["forwards_per_call"] == win["gen_window"]  # release schedule: every forward runs
    assert rows["ar_t1"]["decoding"]["temperature"] == 1.0 and rows["ar"]["decoding"]["temperature"] == 0
    for r in rows.values():
        assert r["n"] == 2 and r["l1"]["frames"] == 3 and r["l1"]["action_l1"] >= 0 and not r["l1"]["held_out"]
    assert len({r["l1"]["mean_chunk_l1"] for r in rows.values()}) == 1  # the same frames for every arm
    md = (out / "decoding_matched.md").read_text()
    assert f"t=0, release, conf max, EOA freeze, {win['gen_window']} steps" in md and "t=1, left to right" in md
    from vla_bench.adapters.udvla.ablate_report import call_stats

    most, eoa = call_stats(rows["ar"]["speed"])  # AR: one token per forward, EOA at a step, nothing after it
    assert most == "1" and eoa.endswith("(0.0)") and f"| {most} | {eoa} |" in md
    # the runs' own deviations are printed under the table (here: episodes of the models' recording)
    assert rep["deviations"] and all(f"- {d}" in md for d in rep["deviations"])
    assert any(d.startswith("in the training data") for d in rep["deviations"]), rep["deviations"]

    # another OUT on the same models (models_dir): nothing retrained; the floors on the same episodes
    log = []
    other = _cfg(toy_data, tmp_path / "other", ablations={"attention": ["causal"]}, models_dir=str(out / "models"),
                 baselines=["constant", "zero"], speed_calls=0)
    Ablation(other, log=log.append).run()
    assert not any(" train " in m or "prep:" in m for m in log), log
    rep = json.loads((tmp_path / "other" / "attention.json").read_text())
    floors = [r for r in rep["rows"] if r.get("baseline")]
    assert [r["variant"] for r in floors] == ["baseline:constant", "baseline:zero"]
    assert all(r["n"] == 2 and r["errors"] == 0 for r in floors)
    assert {(p["a"], p["b"]) for p in rep["paired"]} == {("baseline:constant", "causal"), ("baseline:zero", "causal")}
    with pytest.raises(VlaBenchError, match="l1_data"):
        _cfg(toy_data, tmp_path, l1_data=str(tmp_path / "none"))
    from vla_bench.adapters.udvla.policy import UDVLAPolicy

    with pytest.raises(VlaBenchError, match="steps must be a whole number or 'window'"):
        UDVLAPolicy(checkpoint=str(out / "models" / "causal-s0"), steps="many")


@pytest.mark.calvin
@pytest.mark.slow
def test_ablate_calvin_cell(tmp_path):
    """One cell on CALVIN, as the real run: recorded expert data at 32 px, a bidirectional model, one episode."""
    pytest.importorskip("pybullet")
    from vla_bench.adapters.udvla.ablate import AblateConfig, Ablation
    from vla_bench.record import RecordConfig, record

    data = tmp_path / "data"
    record(RecordConfig(suite="calvin", policy="calvin-expert", out=str(data), split="D_D", episodes=2,
                        tasks=["open_drawer"], image_size=32, progress=False, suite_options={"chain_length": 1}))
    small = {"grids": [4, 2], "vq_steps": 10, "vq_batch": 16, "hidden_size": 32, "layers": 1, "heads": 2,
             "kv_heads": 1, "intermediate_size": 64, "batch_size": 4, "warmup": 2, "checkpoint_every": 3,
             "fast_vocab": 128, "steps": 3}
    cfg = AblateConfig.from_dict({
        "dataset": str(data), "out": str(tmp_path / "ab"), "train": small, "ablations": {"attention": ["bidirectional"]},
        "baselines": [],
        "eval": {"suite": "calvin", "split": "D_D", "suite_args": {"chain_length": 1}, "tasks": ["open_drawer"],
                 "episodes_per_task": 1, "workers": 0, "steps": 2}, "speed_calls": 1})
    Ablation(cfg, log=lambda m: None).run()
    rep = json.loads((tmp_path / "ab" / "attention.json").read_text())
    (row,) = rep["rows"]
    assert row["n"] == 1 and row["errors"] == 0 and row["decode_mask"] == "bidirectional"
    assert row["trained_mask"] == "bidirectional" and row["paper_avg_len"] == 4.32
    man = json.loads((tmp_path / "ab" / "runs" / "bidirectional-jd3p-s0" / "manifest.json").read_text())
    assert man["suite_options"] == {"chain_length": 1} or "chain_length" in json.dumps(man)


def test_ablate_selection_is_the_runners_with_held_out_ranges(toy_data):
    """ablate's eval block is a runner Selection: the older key suite_args still reads, and the held-out
    selection of `vla-bench eval` (ranges, ids) reaches the runner."""
    from vla_bench.adapters.udvla.ablate_config import AblateConfig, EvalSelection
    from vla_bench.runner import Selection, selected

    assert issubclass(EvalSelection, Selection)
    cfg = AblateConfig.from_dict({"dataset": str(toy_data), "eval": {"suite": TOY, "split": "main", "episodes_per_task": None,
                                                           "suite_args": {"num_episodes": 8},
                                                           "episode_range": "2:6"}})
    assert cfg.eval.suite_options == {"num_episodes": 8}
    _, _, episodes, _ = selected(Selection(**cfg.eval.selection()))
    assert [e.index for e in episodes] == [2, 3, 4, 5]
    with pytest.raises(VlaBenchError, match="both suite_args and suite_options"):
        AblateConfig.from_dict({"dataset": str(toy_data), "eval": {"suite_args": {}, "suite_options": {}}})
