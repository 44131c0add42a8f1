"""Floors (constant, mean-trajectory, blind) and held-out selection (--episode-range, --episode-range-per-task,
--episode-ids; a dataset's episode ids; the refusal of a policy's training episodes): on the toy suite with real
recordings, then on a real CALVIN recording with a tiny trained UD-VLA."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

from vla_bench import registry
from vla_bench.cli import main
from vla_bench.policy import BasePolicy, Session
from vla_bench.record import RecordConfig, dataset_source, record
from vla_bench.runner import EvalConfig, evaluate, select_episodes
from vla_bench.testing import ToyEnv, ToySuite
from vla_bench.suite import EnvConfig
from vla_bench.types import VlaBenchError

TOY = "vla_bench.testing:ToySuite"
EXPERT = "vla_bench.testing:ToyExpert"


@pytest.fixture(scope="module")
def toy_data(tmp_path_factory):
    """A real toy recording of episodes 0..5 (the scripted expert; every frame kept)."""
    out = tmp_path_factory.mktemp("toy") / "data"
    record(RecordConfig(suite=TOY, policy=EXPERT, out=str(out), episode_range="0:6", image_size=None,
                        keep="all", workers=0, progress=False))
    return out


def _frames(root):
    t = pq.read_table(root / "data/chunk-000/file-000.parquet").to_pydict()
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    return t, eps


def _run(results, name, policy, **kw):
    kw.setdefault("workers", 0)
    return evaluate(EvalConfig(suite=TOY, policy=policy, results_dir=str(results), run_name=name, progress=False,
                               **kw))


def _records(run):
    return [json.loads(x) for x in (run / "episodes.jsonl").read_text().splitlines()]


# ------------------------------------------------------------------------------------------ selection


def test_selection_by_range_ids_and_position_within_task():
    suite = ToySuite()
    every = suite.episodes("main")
    assert [e.index for e in select_episodes(suite, "main", episode_range="5:8")] == [5, 6, 7]
    assert [e.index for e in select_episodes(suite, "main", episode_range="17:")] == [17, 18, 19]
    picked = select_episodes(suite, "main", episode_ids=["ep012", "ep003"])
    assert [e.episode_id for e in picked] == ["ep003", "ep012"]  # the official order, whatever the list's
    assert all(e == every[e.index] for e in picked)                # ids, seeds, init states as listed
    per_task = select_episodes(suite, "main", episode_range_per_task="1:2")
    tasks = [e.task for e in every]
    assert per_task and len({e.task for e in per_task}) == len(per_task) == len(set(tasks))
    for e in per_task:  # each is the second official episode of its task
        assert [x.episode_id for x in every if x.task == e.task][1] == e.episode_id
    for bad, msg in (("5", "START:STOP"), ("8:5", "0 <= START < STOP"), ("a:b", "whole numbers"),
                     ("40:50", "holds no episode")):
        with pytest.raises(VlaBenchError, match=msg):
            select_episodes(suite, "main", episode_range=bad)
    with pytest.raises(VlaBenchError, match="unknown id.*ep999"):
        select_episodes(suite, "main", episode_ids=["ep001", "ep999"])


def test_selection_in_manifest_keeps_fingerprint_and_errors_are_one_line(tmp_path, capsys):
    full = _run(tmp_path, "full", EXPERT, episodes=2)
    part = _run(tmp_path, "part", EXPERT, episode_range="3:5", episode_ids=["ep004", "ep009"])
    mf, mp = (json.loads((r / "manifest.json").read_text()) for r in (full, part))
    assert mp["protocol_fingerprint"] == mf["protocol_fingerprint"]
    assert mp["selection"]["episode_range"] == "3:5" and mp["selection"]["episode_ids"] == ["ep004", "ep009"]
    assert [r["episode_id"] for r in _records(part)] == ["ep004"]
    assert mp["seeds"] == {"ep004": ToySuite().episodes("main")[4].seed}
    ids = tmp_path / "ids.txt"
    ids.write_text("# held out\nep007\nep008  # and this\n")
    rc = main(["eval", "--suite", TOY, "--policy", EXPERT, "--episode-ids", f"@{ids}", "--workers", "0",
               "--results-dir", str(tmp_path), "--run-name", "file", "--no-progress", "--no-report"])
    assert rc == 0 and [r["episode_id"] for r in _records(tmp_path / "file")] == ["ep007", "ep008"]
    capsys.readouterr()
    rc = main(["eval", "--suite", TOY, "--episode-range", "10-20", "--results-dir", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "START:STOP" in err and "Traceback" not in err


def test_record_keeps_episode_ids_and_fingerprint(toy_data):
    src = dataset_source(toy_data)
    assert src["episode_ids"] == [f"ep{i:03d}" for i in range(6)]
    assert src["protocol_fingerprint"] == ToySuite().protocol("main").fingerprint()
    assert (src["suite"], src["split"]) == ("toy", "main")
    info = json.loads((toy_data / "meta/info.json").read_text())
    assert info["total_episodes"] == 6 and info["codebase_version"] == "v3.0"
    _, eps = _frames(toy_data)
    assert eps["source_episode_id"] == src["episode_ids"]


# ------------------------------------------------------------------------------------------ floors


def test_list_names_the_floors(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in ("constant", "mean-trajectory", "blind"))


def _session(spec=None):
    spec = spec or ToySuite().episodes("main")[0]
    return Session.start(spec, ToyEnv.action_spec)


def test_constant_is_the_mean_or_the_quantile_midpoint(toy_data, tmp_path):
    from vla_bench.adapters.floors import ConstantPolicy
    from vla_bench.adapters.udvla.normalize import ActionNormalizer

    t, _ = _frames(toy_data)
    actions = np.asarray(t["action"], dtype=np.float64)
    s = _session()
    mean = ConstantPolicy(str(toy_data))
    mean.reset(s)
    a = mean.act(s, None)
    assert np.allclose(a[:2], actions.mean(0)[:2])
    assert a[2] in (-1.0, 1.0) and a[2] == (1.0 if actions[:, 2].mean() > 0 else -1.0)  # gripper binarised
    mid = ConstantPolicy(str(toy_data), stat="midpoint")
    norm = ActionNormalizer.fit(actions)
    m = mid.act(s, None)
    assert np.array_equal(m[:2], norm.unnormalize(np.zeros(3))[:2]) and m[2] == actions[:, 2].min()
    with pytest.raises(VlaBenchError, match="stat must be one of"):
        ConstantPolicy(str(toy_data), stat="median")
    with pytest.raises(VlaBenchError, match="not a recorded dataset"):
        ConstantPolicy(str(tmp_path))
    run = _run(tmp_path, "constant", "constant", policy_options={"data": str(toy_data)}, episode_range="6:9")
    m = json.loads((run / "manifest.json").read_text())
    assert all(r["error"] is None for r in _records(run)) and m["policy_built"]["floor"]
    from vla_bench.report import build_tables, load_runs

    notes = [n for tb in build_tables(load_runs([run])) for n in tb.notes]
    assert any("is a floor: one constant action" in n for n in notes)


def test_mean_trajectory_replays_the_time_indexed_mean_and_restarts_per_subtask(toy_data):
    from vla_bench.adapters.floors import MeanTrajectoryPolicy

    t, eps = _frames(toy_data)
    act, ep, sub = (np.asarray(t[k]) for k in ("action", "episode_index", "subtask_position"))
    chains = dict(zip(eps["episode_index"], eps["subtasks"]))
    seqs: dict[str, list] = {}
    for e in np.unique(ep):
        for k in np.unique(sub[ep == e]):
            seqs.setdefault(chains[e][k], []).append(act[(ep == e) & (sub == k)])
    pol = MeanTrajectoryPolicy(str(toy_data))
    task = max(seqs, key=lambda k: len(seqs[k]))
    expect0 = np.mean([s[0] for s in seqs[task]], axis=0)
    longest = max(len(s) for s in seqs[task])
    assert len(pol.table[task]) == longest and np.allclose(pol.table[task][0][:2], expect0[:2])
    spec = next(e for e in ToySuite().episodes("main") if e.subtasks[1] == task)
    s = _session(spec)
    env = ToyEnv(EnvConfig(cameras=()))
    obs = env.reset(spec)
    pol.reset(s)
    first = pol.act(s, obs)
    assert np.allclose(first[:2], pol.table[spec.subtasks[0]][0][:2])
    later = type(obs)(images={}, proprio=obs.proprio, instruction="", subtask=task, subtask_index=1, step=7)
    assert np.allclose(pol.act(s, later)[:2], expect0[:2])  # subtask 2 starts at its own t = 0
    past = type(obs)(images={}, proprio=obs.proprio, instruction="", subtask=task, subtask_index=1,
                     step=7 + longest)
    assert np.allclose(pol.act(s, past)[:2], 0.0)  # after the longest recorded sequence: the no-op
    unknown = type(obs)(images={}, proprio=obs.proprio, instruction="", subtask="nowhere", subtask_index=2, step=9)
    with pytest.raises(VlaBenchError, match="no recorded sequence of 'nowhere'"):
        pol.act(s, unknown)


class SeeingPolicy(BasePolicy):
    """Records every image it is shown (the blind control's inner policy in these tests)."""

    name = "seeing"
    seen: list = []

    def __init__(self, speed: float = 1.0):
        self.speed = speed

    def act(self, obs):
        SeeingPolicy.seen.append((obs.step, {k: np.array(v) for k, v in obs.images.items()}, obs.proprio.copy()))
        return np.array([self.speed, self.speed, 1.0])


@pytest.mark.parametrize("frame", ["first", "grey"])
def test_blind_shows_the_inner_policy_one_fixed_frame(tmp_path, frame):
    registry.register_policy("seeing", SeeingPolicy)
    SeeingPolicy.seen = []
    run = _run(tmp_path, f"blind-{frame}", "blind", episodes=1,
               policy_options={"inner": "seeing", "frame": frame, "speed": 0.5})
    assert _records(run)[0]["error"] is None
    seen = SeeingPolicy.seen
    assert len(seen) > 3 and len({tuple(p) for _, _, p in seen}) > 1  # the arm moved: proprio passes through
    first = seen[0][1]["top"]
    if frame == "grey":
        assert (first == 128).all()
    else:  # the real first frame (the toy draws the point where the agent is)
        env = ToyEnv(EnvConfig())
        assert np.array_equal(first, env.reset(ToySuite().episodes("main")[0]).images["top"])
    assert all(np.array_equal(img["top"], first) for _, img, _ in seen)
    m = json.loads((run / "manifest.json").read_text())
    assert m["policy_built"]["options"]["inner"] == "seeing" and m["policy_built"]["options"]["speed"] == 0.5
    assert "seeing with every camera image replaced" in m["policy_built"]["floor"]
    # the same policy with eyes: the frames change (so the test above could fail)
    SeeingPolicy.seen = []
    _run(tmp_path, f"seeing-{frame}", "seeing", episodes=1, policy_options={"speed": 0.5})
    assert any(not np.array_equal(img["top"], SeeingPolicy.seen[0][1]["top"]) for _, img, _ in SeeingPolicy.seen)


def test_blind_option_errors_are_one_line(tmp_path):
    for args, msg in ((["--policy-arg", "frame=first"], "inner=NAME"),
                      (["--policy-arg", "inner=random", "--policy-arg", "frame=black"], "frame must be one of"),
                      (["--policy-arg", "inner=random", "--policy-arg", "speed=2"], "has no option"),
                      (["--policy-arg", "inner=nonesuch"], "unknown policy 'nonesuch'")):
        p = subprocess.run([sys.executable, "-m", "vla_bench.cli", "eval", "--suite", TOY, "--policy", "blind",
                            *args, "--results-dir", str(tmp_path)], capture_output=True, text=True)
        assert p.returncode == 2 and msg in p.stderr and "Traceback" not in p.stderr, p.stderr


# ------------------------------------------------------------------------------------------ training episodes


class TrainedToy(BasePolicy):
    """A toy policy that says it was trained on a dataset's episodes (as a trained checkpoint does)."""

    name = "trained-toy"
    privileged = True
    cameras = ()

    def __init__(self, data: str, gain: float = 1.0):
        self.data, self.gain = data, gain

    @classmethod
    def training_episodes(cls, data: str):  # takes only the options it needs
        return dataset_source(data)

    def act(self, obs):
        d = obs.privileged["goal"] - obs.privileged["xy"]
        return np.concatenate([np.clip(d / 0.25, -1, 1), [1.0]])


def test_training_episodes_are_refused_or_a_deviation(toy_data, tmp_path, capsys):
    registry.register_policy("trained-toy", TrainedToy)
    opts = {"data": str(toy_data), "gain": 1.0}  # the hook is given only the options it takes
    with pytest.raises(VlaBenchError, match=r"2 of the 3 selected episodes are in the policy's training data.*"
                                            r"ep004, ep005.*--allow-train-episodes"):
        _run(tmp_path, "r", "trained-toy", policy_options=opts, episode_range="4:7")
    assert not (tmp_path / "r").exists()  # refused before the run starts
    with pytest.raises(VlaBenchError, match="1 of the 1 selected"):  # blind inherits its inner policy's data
        _run(tmp_path, "b", "blind", policy_options={"inner": "trained-toy", **opts}, episode_ids=["ep000"])
    held = _run(tmp_path, "held", "trained-toy", policy_options=opts, episode_range="6:9")
    assert not json.loads((held / "manifest.json").read_text())["deviations"]
    run = _run(tmp_path, "allowed", "trained-toy", policy_options=opts, episode_range="4:7",
               allow_train_episodes=True)
    devs = json.loads((run / "manifest.json").read_text())["deviations"]
    assert any("2 of 3 evaluated episodes were in the training data" in d for d in devs), devs
    run = _run(tmp_path, "allowed", "trained-toy", policy_options=opts, episode_range="4:9",
               allow_train_episodes=True)  # resumed wider: the count is over the whole run
    devs = json.loads((run / "manifest.json").read_text())["deviations"]
    assert sum("evaluated episodes were in the training data" in d for d in devs) == 1
    assert any("2 of 5 evaluated episodes" in d for d in devs), devs
    from vla_bench.report import build_tables, load_runs

    tables = build_tables(load_runs([run]))
    assert tables and all(any("2 of 5 evaluated episodes were in the training data" in n for n in tb.notes)
                          for tb in tables)
    capsys.readouterr()
    rc = main(["eval", "--suite", TOY, "--policy", "trained-toy", "--policy-arg", f"data={toy_data}",
               "--episodes", "2", "--results-dir", str(tmp_path), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "--allow-train-episodes" in err


# ------------------------------------------------------------------------------------------ real CALVIN


@pytest.mark.calvin
@pytest.mark.udvla
@pytest.mark.slow
def test_calvin_recording_checkpoint_refuses_its_episodes_and_floors_pair(tmp_path, capsys):
    """A real CALVIN recording of the first two open_drawer sequences (their first subtask), a tiny UD-VLA trained
    on it: the checkpoint names its episodes, eval refuses them (one line) and runs the held-out third one; the
    floors run on it and pair."""
    pytest.importorskip("pybullet")
    pytest.importorskip("torch")
    from vla_bench import compare
    from vla_bench.adapters.udvla.train_udvla import TrainConfig, train

    from vla_bench.registry import make_suite

    calvin = dict(suite="calvin", split="D_D", suite_options={"chain_length": 1}, tasks=["open_drawer"])
    drawer = [e.episode_id for e in make_suite("calvin").episodes("D_D") if e.task == "open_drawer"][:3]
    data = tmp_path / "data"
    record(RecordConfig(**calvin, policy="calvin-expert", out=str(data), episode_range_per_task="0:2",
                        image_size=32, workers=0, progress=False))
    src = dataset_source(data)
    assert src["episode_ids"] == drawer[:2]
    ck = tmp_path / "ck"
    small = {"grids": [4, 2], "vq_steps": 5, "vq_batch": 8, "hidden_size": 32, "layers": 1, "heads": 2,
             "kv_heads": 1, "intermediate_size": 64, "batch_size": 2, "warmup": 1, "checkpoint_every": 2,
             "fast_vocab": 128, "threads": 1, "steps": 2}
    train(TrainConfig(**small), str(data), ck, progress=False, log=lambda m: None)
    meta = json.loads((ck / "udvla.json").read_text())
    assert meta["policy"]["training_data"]["episode_ids"] == drawer[:2]
    assert meta["policy"]["training_data"]["protocol_fingerprint"] == src["protocol_fingerprint"]

    capsys.readouterr()
    rc = main(["eval", "--suite", "calvin", "--split", "D_D", "--suite-arg", "chain_length=1", "--policy", "udvla",
               "--policy-arg", f"checkpoint={ck}", "--task", "open_drawer", "--episode-range-per-task", "1:3",
               "--results-dir", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "1 of the 2 selected episodes" in err and drawer[1] in err

    held = {"episode_range_per_task": "2:3", "workers": 0, "progress": False, "results_dir": str(tmp_path / "r")}
    runs = {}
    for name, policy, opts in (("blind", "blind", {"inner": "udvla", "checkpoint": str(ck), "steps": 2}),
                               ("constant", "constant", {"data": str(data), "stat": "midpoint"}),
                               ("mean", "mean-trajectory", {"data": str(data)})):
        runs[name] = evaluate(EvalConfig(**calvin, policy=policy, policy_options=opts, run_name=name, **held))
        rec = _records(runs[name])
        man = json.loads((runs[name] / "manifest.json").read_text())
        assert [r["episode_id"] for r in rec] == drawer[2:] and rec[0]["error"] is None, rec
        assert rec[0]["steps"] > 0 and not [d for d in man["deviations"] if "training data" in d]
    c = compare.compare_paths(str(runs["constant"]), str(runs["blind"]))
    assert len(c.shared) == 1


def test_floors_give_the_same_episodes_with_one_or_two_workers(toy_data, tmp_path):
    """Results do not depend on how they were computed: in this process vs two worker processes."""
    looks = "vla_bench.testing:ImageChunks"
    cases = [("constant", {"data": str(toy_data)}), ("mean-trajectory", {"data": str(toy_data)}),
             ("blind", {"inner": looks, "chunk": 3}), ("blind", {"inner": looks, "chunk": 3, "frame": "grey"})]
    outcomes = []
    for i, (policy, opts) in enumerate(cases):
        got = []
        for workers in (0, 2):
            run = _run(tmp_path, f"{i}-{workers}", policy, policy_options=opts, episode_range="6:10",
                       workers=workers)
            got.append([(r["episode_id"], r["steps"], r["subtasks_completed"], r["metrics"]["final_xy"])
                        for r in sorted(_records(run), key=lambda r: r["index"])])
        assert got[0] == got[1] and len(got[0]) == 4 and all(r[1] > 0 for r in got[0])
        outcomes.append(got[0])
    assert outcomes[2] != outcomes[3]  # the first frame and grey are different inputs: the test can fail
