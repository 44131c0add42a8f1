"""The training recipe in miniature, end to end: record 2 CALVIN expert episodes at 32 px, fit the normaliser,
FAST and the VQ, train the UD-VLA backbone a few steps (and resume), load the checkpoint as
``--policy udvla --policy-arg checkpoint=DIR`` and run one episode through the runner."""
from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("pyarrow")
torch = pytest.importorskip("torch")

pytestmark = [pytest.mark.udvla]

from vla_bench.adapters.udvla.train_udvla import TrainConfig, lr_at, train


def test_config_yaml_and_schedule(tmp_path):
    p = tmp_path / "cfg.yaml"
    p.write_text("steps: 100\nwarmup: 10\nlr: 0.001\nmin_lr: 0.0\ngrids: [4, 2]\n")
    cfg = TrainConfig.from_yaml(str(p), {"batch_size": "4"})
    assert cfg.steps == 100 and cfg.grids == [4, 2] and cfg.batch_size == 4
    assert lr_at(0, cfg) == pytest.approx(1e-4) and lr_at(9, cfg) == pytest.approx(1e-3)
    assert lr_at(55, cfg) == pytest.approx(5e-4, rel=0.02) and lr_at(100, cfg) == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(Exception, match="unknown field"):
        TrainConfig.from_yaml(None, {"stepz": 1})


@pytest.mark.calvin
@pytest.mark.slow
def test_record_train_load_evaluate(tmp_path):
    pytest.importorskip("pybullet")
    from vla_bench.record import RecordConfig, record
    from vla_bench.runner import EvalConfig, evaluate

    data = tmp_path / "data"
    record(RecordConfig(suite="calvin", policy="calvin-expert", out=str(data), split="D_D", episodes=2,
                        tasks=["open_drawer"], image_size=32, progress=False))
    ck = tmp_path / "ck"
    small = {"grids": [4, 2], "vq_steps": 20, "vq_batch": 16, "hidden_size": 32, "layers": 2, "heads": 2,
             "kv_heads": 1, "intermediate_size": 64, "batch_size": 4, "warmup": 2, "checkpoint_every": 2,
             "fast_vocab": 128, "threads": 1}
    train(TrainConfig(**small, steps=3), str(data), ck, progress=False, log=lambda m: None)
    assert (ck / "udvla.json").exists() and (ck / "loss.png").exists()
    train(TrainConfig(**small, steps=5), str(data), ck, progress=False, log=lambda m: None)  # resumes at 3
    st = torch.load(ck / "train_state.pt", weights_only=False)
    assert st["step"] == 5 and len(st["losses"]) == 5 and np.isfinite(st["losses"]).all()
    meta = json.loads((ck / "udvla.json").read_text())
    assert meta["policy"]["trained_steps"] == 5 and meta["vq"]["kind"] == "tiny"
    with pytest.raises(Exception, match="another config"):
        train(TrainConfig(**{**small, "hidden_size": 64}, steps=6), str(data), ck, progress=False, log=lambda m: None)

    run = evaluate(EvalConfig(suite="calvin", split="D_D", policy="udvla", episodes=1, tasks=["open_drawer"],
                              policy_options={"checkpoint": str(ck), "steps": 2}, workers=0, progress=False,
                              results_dir=str(tmp_path / "results"), run_name="udvla",
                              allow_train_episodes=True))  # the recorded episode: allowed, and a deviation
    rec = [json.loads(x) for x in (run / "episodes.jsonl").read_text().splitlines()]
    assert len(rec) == 1 and rec[0]["error"] is None and rec[0]["steps"] > 0
    man = json.loads((run / "manifest.json").read_text())
    assert man["policy_built"]["class"] == "UDVLAPolicy"
    assert any("1 of 1 evaluated episodes were in the training data" in d for d in man["deviations"])

    from vla_bench.adapters.udvla.train_report import evaluate_bundle, heldout_table

    rows = heldout_table(str(data), [str(run)])
    assert [r["episodes"] for r in rows] == ["all", "unseen"] and rows[0]["n"] == 1
    rep = evaluate_bundle(str(data), str(ck), samples=2, steps=2, speed_calls=1, png=str(tmp_path / "f.png"))
    assert set(rep["decoding"]) == {"jd3p", "ar", "id", "jacobi"} and (tmp_path / "f.png").exists()
    assert rep["future_mse"]["pred"] >= 0
