"""The LeRobot loop (#28) with LeRobot's own code: a fresh `vla-bench record` CALVIN recording is read by
``LeRobotDataset``, cut by ``delete_episodes`` / ``split_dataset`` (image stats kept), trained on by a 20-step
``lerobot-train`` of a tiny ACT, and that checkpoint is evaluated by ``--policy lerobot`` through the harness.

LeRobot 0.4.4 pins torch<2.11, so it lives in .venv-lerobot (``make test-lerobot`` builds it once; docs/lerobot.md):
these tests run under .venv (CALVIN, `vla-bench record` and `eval`) and run LeRobot in subprocesses of
.venv-lerobot/bin/python; without that venv they are skipped."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
LR_VENV = REPO / ".venv-lerobot"
LR_PY = LR_VENV / "bin" / "python"
TRAIN_STEPS = 20
TASKS = ["open_drawer", "move_slider_left", "turn_on_led"]   # articulated: the expert solves each in ~40 steps

pytestmark = [
    pytest.mark.skipif(not LR_PY.exists(), reason=".venv-lerobot is absent: `make test-lerobot` builds it "
                                                  "(LeRobot 0.4.4 with torch 2.10; docs/lerobot.md)"),
    pytest.mark.calvin,
]


def lr_env(tmp: Path) -> dict[str, str]:
    """No hub (nothing is downloaded: a missing local file fails instead), no wandb, one torch thread each."""
    return {**os.environ, "HF_HUB_OFFLINE": "1", "HF_LEROBOT_HOME": str(tmp / "hf-lerobot"), "WANDB_MODE": "disabled",
            "OMP_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false"}


def run_lerobot(code: str, tmp: Path, timeout: int = 600, **args):
    """Runs ``code`` under .venv-lerobot with ``ARGS`` (this call's keyword arguments) and returns the JSON it
    prints last (``emit(obj)``)."""
    prelude = ("import json, sys\nARGS = json.loads(sys.argv[1])\n"
               "def emit(obj):\n    print('@@RESULT@@' + json.dumps(obj), flush=True)\n")
    out = subprocess.run([str(LR_PY), "-c", prelude + textwrap.dedent(code), json.dumps(args)], capture_output=True,
                         text=True, timeout=timeout, env=lr_env(tmp), cwd=tmp)
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("@@RESULT@@")]
    assert out.returncode == 0 and lines, f"rc={out.returncode}\n{out.stdout[-3000:]}\n{out.stderr[-5000:]}"
    return json.loads(lines[-1][len("@@RESULT@@"):])


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("lerobot")


@pytest.fixture(scope="module")
def recording(work) -> Path:
    """One episode of each of three articulated tasks, first subtask only, 32x32 images (about 40 s)."""
    pytest.importorskip("pybullet")
    from vla_bench.record import RecordConfig, record

    out = work / "calvin-rec"
    info = record(RecordConfig(suite="calvin", split="D_D", suite_options={"chain_length": 1}, tasks=TASKS,
                               episodes_per_task=1, policy="calvin-expert", out=str(out), image_size=32,
                               progress=False))
    assert info["total_episodes"] == 3, info
    return out


@pytest.fixture(scope="module")
def checkpoint(work, recording) -> Path:
    """A 20-step `lerobot-train` of a tiny ACT on the recording (CPU, about 45 s); its output folder."""
    out = work / "train-act"
    cmd = [str(LR_VENV / "bin" / "lerobot-train"), "--dataset.repo_id=local/calvin-rec", f"--dataset.root={recording}",
           "--dataset.video_backend=pyav",  # torchcodec needs the system's FFmpeg libraries; PyAV ships its own
           "--policy.type=act", "--policy.device=cpu", "--policy.push_to_hub=false",
           "--policy.pretrained_backbone_weights=null",  # no ImageNet download
           "--policy.dim_model=32", "--policy.n_heads=2", "--policy.dim_feedforward=64", "--policy.n_encoder_layers=1",
           "--policy.n_decoder_layers=1", "--policy.latent_dim=8", "--policy.chunk_size=10",
           "--policy.n_action_steps=10", f"--steps={TRAIN_STEPS}", "--batch_size=4", "--num_workers=0",
           f"--save_freq={TRAIN_STEPS}", "--log_freq=5", "--eval_freq=0", "--wandb.enable=false", f"--output_dir={out}"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=lr_env(work), cwd=work)
    log = res.stdout + res.stderr
    (work / "train.log").write_text(log)
    assert res.returncode == 0, log[-6000:]
    assert f"step:{TRAIN_STEPS} " in log, log[-3000:]
    return out


def _staged(recording: Path, episode_id: str) -> dict[str, np.ndarray]:
    with np.load(recording / ".record" / "staged" / f"{episode_id}.npz") as z:
        return {k: z[k] for k in z.files}


def test_lerobot_dataset_loads_a_fresh_recording(recording, work):
    got = run_lerobot("""
        import numpy as np
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
        ds = LeRobotDataset("local/calvin-rec", root=ARGS["root"], video_backend="pyav")
        eps = ds.meta.episodes
        items = {}
        for e in range(ds.meta.total_episodes):  # the first and the last frame of every episode
            for i in (eps[e]["dataset_from_index"], eps[e]["dataset_to_index"] - 1):
                it = ds[i]
                items[str(i)] = {k: (v.numpy().tolist() if hasattr(v, "numpy") else v) for k, v in it.items()}
        emit({"len": len(ds), "episodes": ds.meta.total_episodes, "fps": ds.fps, "cameras": ds.meta.camera_keys,
              "ranges": [[eps[e]["dataset_from_index"], eps[e]["dataset_to_index"]] for e in range(len(eps))],
              "items": items,
              "stats_mean": {k: np.asarray(v["mean"]).tolist() for k, v in ds.meta.stats.items()}})
    """, work, root=str(recording))
    info = json.loads((recording / "meta" / "info.json").read_text())
    ids = info["vla_bench"]["episode_ids"]
    assert got["len"] == info["total_frames"] and got["episodes"] == 3 and got["fps"] == info["fps"]
    assert got["cameras"] == ["observation.images.rgb_gripper", "observation.images.rgb_static"]
    stats = json.loads((recording / "meta" / "stats.json").read_text())
    for key in ("observation.images.rgb_static", "observation.state", "action"):
        np.testing.assert_allclose(got["stats_mean"][key], stats[key]["mean"], rtol=1e-6)
    for e, (start, stop) in enumerate(got["ranges"]):
        raw = _staged(recording, ids[e])
        assert stop - start == len(raw["action"])
        for i, k in ((start, 0), (stop - 1, len(raw["action"]) - 1)):
            it = got["items"][str(i)]
            assert it["episode_index"] == e and it["frame_index"] == k
            np.testing.assert_allclose(it["action"], raw["action"][k], rtol=1e-6)
            np.testing.assert_allclose(it["observation.state"], raw["state"][k], rtol=1e-6)
            assert it["task"] == json.loads(str(raw["meta"]))["frame_instruction"][k]  # the frame's instruction
            for cam in ("rgb_static", "rgb_gripper"):
                img = np.asarray(it[f"observation.images.{cam}"])  # float CHW in [0, 1], decoded from the mp4
                assert img.shape == (3, 32, 32) and 0.0 <= img.min() and img.max() <= 1.0
                want = raw[f"image:{cam}"][k].transpose(2, 0, 1) / 255.0
                # h264 at 32x32 is lossy: the right frame is close, another frame of the episode would be far
                assert np.abs(img - want).mean() < 0.05, (e, k, cam, np.abs(img - want).mean())


def test_delete_episodes_and_split_dataset_keep_the_image_stats(recording, work):
    got = run_lerobot("""
        import numpy as np, json, pathlib
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
        from lerobot.datasets.dataset_tools import delete_episodes, split_dataset
        from lerobot.datasets.compute_stats import aggregate_stats
        out = pathlib.Path(ARGS["out"])
        ds = LeRobotDataset("local/calvin-rec", root=ARGS["root"], video_backend="pyav")
        import pyarrow.parquet as pq
        rows = {r["episode_index"]: r for f in sorted((pathlib.Path(ARGS["root"]) / "meta" / "episodes").rglob("*.parquet"))
                for r in pq.read_table(f).to_pylist()}
        per_ep = []  # the recording's per-episode stats, as written to meta/episodes
        for e in range(ds.meta.total_episodes):
            row = rows[e]
            st = {}
            for k, v in row.items():
                if k.startswith("stats/"):
                    feat, stat = k[len("stats/"):].rsplit("/", 1)
                    arr = np.asarray(v, dtype=np.float64)
                    st.setdefault(feat, {})[stat] = arr.reshape(3, 1, 1) if "images" in feat and stat != "count" else arr
            per_ep.append(st)
        kept = delete_episodes(ds, episode_indices=[0], output_dir=out / "deleted", repo_id="local/deleted")
        parts = split_dataset(ds, splits={"a": [0], "b": [1, 2]}, output_dir=out / "split")
        res = {}
        for name, new, eps in (("deleted", kept, [1, 2]), ("a", parts["a"], [0]), ("b", parts["b"], [1, 2])):
            stats = json.loads((pathlib.Path(new.root) / "meta" / "stats.json").read_text())
            want = aggregate_stats([per_ep[e] for e in eps])
            frames = {c: np.stack([new[i][c].numpy() for i in range(len(new))]) for c in new.meta.camera_keys}
            res[name] = {"len": len(new), "episodes": new.meta.total_episodes, "stats": stats,
                         "want": {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in want.items()},
                         "decoded_mean": {c: f.mean(axis=(0, 2, 3)).tolist() for c, f in frames.items()},
                         "first_frame": {c: f[0].tolist() for c, f in frames.items()}}
        res["source_first"] = {e: {c: ds[ds.meta.episodes[e]["dataset_from_index"]][c].numpy().tolist()
                                   for c in ds.meta.camera_keys} for e in range(3)}
        res["source_lengths"] = [ds.meta.episodes[e]["length"] for e in range(3)]
        emit(res)
    """, work, root=str(recording), out=str(work / "tools"))
    full = json.loads((recording / "meta" / "stats.json").read_text())
    lengths = got["source_lengths"]
    for name, eps in (("deleted", [1, 2]), ("a", [0]), ("b", [1, 2])):
        r = got[name]
        assert r["episodes"] == len(eps) and r["len"] == sum(lengths[e] for e in eps)
        for cam in ("observation.images.rgb_static", "observation.images.rgb_gripper"):
            st = r["stats"][cam]
            assert {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"} <= set(st), (name, cam)
            for stat in ("min", "max", "mean", "std", "q01", "q99"):
                assert np.shape(st[stat]) == (3, 1, 1), (name, cam, stat)
                np.testing.assert_allclose(st[stat], r["want"][cam][stat], rtol=1e-6, atol=1e-9)
            # the stats describe the episodes kept: close to the mean of their decoded frames (lossy video) ...
            np.testing.assert_allclose(np.ravel(st["mean"]), r["decoded_mean"][cam], atol=0.03)
            # ... and are not the full recording's (recomputed, not copied)
            if name == "a":
                assert not np.allclose(st["mean"], full[cam]["mean"]), cam
            # the videos were cut at the right episode: the new first frame is the kept first episode's
            src = np.asarray(got["source_first"][str(eps[0])][cam])
            assert np.abs(np.asarray(r["first_frame"][cam]) - src).mean() < 0.02, (name, cam)
        np.testing.assert_allclose(r["stats"]["action"]["mean"], r["want"]["action"]["mean"], rtol=1e-6)


def test_lerobot_train_saves_a_checkpoint_normalised_with_the_recordings_stats(checkpoint, recording, work):
    model = checkpoint / "checkpoints" / f"{TRAIN_STEPS:06d}" / "pretrained_model"
    for f in ("config.json", "model.safetensors", "train_config.json", "policy_preprocessor.json",
              "policy_postprocessor.json"):
        assert (model / f).is_file(), f
    cfg = json.loads((model / "config.json").read_text())
    assert cfg["type"] == "act" and cfg["chunk_size"] == 10 and cfg["dim_model"] == 32
    assert set(cfg["input_features"]) == {"observation.images.rgb_static", "observation.images.rgb_gripper",
                                          "observation.state"}
    train = json.loads((model / "train_config.json").read_text())
    assert Path(train["dataset"]["root"]) == recording
    got = run_lerobot("""
        import pathlib
        from safetensors.torch import load_file
        model = pathlib.Path(ARGS["model"])
        pre = [f for f in model.glob("policy_preprocessor_step_*_normalizer_processor.safetensors")]
        t = load_file(str(pre[0]))
        emit({k: t[k].tolist() for k in ("observation.state.mean", "observation.state.std", "action.mean",
                                          "action.std")})
    """, work, model=str(model))
    stats = json.loads((recording / "meta" / "stats.json").read_text())
    for feat in ("observation.state", "action"):  # the saved normaliser is the recording's stats.json
        for stat in ("mean", "std"):
            np.testing.assert_allclose(got[f"{feat}.{stat}"], stats[feat][stat], rtol=1e-5)


ADAPTER_CHECKS = """
    import numpy as np
    from vla_bench.adapters.lerobot.policy import LeRobotPolicy
    from vla_bench.policy import Session
    from vla_bench.types import ActionSpec, EpisodeSpec, Observation, VlaBenchError

    spec = ActionSpec(dim=7, low=(-1.0,) * 7, high=(1.0,) * 7)
    ep = EpisodeSpec(suite="calvin", split="D_D", episode_id="seq0001", index=1, task="open_drawer",
                     subtasks=("open_drawer",), seed=0)
    rng = np.random.default_rng(0)

    def obs(i, **images):  # CALVIN's own sizes: the adapter resizes to the trained 32x32 as record did
        imgs = images or {"rgb_static": rng.integers(0, 255, (200, 200, 3), dtype=np.uint8),
                          "rgb_gripper": rng.integers(0, 255, (84, 84, 3), dtype=np.uint8)}
        return Observation(images=imgs, proprio=rng.normal(size=15), instruction="open the drawer", step=i)

    def err(fn):
        try:
            fn()
        except VlaBenchError as exc:
            return str(exc)
        return None

    out = {}
    chunk = LeRobotPolicy(path=ARGS["ckpt"])
    step = LeRobotPolicy(path=ARGS["ckpt"], execution="step")
    out["modes"] = [chunk.execution, step.execution]
    o1, o2 = obs(0), obs(1)
    a, b = Session.start(ep, spec), Session.start(ep, spec)
    chunk.reset(a); chunk.reset(b)
    c1, c2 = chunk.act_batch([a, b], [o1, o2])                 # one forward pass for two sessions
    alone = chunk.act_batch([a], [o2])[0]
    out["chunk_shape"] = list(c1.shape)
    out["batch_vs_alone"] = float(np.abs(c2 - alone).max())
    # select_action on per-session copies: interleaved sessions keep their own queues
    sa, sb = Session.start(ep, spec), Session.start(ep, spec)
    step.reset(sa); step.reset(sb)
    seq_a, seq_b = [], []
    for t in range(10):
        seq_a.append(step.act_batch([sa], [o1 if t == 0 else obs(t)])[0])   # the queue ignores later frames
        seq_b.append(step.act_batch([sb], [o2 if t == 0 else obs(t)])[0])
    out["step_vs_chunk"] = [float(np.abs(np.stack(seq_a) - c1).max()), float(np.abs(np.stack(seq_b) - c2).max())]
    step.reset(sa)  # reset empties the queue: the next action comes from a new observation
    out["after_reset"] = float(np.abs(step.act_batch([sa], [o2])[0] - c2[0]).max())
    out["shared_weights"] = sa.state["model"].model is step.model.model
    gray = {"rgb_static": rng.integers(0, 255, (200, 200, 3), dtype=np.uint8)}
    out["missing_camera"] = err(lambda: chunk.act_batch([a], [obs(0, **gray)]))
    mapped = LeRobotPolicy(path=ARGS["ckpt"], cameras="rgb_gripper=rgb_static")
    ma = Session.start(ep, spec); mapped.reset(ma)
    out["mapped_shape"] = list(mapped.act_batch([ma], [obs(0, **gray)])[0].shape)
    out["stray_camera"] = err(lambda: LeRobotPolicy(path=ARGS["ckpt"], cameras={"top": "rgb_static"}))
    bad_spec = ActionSpec(dim=6, low=(-1.0,) * 6, high=(1.0,) * 6)
    out["action_dim"] = err(lambda: chunk.reset(Session.start(ep, bad_spec)))
    short = Observation(images=o1.images, proprio=np.zeros(9), instruction="x")
    out["state_dim"] = err(lambda: chunk.act_batch([a], [short]))
    out["not_a_checkpoint"] = err(lambda: LeRobotPolicy(path=ARGS["empty"]))
    out["no_path"] = err(lambda: LeRobotPolicy(path=ARGS["empty"] + "/nope"))
    out["bad_execution"] = err(lambda: LeRobotPolicy(path=ARGS["ckpt"], execution="open-loop"))
    out["n_action_steps"] = list(LeRobotPolicy(path=ARGS["ckpt"], n_action_steps=4).act_batch([a], [o1])[0].shape)
    # ACT's temporal ensembling (select_action every step): each session has its own ensembler
    ens = LeRobotPolicy(path=ARGS["ckpt"], n_action_steps=1, overrides={"temporal_ensemble_coeff": 0.01})
    frames = [obs(t) for t in range(4)]
    ea, eb = Session.start(ep, spec), Session.start(ep, spec)
    ens.reset(ea)
    alone = [ens.act_batch([ea], [f])[0] for f in frames]
    ens.reset(ea); ens.reset(eb)
    mixed = []
    for f in frames:
        mixed.append(ens.act_batch([ea], [f])[0])
        ens.act_batch([eb], [obs(9)])
    # ... and ensembles: step 1's action averages two predictions, so it is not the new chunk's first action
    out["ensemble"] = [ens.execution, float(np.abs(np.stack(alone) - np.stack(mixed)).max()),
                       float(np.abs(alone[1] - chunk.act_batch([a], [frames[1]])[0][0]).max())]
    out["ensemble_chunk"] = err(lambda: LeRobotPolicy(path=ARGS["ckpt"], execution="chunk", n_action_steps=1,
                                                      overrides={"temporal_ensemble_coeff": 0.01}))
    out["bad_override"] = err(lambda: LeRobotPolicy(path=ARGS["ckpt"], overrides={"no_such_field": 1}))
    out["config"] = chunk.config()
    emit(out)
"""


def test_adapter_maps_observations_and_executes_as_select_action_does(checkpoint, work):
    empty = work / "not-a-checkpoint"
    empty.mkdir(exist_ok=True)
    (empty / "notes.txt").write_text("x")
    got = run_lerobot(ADAPTER_CHECKS, work, ckpt=str(checkpoint), empty=str(empty))
    assert got["modes"] == ["chunk", "step"]
    assert got["chunk_shape"] == [10, 7]                      # n_action_steps actions of the suite's size
    assert got["batch_vs_alone"] < 1e-5
    assert max(got["step_vs_chunk"]) < 1e-5                   # select_action pops exactly the chunk's actions
    assert got["after_reset"] < 1e-5 and got["shared_weights"] is True
    msg = got["missing_camera"]
    assert msg and "observation.images.rgb_gripper" in msg and "observation.images.rgb_static" in msg, msg
    assert "has: rgb_static" in msg and "cameras=" in msg, msg
    assert got["mapped_shape"] == [10, 7]
    assert got["stray_camera"] and "top" in got["stray_camera"] and "observation.images.rgb_static" in got["stray_camera"]
    assert got["action_dim"] and "7" in got["action_dim"] and "6" in got["action_dim"]
    assert got["state_dim"] and "observation.state" in got["state_dim"] and "15" in got["state_dim"]
    assert got["not_a_checkpoint"] and "config.json" in got["not_a_checkpoint"] and "notes.txt" in got["not_a_checkpoint"]
    assert got["no_path"] and "does not exist" in got["no_path"]
    assert got["bad_execution"] and "chunk" in got["bad_execution"]
    assert got["n_action_steps"] == [4, 7]
    mode, mixed_vs_alone, vs_raw = got["ensemble"]
    assert mode == "step" and mixed_vs_alone < 1e-5 and vs_raw > 1e-6, got["ensemble"]
    assert got["ensemble_chunk"] and "execution=step" in got["ensemble_chunk"]
    assert got["bad_override"] and "no_such_field" in got["bad_override"]
    cfg = got["config"]
    assert cfg["type"] == "act" and cfg["lerobot"] == "0.4.4" and cfg["path"].endswith(
        f"checkpoints/{TRAIN_STEPS:06d}/pretrained_model")  # `last` resolved to the step it names


def test_adapter_feeds_the_policy_what_lerobot_train_fed_it(checkpoint, recording, work):
    """A recorded frame as an Observation (uint8 HWC, the suite's names) becomes the batch LeRobotDataset gave
    lerobot-train for that frame: same keys, CHW in [0, 1], same state and task; so the same normalised input."""
    info = json.loads((recording / "meta" / "info.json").read_text())
    got = run_lerobot("""
        import numpy as np, torch
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
        from vla_bench.adapters.lerobot.policy import LeRobotPolicy
        from vla_bench.types import Observation
        ds = LeRobotDataset("local/calvin-rec", root=ARGS["root"], video_backend="pyav")
        p = LeRobotPolicy(path=ARGS["ckpt"])
        e, k = 1, 5
        i = ds.meta.episodes[e]["dataset_from_index"] + k
        item = ds[i]
        with np.load(ARGS["staged"]) as z:
            raw = {key: z[key] for key in z.files}
        obs = Observation(images={c: raw[f"image:{c}"][k] for c in ("rgb_static", "rgb_gripper")},
                          proprio=raw["state"][k], instruction=item["task"])
        mine = p._frame(obs)
        res = {"keys": sorted(mine), "image_vs_raw": {}, "image_vs_dataset": {}}
        for c in ("rgb_static", "rgb_gripper"):
            key = f"observation.images.{c}"
            want = torch.from_numpy(raw[f"image:{c}"][k]).permute(2, 0, 1).float() / 255
            res["image_vs_raw"][c] = float((mine[key] - want).abs().max())
            res["image_vs_dataset"][c] = float((mine[key] - item[key]).abs().mean())
            # the same frame with its channels swapped (RGB as BGR), to show the comparison can tell
            res.setdefault("swapped_vs_dataset", {})[c] = float((mine[key].flip(0) - item[key]).abs().mean())
        res["state"] = float((mine["observation.state"] - item["observation.state"]).abs().max())
        res["task"] = mine["task"] == item["task"]
        batch = {k2: item[k2].unsqueeze(0) for k2 in mine if k2 != "task"}
        batch["task"] = [item["task"]]
        theirs = p.pre(batch)
        ours = p._batch([obs])
        res["normalised_state"] = float((ours["observation.state"] - theirs["observation.state"]).abs().max())
        emit(res)
    """, work, root=str(recording), ckpt=str(checkpoint),
        staged=str(recording / ".record" / "staged" / f"{info['vla_bench']['episode_ids'][1]}.npz"))
    assert got["keys"] == ["observation.images.rgb_gripper", "observation.images.rgb_static", "observation.state",
                           "task"]
    assert max(got["image_vs_raw"].values()) < 1e-6 and max(got["image_vs_dataset"].values()) < 0.05, got
    for c, d in got["image_vs_dataset"].items():  # h264's loss is well below what a channel swap would give
        assert got["swapped_vs_dataset"][c] > 2 * d, got
    assert got["state"] == 0.0 and got["normalised_state"] < 1e-6 and got["task"] is True


def test_without_lerobot_the_adapter_says_which_interpreter_to_use(checkpoint):
    try:
        import lerobot  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("this interpreter has LeRobot")
    from vla_bench.adapters.lerobot.policy import LeRobotPolicy
    from vla_bench.types import VlaBenchError

    with pytest.raises(VlaBenchError, match=r"--policy-python \.venv-lerobot/bin/python"):
        LeRobotPolicy(path=str(checkpoint))


def _eval(tmp: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vla_bench.cli", "eval", "--suite", "calvin", "--split", "D_D",
                           "--suite-arg", "chain_length=1", *args, "--no-report", "--no-progress"],
                          capture_output=True, text=True, timeout=900, env=lr_env(tmp), cwd=tmp)


def test_the_harness_evaluates_the_checkpoint_under_its_own_interpreter(checkpoint, work):
    res = work / "results"
    common = ["--policy", "lerobot", "--policy-arg", f"path={checkpoint}", "--policy-workers", "1",
              "--policy-python", str(LR_PY), "--results-dir", str(res)]
    # an episode it was trained on is refused, from train_config.json's dataset, before any episode runs
    out = _eval(work, "--task", "open_drawer", "--episode-range-per-task", "0:1", *common, "--run-name", "trained")
    assert out.returncode != 0 and "in the policy's training data" in out.stderr, out.stderr[-2000:]
    assert "Traceback" not in out.stderr
    # a held-out one runs: LeRobot in .venv-lerobot's policy service, CALVIN here
    out = _eval(work, "--task", "open_drawer", "--episode-range-per-task", "1:2", *common, "--run-name", "held-out")
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-4000:]
    run = res / "held-out"
    records = [json.loads(ln) for ln in (run / "episodes.jsonl").read_text().splitlines()]
    assert len(records) == 1 and records[0]["error"] is None, records
    assert records[0]["steps"] > 0 and records[0]["task"] == "open_drawer"
    built = json.loads((run / "manifest.json").read_text())["policy_built"]
    assert built["class"] == "LeRobotPolicy" and built["interpreter"]["path"] == str(LR_PY)
    assert built["options"]["type"] == "act" and built["options"]["execution"] == "chunk"
    assert built["options"]["lerobot"] == "0.4.4"


# `make lerobot-demo` (#28 part 4) in miniature, through the Makefile itself: the LIBERO-Goal recording of
# train-demo-libero (one init state of one task), a tiny ACT by lerobot-train (stopped after 2 steps, then resumed
# to 4), evaluated from .venv-lerobot on the official trial 0 beside a floor run, compared and reported; a rerun
# redoes nothing.
DEMO_TINY = ("--policy.dim_model=32 --policy.n_heads=2 --policy.dim_feedforward=64 --policy.n_encoder_layers=1 "
             "--policy.n_decoder_layers=1 --policy.latent_dim=8")


def _make_demo(target: str, tmp: Path, **extra: str) -> subprocess.CompletedProcess:
    args = {"LIBERO_DIR": str(tmp / "libero"), "LEROBOT_DIR": str(tmp / "lerobot"), "LIBERO_TASKS": "turn_on_the_stove",
            "LIBERO_REC": "10:11", "LIBERO_EVAL": "0:1", "LIBERO_RENDER": "64", "LIBERO_WORKERS": "1",
            "LEROBOT_STEPS": "4", "LEROBOT_BATCH": "4", "LEROBOT_CHUNK": "10", "LEROBOT_SAVE_FREQ": "2",
            "LEROBOT_DATA_WORKERS": "0", "LEROBOT_POLICY_ARGS": DEMO_TINY, **extra}
    return subprocess.run(["make", "--no-print-directory", "-C", str(REPO), target,
                           *(f"{k}={v}" for k, v in args.items())], capture_output=True, text=True,
                          env={**lr_env(tmp), "PYTHONWARNINGS": "ignore"}, timeout=900)


@pytest.mark.libero
@pytest.mark.slow
def test_make_lerobot_demo_records_trains_evaluates_compares_and_resumes(tmp_path):
    pytest.importorskip("libero")
    libero = tmp_path / "libero"
    # a floor run of the same episodes, as train-demo-libero-eval leaves it (the others are absent: not compared)
    floor = subprocess.run([sys.executable, "-m", "vla_bench.cli", "eval", "--suite", "libero", "--split", "libero_goal",
                            "--suite-arg", "image_size=64", "--task", "turn_on_the_stove", "--episode-range-per-task",
                            "0:1", "--workers", "1", "--results-dir", str(libero / "eval"), "--no-report",
                            "--no-progress", "--policy", "zero", "--run-name", "zero"], capture_output=True, text=True,
                           cwd=REPO, timeout=600)
    assert floor.returncode == 0, floor.stderr[-3000:]

    # training stopped after 2 steps (as by a Ctrl-C after the first checkpoint) ...
    r = _make_demo("lerobot-demo-train", tmp_path, LEROBOT_STEPS="2")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    train = tmp_path / "lerobot" / "train"
    assert json.loads((train / "checkpoints" / "last" / "training_state" / "training_step.json").read_text()) == {"step": 2}
    # ... is resumed by the recipe (lerobot-train --resume) to its 4 steps, then evaluated, compared, reported
    r = _make_demo("lerobot-demo", tmp_path)
    log = r.stdout + r.stderr
    assert r.returncode == 0, log[-6000:]
    assert "resuming at step 2 of 4" in log and "--resume=true" in log, log[-3000:]
    assert json.loads((train / "checkpoints" / "last" / "training_state" / "training_step.json").read_text()) == {"step": 4}
    model = train / "checkpoints" / "000004" / "pretrained_model"
    cfg = json.loads((model / "config.json").read_text())
    assert cfg["type"] == "act" and cfg["chunk_size"] == 10 and cfg["dim_model"] == 32
    assert set(cfg["input_features"]) == {"observation.images.agentview", "observation.images.wrist",
                                          "observation.state"}
    assert Path(json.loads((model / "train_config.json").read_text())["dataset"]["root"]) == libero / "data"

    act = libero / "eval" / "act"
    eps = [json.loads(x) for x in (act / "episodes.jsonl").read_text().splitlines() if x.strip()]
    assert len(eps) == 1 and eps[0]["error"] is None and eps[0]["steps"] > 0, eps
    zero = [json.loads(x) for x in (libero / "eval" / "zero" / "episodes.jsonl").read_text().splitlines()]
    assert eps[0]["episode_id"] == zero[0]["episode_id"] == "t07_e00"  # the official trial, not the recorded 10
    man = json.loads((act / "manifest.json").read_text())
    assert man["policy_built"]["class"] == "LeRobotPolicy" and man["policy_built"]["interpreter"]["path"].endswith(
        ".venv-lerobot/bin/python")
    assert man["policy_config"]["options"]["path"] == str(model.resolve())  # `last` pinned by its step
    assert any("render_size=64" in d for d in man["deviations"]), man["deviations"]
    assert "McNemar" in (tmp_path / "lerobot" / "compare" / "zero" / "compare.md").read_text()
    assert "no run" in log and not (tmp_path / "lerobot" / "compare" / "udvla").exists()
    report = (tmp_path / "lerobot" / "report" / "report.md").read_text()
    assert "| act " in report and "| zero " in report, report[:2000]

    # run again: every stage finds its work done
    before = (act / "episodes.jsonl").read_bytes(), (model / "model.safetensors").stat().st_mtime_ns
    r = _make_demo("lerobot-demo", tmp_path)
    log = r.stdout + r.stderr
    assert r.returncode == 0, log[-6000:]
    assert "lerobot-train: done (4 steps" in log and "lerobot-train --" not in log, log[-3000:]
    assert ((act / "episodes.jsonl").read_bytes(), (model / "model.safetensors").stat().st_mtime_ns) == before


@pytest.mark.calvin
@pytest.mark.slow
def test_make_lerobot_demo_calvin_in_miniature(tmp_path):
    """`make lerobot-demo-calvin`: the CALVIN recipe's recording (one sequence of one task), a tiny ACT, evaluated on
    the next (held-out) sequence beside the floors of `make train-demo-floors` that exist, compared and reported."""
    pytest.importorskip("pybullet")
    demo = tmp_path / "demo"
    args = {"TRAIN_DIR": str(demo), "TRAIN_TASKS": "open_drawer", "TRAIN_PER_TASK": "1", "TRAIN_EVAL_PER_TASK": "1",
            "LEROBOT_CALVIN_DIR": str(tmp_path / "lerobot"), "LEROBOT_CALVIN_STEPS": "2", "LEROBOT_CALVIN_CHUNK": "10",
            "LEROBOT_BATCH": "4", "LEROBOT_SAVE_FREQ": "2", "LEROBOT_DATA_WORKERS": "0", "LEROBOT_POLICY_ARGS": DEMO_TINY}

    def make(target: str) -> subprocess.CompletedProcess:
        return subprocess.run(["make", "--no-print-directory", "-C", str(REPO), target,
                               *(f"{k}={v}" for k, v in args.items())], capture_output=True, text=True,
                              env={**lr_env(tmp_path), "PYTHONWARNINGS": "ignore"}, timeout=900)

    r = make("train-demo-record")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    # one floor beside it, as train-demo-floors leaves it (only zero: the others are named and left out)
    floor = subprocess.run([sys.executable, "-m", "vla_bench.cli", "eval", "--suite", "calvin", "--split", "D_D",
                            "--suite-arg", "chain_length=1", "--task", "open_drawer", "--episode-range-per-task", "1:2",
                            "--workers", "1", "--results-dir", str(demo / "eval"), "--no-report", "--no-progress",
                            "--policy", "zero", "--run-name", "zero"], capture_output=True, text=True, cwd=REPO,
                           timeout=600)
    assert floor.returncode == 0, floor.stderr[-3000:]
    r = make("lerobot-demo-calvin")
    log = r.stdout + r.stderr
    assert r.returncode == 0, log[-6000:]
    model = tmp_path / "lerobot" / "train" / "checkpoints" / "000002" / "pretrained_model"
    cfg = json.loads((model / "config.json").read_text())
    assert cfg["chunk_size"] == 10 and set(cfg["input_features"]) == {
        "observation.images.rgb_static", "observation.images.rgb_gripper", "observation.state"}
    act = [json.loads(x) for x in (demo / "eval" / "act" / "episodes.jsonl").read_text().splitlines() if x.strip()]
    zero = [json.loads(x) for x in (demo / "eval" / "zero" / "episodes.jsonl").read_text().splitlines() if x.strip()]
    assert len(act) == 1 and act[0]["error"] is None and act[0]["episode_id"] == zero[0]["episode_id"]
    assert "McNemar" in (tmp_path / "lerobot" / "compare" / "zero" / "compare.md").read_text()
    assert "no run" in log and "| act " in (tmp_path / "lerobot" / "report" / "report.md").read_text()
