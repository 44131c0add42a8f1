"""`vla-bench ablate`: the UD-VLA paper's three ablations (attention mask, visual chain of thought, decoding) at
small scale, from ONE recorded LeRobot dataset, through the normal runner.

Every model variant is trained by ``train_udvla.train`` with the same base ``TrainConfig`` (same budget: steps,
batch, optimiser, model size) and the same seeds; only the variant's fields differ (``mask_rule``,
``visual_cot``, ``future_offset``). The normaliser, FAST tokenizer and TinyVQ (``prepare``'s stage 1-2, which none
of those fields touch) are fitted once, with the first seed, and copied into every model folder, so the variants
see identical tokens. Each (model, decoder) cell is evaluated with ``vla_bench.runner.evaluate`` (the code path
of ``vla-bench eval``) on the same episodes, and its decoding calls/s is measured on the same dataset
observations. One report per ablation (``OUT/<ablation>.md`` / ``.json``): success with Wilson 95% intervals,
paired differences (``vla_bench.compare``: McNemar exact, Newcombe interval) on identical episodes, calls/s, and
the paper's numbers beside them (``results/reference/ablation_*.csv``, ``vla_bench/reference/decoding.csv``).

Resumable: a rerun of the same command skips finished trainings (``OUT/models/<model>-s<seed>/train_summary.json``
at the configured steps) and finished episodes (the runner resumes ``OUT/runs/<model>-<decoder>-s<seed>``).

    vla-bench ablate --config ablate.yaml [--set KEY=VALUE ...]

This module holds the stages (prepare once, train, evaluate, measure speed) and the command. The variant tables,
the config and the plan of cells are in ``ablate_config.py``; the tables are built in ``ablate_report.py``.
"""
from __future__ import annotations

import fcntl
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from vla_bench.types import VlaBenchError
from vla_bench.adapters.udvla.ablate_config import (  # noqa: F401  (ABLATIONS: tests plan with it)
    ABLATIONS, BASELINES, MODELS, PRESETS, AblateConfig, Cell, baseline_options, plan, policy_options,
)
from vla_bench.adapters.udvla.ablate_report import ablation_report, report_markdown

# ---------------------------------------------------------------------------------------------- stages


