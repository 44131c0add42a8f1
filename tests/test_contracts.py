"""One contract check for every registered suite (``vla_bench.testing.check_suite`` / ``check_env``), and the
suite-declared report: a fourth suite gets its table, reference rows and deviations with no core change."""
import json
import subprocess
import sys

import imageio.v2 as imageio
import pytest

from vla_bench import registry
from vla_bench.cli import main
from vla_bench.report import build_tables, load_runs, to_json, to_markdown
from vla_bench.runner import EvalConfig, evaluate
from vla_bench.suite import Column, EnvConfig, ReportLayout, Table
from vla_bench.testing import SIMULATOR_MODULES, ToyExpert, ToySuite, check_env, check_suite

BUILTIN = ["calvin", "libero", "simpler", "vla_bench.testing:ToySuite"]
CONTROL_HZ = {"calvin": 30, "libero": 20, "simpler": 5}


@pytest.mark.parametrize("name", BUILTIN)
def test_suite_contract(name):
    suite = registry.make_suite(name)
    for split in suite.splits()[:2]:
        check_suite(suite, split)


@pytest.mark.parametrize("name", ["calvin", "libero", "simpler"])
def test_listing_and_protocol_import_no_simulator(name):
    code = ("import sys; from vla_bench import registry; s = registry.make_suite(%r); s.episodes(s.default_split); "
            "s.protocol(s.default_split); import vla_bench.report, vla_bench.suites.%s.expert; "
            "print(sorted(m for m in %r if m in sys.modules))" % (name, name, SIMULATOR_MODULES))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "[]"


@pytest.mark.parametrize("name", sorted(CONTROL_HZ))
def test_typed_protocol_rates(name):
    suite = registry.make_suite(name)
    proto = suite.protocol(suite.default_split)
    assert proto.control_hz == CONTROL_HZ[name]
    assert proto.reset_policy_each_subtask is (name == "calvin")
    eps = suite.episodes(suite.default_split)
    assert all(proto.max_steps[e.task] == e.max_steps for e in eps[:50])


@pytest.mark.slow
@pytest.mark.parametrize("name", ["calvin", "libero", "simpler"])
def test_env_contract_on_the_real_simulator(name):
    suite = registry.make_suite(name)
    eps = check_suite(suite, max_episodes=1)
    env = suite.make_env(EnvConfig(cameras=(), privileged=True) if name != "simpler" else EnvConfig())
    try:
        check_env(env, eps, steps=2)
    finally:
        env.close()


def test_toy_env_contract():
    suite = ToySuite(num_episodes=3)
    check_env(suite.make_env(EnvConfig()), check_suite(suite))


class FourthSuite(ToySuite):
    """A suite the core has never heard of, declaring its own report and published rows."""

    name = "fourth"
    report = None  # set per test (the reference CSV lives in tmp_path)

    def protocol(self, split):
        from dataclasses import replace

        return replace(super().protocol(split), suite="fourth", deviations=("chain=3 (official 4)",),
                       warnings=("toy numbers: not comparable to anything",))

    def episodes(self, split):
        from dataclasses import replace

        return [replace(e, suite="fourth") for e in super().episodes(split)]


def test_a_fourth_suite_gets_its_table_reference_and_deviations(tmp_path, monkeypatch):
    ref = tmp_path / "fourth.csv"
    ref.write_text("method,first,avg\nPaperBot,0.5,1.25\n")
    FourthSuite.report = ReportLayout(
        tables=(Table("fourth", "Fourth: chains", reference=True, split_column="Split", columns=(
            Column("1", "chain:1", pct=False, reference="first"), Column("Avg. Len.", "avg_len", reference="avg"),
            Column("N", "n"))),
            Table("fourth_per_subtask", "Fourth: per subtask", kind="per_subtask")),
        reference_csv=str(ref), chain_length=3, split_titles={"main": "Main"})
    monkeypatch.setattr(sys.modules[__name__], "FourthSuite", FourthSuite)
    run = evaluate(EvalConfig(suite=f"{__name__}:FourthSuite", policy="vla_bench.testing:ToyExpert",
                              suite_options={"num_episodes": 4}, workers=0, results_dir=str(tmp_path),
                              progress=False))
    tables = build_tables(load_runs([run]), reference=True)
    main_t = tables[0].frame
    assert list(main_t.columns) == ["Method", "Split", "1", "Avg. Len.", "N"]
    assert main_t.iloc[0]["Split"] == "Main" and main_t.iloc[0]["Avg. Len."].startswith("3.00")
    assert main_t.iloc[1]["Method"] == "PaperBot (paper)" and main_t.iloc[1]["Avg. Len."] == "1.25"
    md = to_markdown(tables)
    assert "chain=3 (official 4)" in md and "toy numbers: not comparable" in md
    data = json.loads(to_json(tables))
    cell = data["fourth"]["data"][0]["1"]
    assert cell["value"] == 1.0 and cell["n"] == 4 and cell["successes"] == 4 and 0 < cell["lo"] < 1


