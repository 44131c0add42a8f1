"""The typed manifest (issue #30): manifest.json read and written through ``store.Manifest``."""
import json

import pytest

from vla_bench.report import load_runs
from vla_bench.runner import EvalConfig, evaluate
from vla_bench.store import Manifest, RunStore, read_manifest
from vla_bench.types import EpisodeResult, VlaBenchError

from conftest import EXPERT, TOY


def run(results_dir, **kw):
    args = dict(suite=TOY, policy=EXPERT, results_dir=str(results_dir), run_name="r", progress=False, workers=0,
                episodes=4)
    args.update(kw)
    return evaluate(EvalConfig(**args))


def test_a_real_run_manifest_round_trips(results_dir):
    d = run(results_dir, label="mine")
    run(results_dir, label="mine", episodes_per_task=1, stop_when=("above:0.99",))  # resumed: a second session
    raw = json.loads((d / "manifest.json").read_text())
    assert len(raw["sessions"]) == 2 and {"policy_built", "early_stop", "selections"} <= set(raw)
    m = Manifest.from_dict(raw)
    assert m.to_dict() == raw and list(m.to_dict()) == list(Manifest.from_dict(m.to_dict()).to_dict())
    assert read_manifest(d / "manifest.json") == m
    assert m.suite == "toy" and m.suite_ref == TOY and m.label == "mine" and m.extra == {}
    assert m.policy_built["class"] == "ToyExpert" and m.early_stop["rules"] == ["above:0.99"]
    assert load_runs([d])[0].manifest == m


def test_a_missing_required_key_names_the_file_and_the_key(results_dir):
    d = run(results_dir)
    path = d / "manifest.json"
    raw = json.loads(path.read_text())
    del raw["split"]
    path.write_text(json.dumps(raw))
    with pytest.raises(VlaBenchError, match=r"manifest\.json is damaged: manifest has no 'split'") as exc:
        read_manifest(path)
    assert str(path) in str(exc.value)
    with pytest.raises(VlaBenchError, match="no 'policy'"):
        Manifest.from_dict({"suite": "s", "split": "x"})
    path.write_text('{"suite": "toy", ')
    with pytest.raises(VlaBenchError, match="is damaged: not valid JSON"):
        read_manifest(path)


def test_unknown_keys_survive_and_older_manifests_get_defaults(tmp_path):
    old = {"suite": "toy", "split": "main", "policy": "p", "from_the_future": {"x": [1, 2]}}
    m = Manifest.from_dict(old)
    assert m.extra == {"from_the_future": {"x": [1, 2]}}
    assert m.deviations == [] and m.protocol == {} and m.protocol_fingerprint is None and m.label is None
    assert m.to_dict()["from_the_future"] == {"x": [1, 2]}
    store = RunStore.open(tmp_path / "r", old)  # written back, resumed, the unknown key is still there
    store.append(EpisodeResult("e0", 0, "t", True))
    store.add_warning("a note")
    store.close()
    RunStore.open(tmp_path / "r", old).close()
    raw = json.loads((tmp_path / "r" / "manifest.json").read_text())
    assert raw["from_the_future"] == {"x": [1, 2]} and raw["warnings"] == ["a note"]
    assert Manifest.from_dict(raw).to_dict() == raw