class Ablation:
    def __init__(self, cfg: AblateConfig, log=None, progress: bool = False) -> None:
        self.cfg, self.progress = cfg, progress
        self.out = Path(cfg.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.models = Path(cfg.models_dir) if cfg.models_dir else self.out / "models"
        self._logf = open(self.out / "ablate.log", "a")
        self._log = log or (lambda m: print(m, file=sys.stderr, flush=True))
        self.cells_done: dict[Cell, dict[str, Any]] = {}

    def log(self, msg: str) -> None:
        line = f"{time.strftime('%H:%M:%S')} {msg}"
        self._log(line)
        self._logf.write(line + "\n")
        self._logf.flush()

    # ---- preparation shared by every model
    def shared_prep(self) -> Path:
        from vla_bench.adapters.udvla.train_udvla import prepare

        root = self.models.parent / "shared"  # beside the models: another OUT reusing them reuses their prep
        prep = root / "prep"
        root.mkdir(parents=True, exist_ok=True)
        with open(root / "prep.lock", "w") as lock:  # processes for other seeds wait for it, then reuse it
            fcntl.flock(lock, fcntl.LOCK_EX)
            if not (prep / "done.json").exists():
                self.log(f"prep: normaliser + FAST + VQ on {self.cfg.dataset} (seed {self.cfg.prep_seed}), once "
                         "for all")
                cfg = self.cfg.base_train_config(seed=self.cfg.prep_seed)
                if cfg.threads:
                    import torch

                    torch.set_num_threads(cfg.threads)
                prepare(cfg, self.cfg.dataset, root, log=self.log)
        return prep

    def model_dir(self, cell: Cell) -> Path:
        return self.models / cell.model_dir_name

    def train_model(self, cell: Cell) -> Path:
        from vla_bench.adapters.udvla.train_udvla import train

        d = self.model_dir(cell)
        cfg = self.cfg.base_train_config(seed=cell.seed, model=cell.model)
        summ = d / "train_summary.json"
        if summ.exists() and (d / "udvla.json").exists():
            s = json.loads(summ.read_text())
            if int(s.get("steps", -1)) >= cfg.steps and json.loads((d / "train_config.json").read_text()) == \
                    cfg.model_dict():
                return d
        if not (d / "prep" / "done.json").exists():
            d.mkdir(parents=True, exist_ok=True)
            shutil.rmtree(d / "prep", ignore_errors=True)
            shutil.copytree(self.shared_prep(), d / "prep")
        self.log(f"train {cell.model_dir_name}: {MODELS[cell.model]}, {cfg.steps} steps")
        t0 = time.time()
        s = train(cfg, self.cfg.dataset, d, progress=self.progress, log=self.log)
        self.log(f"train {cell.model_dir_name}: done in {time.time() - t0:.0f}s, loss {s['loss_first50']:.3f} -> "
                 f"{s['loss_last50']:.3f}")
        return d

    def evaluate_cell(self, cell: Cell, model_dir: Path) -> Path:
        return self._evaluate(cell.run_name, "udvla", policy_options(self.cfg, model_dir, cell.decoder),
                              f"udvla-{cell.model}-{cell.decoder}")

    def evaluate_baseline(self, name: str, seed: int, model_dir: Path) -> Path:
        """A baseline policy on the same episodes (``midpoint`` reads the bundle's normaliser, shared by every
        model of the run; the floors ``constant`` and ``mean-trajectory`` read the recording)."""
        policy, opts = baseline_options(self.cfg, name, model_dir)
        return self._evaluate(f"{name}-s{seed}", policy, opts, f"baseline-{name}")

    def _evaluate(self, run_name: str, policy: str, options: dict[str, Any], label: str) -> Path:
        """One cell through the runner on the run's episode selection; a finished run is not redone."""
        from vla_bench.runner import EvalConfig, evaluate

        ev = self.cfg.eval
        run = self.out / "runs" / run_name
        expected = self._expected_episodes()
        if run.exists() and expected is not None and _finished(run) >= expected:
            return run
        self.log(f"eval {run_name}: {policy}, {ev.suite} {ev.split or ''} "
                 f"{expected if expected is not None else '?'} episodes, {ev.workers} worker(s)")
        t0 = time.time()
        evaluate(EvalConfig(**ev.selection(), policy=policy, policy_options=options, workers=ev.workers,
                            run_name=run_name,
                            allow_train_episodes=ev.allow_train_episodes,
                            results_dir=str(self.out / "runs"), episode_timeout=ev.episode_timeout,
                            progress=self.progress, label=label))
        self.log(f"eval {run_name}: done in {time.time() - t0:.0f}s")
        return run

    def _expected_episodes(self) -> int | None:
        if getattr(self, "_n_expected", None) is None:
            try:
                from vla_bench.runner import Selection, selected

                self._n_expected = len(selected(Selection(**self.cfg.eval.selection()))[2])
            except Exception:  # the runner will say what is wrong
                self._n_expected = None
        return self._n_expected

    def speed(self, cell: Cell, model_dir: Path) -> dict[str, Any]:
        """Decoding calls/s of this cell's policy on the same ``speed_calls`` dataset observations as every cell
        (after one warm-up call), with forwards and generated positions per call."""
        path = self.out / "speed" / f"{cell.run_name}.json"
        if path.exists():
            return json.loads(path.read_text())
        n = self.cfg.speed_calls
        if not n:
            return {}
        import numpy as np
        import torch

        from vla_bench.adapters.udvla.policy import UDVLAPolicy
        from vla_bench.adapters.udvla.train_report import _obs
        from vla_bench.adapters.udvla.train_udvla import load_lerobot
        from vla_bench.types import ActionSpec, EpisodeSpec

        if self.cfg.threads:
            torch.set_num_threads(self.cfg.threads)
        meta = json.loads((model_dir / "udvla.json").read_text())
        cams = meta["policy"]["train_config"]["cameras"]
        if getattr(self, "_frames", None) is None:
            self._frames = load_lerobot(self.cfg.dataset, cams)
        fr = self._frames
        idx = np.sort(np.random.default_rng(0).choice(len(fr.episode), size=min(n + 1, len(fr.episode)),
                                                      replace=False))
        obs = [_obs(fr, int(i), cams) for i in idx]
        dim = fr.action.shape[1]
        pol = UDVLAPolicy(**policy_options(self.cfg, model_dir, cell.decoder), seed=0)
        pol.reset(EpisodeSpec(suite=self.cfg.eval.suite, split=self.cfg.eval.split or "", episode_id="speed",
                              index=0, task="", subtasks=(), seed=0),
                  ActionSpec(dim=dim, low=(-1.0,) * dim, high=(1.0,) * dim, gripper_index=dim - 1))
        pol.act(obs[0])  # warm-up
        fw = pos = 0
        fallbacks = int(bool(pol.last_info.get("fast_fallback")))
        per_call = []  # each timed call's decoding stats (policy.last_info)
        t0 = time.perf_counter()
        for o in obs[1:]:
            pol.act(o)
            fw += pol.last_info["forwards"]
            pos += pol.last_info["positions"]
            fallbacks += int(bool(pol.last_info.get("fast_fallback")))
            per_call.append({k: pol.last_info.get(k) for k in ("forwards", "committed_per_step", "eoa_step",
                                                               "after_eoa_commits")})
        dt = time.perf_counter() - t0
        k = max(1, len(obs) - 1)
        # FAST-valid: of these decodes (warm-up included), how many gave a valid FAST string, not the fallback
        # chunk (the constant that an invalid string becomes, which the midpoint baseline executes)
        out = {"calls": k, "calls_per_s": k / dt, "forwards_per_call": fw / k, "positions_per_call": pos / k,
               "fast_decodes": len(obs), "fast_fallbacks": fallbacks,
               "gen_window": pol.layout.gen_len, "threads": torch.get_num_threads(), "mask": pol.mask_rule,
               "decode_mask": "causal" if cell.decoder_kind in ("ar", "jacobi") else pol.mask_rule,
               "visual_cot": pol.layout.future_image, "decoding": pol.decoding(), "per_call": per_call}
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(out, indent=1))
        return out

    def action_l1(self, cell: Cell, model_dir: Path) -> dict[str, Any]:
        """Action-chunk L1 of this cell's decodes against the recorded chunks, on the same ``l1_samples`` frames
        of ``l1_data`` (held-out frames) for every cell; normalised, arm dimensions, as ``train_report``."""
        n = self.cfg.l1_samples
        path = self.out / "l1" / f"{cell.run_name}.json"
        if not n:
            return {}
        if path.exists():
            return json.loads(path.read_text())
        import numpy as np
        import torch

        from vla_bench.adapters.udvla.policy import UDVLAPolicy
        from vla_bench.adapters.udvla.train_report import _n, _obs
        from vla_bench.adapters.udvla.train_udvla import action_chunks, load_lerobot, segments
        from vla_bench.types import ActionSpec, EpisodeSpec

        if self.cfg.threads:
            torch.set_num_threads(self.cfg.threads)
        data = self.cfg.l1_data or self.cfg.dataset
        tc = json.loads((model_dir / "udvla.json").read_text())["policy"]["train_config"]
        key = (tuple(tc["cameras"]), int(tc["chunk"]))
        if getattr(self, "_l1", (None,))[0] != key:  # the frames and chunks, loaded once for every cell
            fr = load_lerobot(data, tc["cameras"])
            train = fr if data == self.cfg.dataset else load_lerobot(self.cfg.dataset, tc["cameras"])
            mean_chunk = action_chunks(train.action, segments(train), key[1]).mean(0)  # the training data's
            self._l1 = (key, fr, action_chunks(fr.action, segments(fr), key[1]), mean_chunk)
        _, fr, real, mean_chunk = self._l1
        idx = np.sort(np.random.default_rng(0).choice(len(fr.episode), size=min(n, len(fr.episode)), replace=False))
        dim = fr.action.shape[1]
        pol = UDVLAPolicy(**policy_options(self.cfg, model_dir, cell.decoder), seed=0)
        pol.reset(EpisodeSpec(suite=self.cfg.eval.suite, split=self.cfg.eval.split or "", episode_id="l1", index=0,
                              task="", subtasks=(), seed=0),
                  ActionSpec(dim=dim, low=(-1.0,) * dim, high=(1.0,) * dim, gripper_index=dim - 1))
        err, err_mean, grip = [], [], []
        for i in idx:
            a = pol.act(_obs(fr, int(i), tc["cameras"]))
            k = min(len(a), len(real[i]))
            err.append(float(np.abs(_n(pol.normalizer, a[:k]) - _n(pol.normalizer, real[i][:k]))[:, :-1].mean()))
            err_mean.append(float(np.abs(_n(pol.normalizer, mean_chunk[:k]) -
                                         _n(pol.normalizer, real[i][:k]))[:, :-1].mean()))
            grip.append(float((np.sign(a[:k, -1]) == np.sign(real[i][:k, -1])).mean()))
        out = {"frames": len(idx), "data": str(data), "held_out": bool(self.cfg.l1_data),
               "action_l1": float(np.mean(err)), "mean_chunk_l1": float(np.mean(err_mean)),
               "gripper_sign": float(np.mean(grip))}
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(out, indent=1))
        return out

    # ---- the whole run
    def run(self) -> list[Path]:
        cfg = self.cfg
        if cfg.threads:
            os.environ.setdefault("OMP_NUM_THREADS", str(cfg.threads))  # inherited by the eval workers
            os.environ.setdefault("MKL_NUM_THREADS", str(cfg.threads))
        (self.out / "ablate_config.json").write_text(json.dumps(cfg.to_dict(), indent=1, default=str))
        cells = plan(cfg)
        self.log(f"ablate: {len(cells)} cells ({len({(c.model, c.seed) for c in cells})} models) into {self.out}")
        written: list[Path] = []
        for i, cell in enumerate(cells):
            d = self.train_model(cell)
            run = self.evaluate_cell(cell, d)
            sp = self.speed(cell, d)
            l1 = self.action_l1(cell, d)
            self.cells_done[cell] = {"run": run, "model_dir": d, "speed": sp, "l1": l1}
            if i + 1 == len(cells) or cells[i + 1].seed != cell.seed:  # the seed's last cell: its baselines
                for b in cfg.baselines:
                    self.evaluate_baseline(b, cell.seed, d)
            written = self.write_reports()
        return written

    def write_reports(self) -> list[Path]:
        paths = []
        md_all = []
        for a in self.cfg.ablations:
            rep = ablation_report(self.cfg, a, self.out)
            _write(self.out / f"{a}.json", json.dumps(rep, indent=1, default=str))
            md = report_markdown(rep)
            _write(self.out / f"{a}.md", md)
            md_all.append(md)
            paths += [self.out / f"{a}.md", self.out / f"{a}.json"]
        _write(self.out / "report.md", "\n\n".join(md_all))
        return paths + [self.out / "report.md"]