def test_videos_use_the_protocol_rate_and_manifest_records_the_policy_as_built(tmp_path):
    run = evaluate(EvalConfig(suite="vla_bench.testing:ToySuite", policy="vla_bench.testing:ToyExpert",
                              suite_options={"num_episodes": 2}, policy_options={"chunk": 2}, workers=1,
                              video=True, results_dir=str(tmp_path), progress=False))
    videos = sorted((run / "videos").glob("*.mp4"))
    assert len(videos) == 2
    with imageio.get_reader(videos[0], format="FFMPEG") as reader:
        assert reader.get_meta_data()["fps"] == 10  # ToySuite's control_hz
    manifest = json.loads((run / "manifest.json").read_text())
    built = manifest["policy_built"]
    assert built["class"] == "ToyExpert" and built["options"] == {"fail_every": 0, "chunk": 2, "sleep": 0.0}
    assert manifest["protocol"]["control_hz"] == 10


class SmallImages(ToyExpert):
    image_size = 8


def test_a_policy_image_size_is_recorded_as_a_deviation(tmp_path, monkeypatch):
    monkeypatch.setattr(sys.modules[__name__], "SmallImages", SmallImages)
    run = evaluate(EvalConfig(suite="vla_bench.testing:ToySuite", policy=f"{__name__}:SmallImages",
                              suite_options={"num_episodes": 1}, workers=0, results_dir=str(tmp_path),
                              progress=False))
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["policy_built"]["image_size"] == 8
    assert any(d.startswith("image_size=8") for d in manifest["deviations"])
    assert main(["report", str(run)]) == 0


def test_secrets_never_reach_the_manifest(tmp_path, monkeypatch, capsys):
    class Keyed(ToyExpert):
        def __init__(self, api_key: str = "", chunk: int = 1):
            super().__init__(chunk=chunk)

    monkeypatch.setattr(sys.modules[__name__], "Keyed", Keyed, raising=False)
    monkeypatch.setattr(sys, "argv", ["vla-bench", "eval", "--policy-arg", "api_key=0123"])
    opts = registry.parse_options(["api_key=0123", "seed=007", "n=3"])
    assert opts == {"api_key": "0123", "seed": "007", "n": 3}
    run = evaluate(EvalConfig(suite="vla_bench.testing:ToySuite", policy=f"{__name__}:Keyed",
                              suite_options={"num_episodes": 1}, policy_options={"api_key": "0123"}, workers=0,
                              results_dir=str(tmp_path), progress=False))
    text = (run / "manifest.json").read_text()
    assert "0123" not in text and "<set>" in text


def test_malformed_list_option_is_an_error():
    from vla_bench.types import VlaBenchError

    with pytest.raises(VlaBenchError, match="not a valid list"):
        registry.parse_options(["seed=[1,2"])


class OldSuite:
    """A suite written before suites declared their report and packages."""

    name, default_split = "old", "main"

    def splits(self):
        return ["main"]


def test_a_suite_missing_contract_members_is_refused_clearly(monkeypatch):
    from vla_bench.types import VlaBenchError

    monkeypatch.setattr(sys.modules[__name__], "OldSuite", OldSuite)
    with pytest.raises(VlaBenchError, match="lacks report, packages, tasks, episodes, protocol, make_env, options"):
        registry.make_suite(f"{__name__}:OldSuite")
