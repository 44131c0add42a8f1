"""LIBERO-PRO's perturbation splits (real LIBERO files and rollouts) and the generic robustness table."""
from __future__ import annotations

import importlib.util
import json

import numpy as np
import pandas as pd
import pytest

# find_spec, not importorskip: importing robosuite before the suite's set-up would write /tmp/robosuite.log
if importlib.util.find_spec("robosuite") is None or importlib.util.find_spec("libero") is None:
    pytest.skip("LIBERO is not installed (pip install -e '.[libero]')", allow_module_level=True)
pytestmark = pytest.mark.libero

from vla_bench.cli import main  # noqa: E402
from vla_bench.compare import robustness_paths  # noqa: E402
from vla_bench.episode import Job, run_episode  # noqa: E402
from vla_bench.policy import BasePolicy  # noqa: E402
from vla_bench.registry import make_suite  # noqa: E402
from vla_bench.report import reference_path  # noqa: E402
from vla_bench.store import RunStore  # noqa: E402
from vla_bench.suite import EnvConfig  # noqa: E402
from vla_bench.suites.libero import tasks as T  # noqa: E402
from vla_bench.types import EpisodeResult, VlaBenchError  # noqa: E402

LIMITS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520}


@pytest.fixture(scope="module")
def suite():
    return make_suite("libero")


# ------------------------------------------------------------------------------------------ listing (no simulator)

def test_sixteen_perturbation_splits_with_their_own_files(suite):
    pro = [s for s in suite.splits() if T.family(s)]
    assert pro == [f"{b}_{f}" for b in LIMITS for f in ("object", "swap", "lan", "task")]
    for split in pro:
        base = T.base_split(split)
        eps = suite.episodes(split)
        assert len(eps) == 500 and {e.max_steps for e in eps} == {LIMITS[base]} and {e.seed for e in eps} == {0}
        assert suite.tasks(split) == suite.tasks(base)  # same tasks, same order: episode ids line up
        assert [e.episode_id for e in eps] == [e.episode_id for e in suite.episodes(base)]
        info = T.task(split, 3)
        assert info.bddl_file.parent.name == split and info.init_states_file.parent.name == split
        assert T.init_states(split, 3).shape == T.init_states(base, 3).shape
        c = suite.protocol(split).constants
        assert c["base_split"] == base and c["perturbation"] == T.family(split)
        assert c["max_steps"] == LIMITS[base] and c["num_steps_wait"] == 10 and c["env_seed"] == 0
        assert set(c["init_state_digests"]) == set(suite.tasks(split))
    # the standard splits keep their protocol constants (and fingerprints)
    assert "perturbation" not in suite.protocol("libero_spatial").constants
    fps = {suite.protocol(s).fingerprint() for s in pro + list(LIMITS)}
    assert len(fps) == len(pro) + 4


def test_lan_changes_only_the_instruction_and_task_changes_the_goal(suite):
    def body(path):
        return [ln.strip() for ln in path.read_text().splitlines() if ln.strip() and ":language" not in ln]

    for base in LIMITS:
        for t, lt, tt in zip(T.task_list(base), T.task_list(f"{base}_lan"), T.task_list(f"{base}_task")):
            assert body(t.bddl_file) == body(lt.bddl_file)  # _lan: the BDDL differs in its language line only
            assert lt.language == T.bddl_language(lt.bddl_file) != t.language
            assert body(t.bddl_file) != body(tt.bddl_file) and tt.language != t.language
        # _object and _swap keep the base split's instruction
        assert suite.instructions(f"{base}_object") == suite.instructions(base) == suite.instructions(f"{base}_swap")
    assert suite.instructions("libero_spatial_lan")[0] == \
        "lift the black bowl between the plate and ramekin and set it on the plate"


def test_list_groups_the_splits_with_counts(capsys):
    assert main(["list", "libero"]) == 0
    out = capsys.readouterr().out
    assert "standard (5 splits, 6500 episodes):" in out
    for fam in ("_object", "_swap", "_lan", "_task"):
        assert f"({fam}) (4 splits, 2000 episodes):" in out
    assert "  libero_goal_swap" in out and "500 episodes, 10 tasks" in out


def test_report_gives_a_perturbed_run_its_column(tmp_path):
    from vla_bench.report import build_tables, load_runs

    base = _fake_run(tmp_path / "b", "libero_spatial", [1, 1, 1, 0])
    lan = _fake_run(tmp_path / "l", "libero_spatial_lan", [1, 0, 0, 0])
    t = build_tables(load_runs([base, lan]))[0].frame
    assert t.iloc[0]["Spatial"].startswith("75.0%") and t.iloc[0]["Spatial (Sem)"].startswith("25.0%")
    assert "Spatial (Pos)" not in t  # nobody ran it


def test_published_rows_add_up_to_the_leaderboard_totals():
    df = pd.read_csv(reference_path("libero_pro.csv"))
    assert list(df.columns) == ["method", "split", "success", "source"]
    board = df[df.source.str.contains("Leaderboard")]
    totals = {"OpenVLA": 0.52, "Pi0": 0.44, "Pi0.5": 0.53, "MolmoAct": 0.41, "NORA": 0.40, "x-VLA": 0.46}
    for method, total in totals.items():
        mean = board[board.method == method].success.mean()
        if method == "NORA":  # printed 0.40; its 16 cells average 0.392 (transcribed as printed)
            assert round(mean, 2) == 0.39
        else:
            assert round(mean, 2) == total, method
    assert df[(df.method == "OpenVLA") & (df.split == "libero_spatial")].success.item() == 0.95


# ------------------------------------------------------------------------------------------ real rollouts