def _write(path: Path, text: str) -> None:
    """Whole or not at all: a process per seed may write the same report at the same moment."""
    from vla_bench.fileio import atomic_write

    atomic_write(path, text)


def _finished(run: Path) -> int:
    """Episodes of a run whose final attempt is recorded (what the runner would not rerun)."""
    p = run / "episodes.jsonl"
    if not p.exists():
        return 0
    try:
        from vla_bench.store import final_results, read_results

        return len(final_results(read_results(p)))
    except Exception:
        ids = set()
        for line in p.read_text().splitlines():
            try:
                ids.add(json.loads(line)["episode_id"])
            except (ValueError, KeyError):
                pass
        return len(ids)


# ---------------------------------------------------------------------------------------------- CLI


def add_arguments(p) -> None:
    """The ``vla-bench ablate`` options (the command is registered in ``commands.py``)."""
    p.add_argument("--config", help="YAML file of AblateConfig fields (dataset, train_config, train, seeds, "
                                    "ablations, eval, out)")
    p.add_argument("--preset", choices=sorted(PRESETS), help="start from a built-in config (small: the run of "
                                                              "docs/ablations.md)")
    p.add_argument("--data", help="the LeRobot dataset (overrides dataset:)")
    p.add_argument("--out", help="output folder (overrides out:)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a field (eval.FIELD and train.FIELD reach the nested ones)")
    p.add_argument("--report-only", action="store_true", help="write the tables from what is finished; run nothing")
    p.add_argument("--progress", action="store_true", help="progress bars for training and evaluation")


def cmd_ablate(args) -> int:
    from vla_bench.registry import parse_options

    over = parse_options(args.set, "--set")
    if args.data:
        over["dataset"] = args.data
    if args.out:
        over["out"] = args.out
    for k, v in list(over.items()):
        if isinstance(v, str) and k in ("train", "eval"):
            raise VlaBenchError(f"--set {k}=...: set one field, e.g. --set {k}.steps=100")
    cfg = AblateConfig.from_yaml(args.config, over, preset=args.preset)
    ab = Ablation(cfg, progress=args.progress)
    paths = ab.write_reports() if args.report_only else ab.run()
    for p in paths:
        if p.suffix == ".md" and p.name != "report.md":
            print(p.read_text())
    print(f"written: {', '.join(str(p) for p in paths)}", file=sys.stderr)
    return 0