class _Recorder(BasePolicy):
    cameras = ()

    def __init__(self):
        self.seen = []

    def act(self, obs):
        self.seen.append(obs.instruction)
        return np.array([0, 0, 0, 0, 0, 0, -1.0])


@pytest.mark.parametrize("split", ["libero_spatial_object", "libero_spatial_swap", "libero_object_task",
                                   "libero_spatial_lan"])
def test_each_family_builds_and_rolls_out(suite, split):
    import dataclasses

    spec = dataclasses.replace(suite.episodes(split)[1], max_steps=5)  # task 0, init state 1
    base_spec = suite.episodes(T.base_split(split))[1]
    env = suite.make_env(EnvConfig(cameras=(), privileged=True))
    policy = _Recorder()
    try:
        res = run_episode(env, policy, spec, Job("libero", {}, "recorder", {}))
        assert res.error is None and res.steps == 5 and not res.success
        assert policy.seen == [spec.instructions[0]] * 5  # what the policy was told
        goal = env._privileged()["goal"]
        bddl_line = env._env.language_instruction  # LIBERO's ControlEnv: what LIBERO-PRO's runner prompts with
        obj_state = env._env.env.sim.data.qpos.copy()
        env.reset(base_spec)
        base_goal = env._privileged()["goal"]
        assert not np.allclose(obj_state, env._env.env.sim.data.qpos)  # another scene / init state
    finally:
        env.close()
    if split.endswith("_lan"):
        assert spec.instructions[0] != base_spec.instructions[0]  # the paraphrase reached the policy
        assert goal == base_goal  # ... and success is the base task's predicate
    if split.endswith(("_lan", "_task")):
        assert spec.instructions[0] == bddl_line
    if split.endswith("_task"):
        assert goal != base_goal
    if split.endswith(("_object", "_swap")):
        assert spec.instructions == base_spec.instructions


# ------------------------------------------------------------------------------------------ robustness table

def _fake_run(root, split, successes, digest="d0", policy="p", options=None):
    store = RunStore.open(root, {
        "suite": "libero", "split": split, "policy": policy, "suite_options": options or {},
        "policy_config": {"name": policy, "options": {}}, "protocol_fingerprint": f"fp-{split}-{digest}",
        "protocol": {"constants": {"init_state_digests": {"task0": digest, "task1": digest}}},
        "deviations": [], "episodes_requested": len(successes)})
    for i, s in enumerate(successes):
        store.append(EpisodeResult(f"t{i // 10:02d}_e{i % 10:02d}", i, f"task{i // 10}", bool(s)))
    store.close()
    return root


def test_robustness_table_paired_and_unpaired(tmp_path, capsys):
    base = _fake_run(tmp_path / "base", "libero_spatial", [1] * 18 + [0] * 2)
    # same init states (digest): paired; 12 of 20 succeed, 6 successes lost, none gained
    same = _fake_run(tmp_path / "lan", "libero_spatial_lan", [1] * 12 + [0] * 8)
    other = _fake_run(tmp_path / "swap", "libero_spatial_swap", [0] * 16 + [1] * 4, digest="d1")
    r = robustness_paths(base, [same, other])
    lan, swap = r.rows
    assert r.base_stats["rate"] == 0.9
    assert lan["pairing"] == "paired" and lan["episodes_paired"] == 20 and lan["rate"] == 0.6
    assert lan["base_only"] == 6 and lan["perturbed_only"] == 0 and lan["test"] == "mcnemar-exact"
    assert lan["drop"] == pytest.approx(0.3) and 0 < lan["drop_ci"][0] < 0.3 < lan["drop_ci"][1]
    assert lan["p_value"] == pytest.approx(0.03125)  # 2 * P(X = 0), X ~ Bin(6, 1/2)
    assert swap["pairing"] == "unpaired" and swap["episodes_paired"] == 0 and swap["test"] == "fisher-exact"
    assert swap["drop"] == pytest.approx(0.7) and swap["drop_ci"][0] > 0.4
    # the paired interval is narrower than the unpaired one for the same counts
    unp = _fake_run(tmp_path / "lan2", "libero_spatial_lan", [1] * 12 + [0] * 8, digest="d2")
    u = robustness_paths(base, [unp]).rows[0]
    assert u["pairing"] == "unpaired" and u["drop"] == pytest.approx(0.3)
    assert lan["drop_ci"][1] - lan["drop_ci"][0] < u["drop_ci"][1] - u["drop_ci"][0]

    assert main(["robustness", str(base), str(same), str(other), "--out", str(tmp_path / "out")]) == 0
    md = capsys.readouterr().out
    assert "libero_spatial (base)" in md and "paired (20 episodes)" in md and "unpaired" in md
    assert "Spatial (Sem)" in md and "+30.0" in md
    assert "Published success" in md and "OpenVLA" in md  # LIBERO-PRO's rows for these splits
    data = json.loads((tmp_path / "out" / "robustness.json").read_text())
    assert data["kind"] == "robustness" and len(data["perturbed"]) == 2
    assert {x["split"] for x in data["reference"]} == {"libero_spatial", "libero_spatial_lan", "libero_spatial_swap"}


def test_robustness_refuses_other_policies_and_options(tmp_path):
    base = _fake_run(tmp_path / "base", "libero_spatial", [1, 0])
    with pytest.raises(VlaBenchError, match="one policy"):
        robustness_paths(base, [_fake_run(tmp_path / "q", "libero_spatial_lan", [1, 0], policy="q")])
    with pytest.raises(VlaBenchError, match="suite_options differ"):
        robustness_paths(base, [_fake_run(tmp_path / "o", "libero_spatial_lan", [1, 0], options={"env_seed": 7})])
