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
"""
from __future__ import annotations

import csv
import dataclasses
import fcntl
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vla_bench.types import VlaBenchError

# ---------------------------------------------------------------------------------------------- variants

# model variant -> the TrainConfig fields it sets on top of the base config (same budget otherwise)
MODELS: dict[str, dict[str, Any]] = {
    "hybrid": {"mask_rule": "token_level"},          # the paper's hybrid attention (its UD-VLA)
    "causal": {"mask_rule": "causal"},
    "bidirectional": {"mask_rule": "bidirectional"},
    "actions_only": {"visual_cot": False},           # no future image in the sequence ("Null" target)
    "current_image": {"future_offset": 0},           # reconstruct the current frame ("Current Image" target)
    "future_k20": {"future_offset": 20},             # a second future horizon (+20 steps instead of the base +k)
}
# the fields a model variant may change and still share the base config's prep (normaliser, FAST, VQ, codes)
SEQUENCE_ONLY_FIELDS = {"mask_rule", "visual_cot", "future_offset", "seed"}

# ablation -> variant -> (model, decoder, the paper's row name)
ABLATIONS: dict[str, dict[str, tuple[str, str, str]]] = {
    "attention": {"causal": ("causal", "jd3p", "Causal"),
                  "bidirectional": ("bidirectional", "jd3p", "Bidirectional"),
                  "hybrid": ("hybrid", "jd3p", "Hybrid")},
    "visual_cot": {"null": ("actions_only", "jd3p", "Null"),
                   "current_image": ("current_image", "jd3p", "Current Image"),
                   "future_image": ("hybrid", "jd3p", "Future Image"),
                   "future_image_k20": ("future_k20", "jd3p", "")},
    "decoding": {"ar": ("causal", "ar", "AR"), "jacobi": ("causal", "jacobi", "Jacobi"),
                 "id": ("hybrid", "id", "ID"), "jd3p": ("hybrid", "jd3p", "JD3P")},
}
DEFAULT_VARIANTS = {"attention": ["causal", "bidirectional", "hybrid"], "visual_cot": ["null", "future_image"],
                    "decoding": ["ar", "jacobi", "id", "jd3p"]}
# the paper's own choice in each ablation: every other variant is compared with it (B = this, A = the other)
PAPER_CHOICE = {"attention": "hybrid", "visual_cot": "future_image", "decoding": "jd3p"}
# the paper's ordering, worst to best (avg. len. on CALVIN ABCD->D)
# baselines evaluated on the same episodes and added to every table (A in a pair with each variant)
BASELINES = {"midpoint": "vla_bench.adapters.udvla.train_report:MidpointPolicy"}  # the chunk of an invalid FAST decode
REFERENCE_FILES = {"attention": "ablation_attention.csv", "visual_cot": "ablation_visual_cot.csv"}
# the same numbers (CALVIN ABCD->D avg. len.), used when results/reference/ is not beside the package
PAPER_AVG_LEN = {"attention": {"Causal": 4.04, "Bidirectional": 4.32, "Hybrid": 4.64},
                 "visual_cot": {"Null": 4.21, "Current Image": 4.39, "Future Image": 4.64}}
REPO_ROOT = Path(__file__).resolve().parents[2]

CALVIN_ARTICULATED = ["open_drawer", "close_drawer", "move_slider_left", "move_slider_right", "turn_on_lightbulb",
                      "turn_off_lightbulb", "turn_on_led", "turn_off_led"]
# ``--preset small``: the run of docs/ablations.md, sized for one shared CPU core (a config file and --set apply on
# top). The base recipe is docs/train-demo.yaml, shrunk: hidden 96 (288 MLP), 400 steps x batch 16, VQ 400 steps
# (800 steps measured 1.5 s/step on the shared core: 4 models would have taken 75 min before any evaluation).
# ``--preset medium``: the run of benchmarks/ABLATIONS.md sized to the issue's budget (3 h on 2 cores, one process
# per seed: ``make ablate``): 1500 steps (train-demo's model learned valid FAST by 2500; 400 did not), hidden 96
# (0.55 s/step on one core with the other busy, 0.72 at hidden 128), 2 seeds, 4 episodes per task (32 per cell).
PRESETS: dict[str, dict[str, Any]] = {
    "medium": {
        "train_config": "docs/train-demo.yaml",
        "train": {"hidden_size": 96, "intermediate_size": 288, "layers": 4, "heads": 4, "kv_heads": 2,
                  "steps": 1500, "batch_size": 16, "checkpoint_every": 250, "holdout_episodes": 0},
        "seeds": [0, 1],
        "ablations": {"attention": ["causal", "bidirectional", "hybrid"], "visual_cot": ["null", "future_image"],
                      "decoding": ["ar", "jacobi", "id", "jd3p"]},
        "eval": {"suite": "calvin", "split": "D_D", "suite_args": {"chain_length": 1}, "tasks": CALVIN_ARTICULATED,
                 "episodes_per_task": 4, "workers": 1, "steps": 24, "id_steps": [24, 12]},
        "speed_calls": 12, "threads": 1,
    },
    "small": {
        "train_config": "docs/train-demo.yaml",
        "train": {"hidden_size": 96, "intermediate_size": 288, "layers": 4, "heads": 4, "kv_heads": 2,
                  "steps": 400, "batch_size": 16, "warmup": 40, "vq_steps": 400, "checkpoint_every": 100,
                  "holdout_episodes": 0},
        "seeds": [0],
        "ablations": {"attention": ["causal", "bidirectional", "hybrid"], "visual_cot": ["null", "future_image"],
                      "decoding": ["ar", "jacobi", "id", "jd3p"]},
        "eval": {"suite": "calvin", "split": "D_D", "suite_args": {"chain_length": 1}, "tasks": CALVIN_ARTICULATED,
                 "episodes_per_task": 1, "workers": 1, "steps": 24, "id_steps": [24, 12]},
        "speed_calls": 6, "threads": 1,
    },
}


# ---------------------------------------------------------------------------------------------- config


@dataclass
class EvalSelection:
    """Which episodes every variant is evaluated on (identical for all) and how."""

    suite: str = "calvin"
    split: str | None = "D_D"
    suite_args: dict[str, Any] = field(default_factory=lambda: {"chain_length": 1})
    tasks: list[str] | None = None
    episodes_per_task: int | None = 4
    episodes: int | None = None
    workers: int = 1
    steps: int = 24                    # JD3P steps
    id_steps: list[int] | None = None  # ID image + action steps (default: steps, steps // 2, as train_report)
    episode_timeout: float | None = None
    policy_args: dict[str, Any] = field(default_factory=dict)  # more udvla options, the same for every cell
    # the presets evaluate on initial states of the recording the models were trained on: allowed, and printed as
    # a deviation under every table (False: the runner refuses them; select held-out episodes instead)
    allow_train_episodes: bool = True


@dataclass
class AblateConfig:
    dataset: str = ""
    out: str = "results/ablate"
    train_config: str | None = None              # base TrainConfig YAML (e.g. docs/train-demo.yaml)
    train: dict[str, Any] = field(default_factory=dict)  # overrides of the base config (same for every variant)
    seeds: list[int] = field(default_factory=lambda: [0])
    ablations: dict[str, list[str]] = field(default_factory=lambda: {k: list(v) for k, v in DEFAULT_VARIANTS.items()})
    eval: EvalSelection = field(default_factory=EvalSelection)
    speed_calls: int = 6               # decoding calls timed per cell (same dataset observations for every cell)
    baselines: list[str] = field(default_factory=lambda: ["midpoint"])  # see BASELINES ([] for none)
    # the seed of the shared prep (normaliser, FAST, VQ): fixed, so that one process per seed into the same
    # ``out`` (``--set seeds=1``) prepares, or reuses, the very same tokens
    prep_seed: int = 0
    threads: int = 1                   # torch / OpenMP threads for training, evaluation workers and timing

    @classmethod
    def from_yaml(cls, path: str | None, overrides: dict[str, Any] | None = None,
                  preset: str | None = None) -> "AblateConfig":
        import copy

        import yaml

        data: dict[str, Any] = {}
        if preset:
            if preset not in PRESETS:
                raise VlaBenchError(f"ablate: unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
            data = copy.deepcopy(PRESETS[preset])
            if not Path(data["train_config"]).exists() and (REPO_ROOT / data["train_config"]).exists():
                data["train_config"] = str(REPO_ROOT / data["train_config"])
        if path:
            p = Path(path)
            if not p.exists():
                raise VlaBenchError(f"ablate config {path} does not exist")
            loaded = yaml.safe_load(p.read_text()) or {}
            if not isinstance(loaded, dict):
                raise VlaBenchError(f"ablate config {path}: expected a mapping of AblateConfig fields")
            for k, v in loaded.items():  # a file's eval/train mappings extend the preset's
                if k in ("eval", "train") and isinstance(v, dict) and isinstance(data.get(k), dict):
                    data[k] = {**data[k], **v}
                else:
                    data[k] = v
        for k, v in (overrides or {}).items():  # KEY=VALUE, KEY may be eval.FIELD or train.FIELD
            if "." in k:
                head, sub = k.split(".", 1)
                data.setdefault(head, {})
                if not isinstance(data[head], dict):
                    raise VlaBenchError(f"ablate config: {head} is not a mapping")
                data[head][sub] = v
            else:
                data[k] = v
        return cls.from_dict(data)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "AblateConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise VlaBenchError(f"ablate config: unknown field(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        data = dict(data)
        ev = data.pop("eval", None) or {}
        if not isinstance(ev, dict):
            raise VlaBenchError("ablate config: eval must be a mapping of EvalSelection fields")
        eknown = {f.name for f in dataclasses.fields(EvalSelection)}
        bad = sorted(set(ev) - eknown)
        if bad:
            raise VlaBenchError(f"ablate config: unknown eval field(s) {', '.join(bad)}; known: {', '.join(sorted(eknown))}")
        ev = dict(ev)
        for k in ("workers", "steps", "episodes_per_task", "episodes"):
            if ev.get(k) is not None:
                ev[k] = _int(ev[k], f"eval.{k}")
        if isinstance(ev.get("tasks"), str):
            ev["tasks"] = [t for t in ev["tasks"].split(",") if t]
        if isinstance(ev.get("id_steps"), str):
            ev["id_steps"] = [_int(x, "eval.id_steps") for x in ev["id_steps"].split(",")]
        if isinstance(ev.get("suite_args"), str):  # --set eval.suite_args=chain_length=1
            from vla_bench.registry import parse_options

            ev["suite_args"] = parse_options([x for x in ev["suite_args"].split(",") if x], "eval.suite_args")
        if isinstance(data.get("baselines"), str):
            data["baselines"] = [b for b in data["baselines"].split(",") if b]
        if data.get("baselines") is None and "baselines" in data:
            data["baselines"] = []
        if isinstance(data.get("seeds"), (int, str)):
            data["seeds"] = [s for s in str(data["seeds"]).split(",") if s]
        if "seeds" in data:
            data["seeds"] = [_int(s, "seeds") for s in data["seeds"]]
        for k in ("speed_calls", "threads", "prep_seed"):
            if k in data:
                data[k] = _int(data[k], k)
        if isinstance(data.get("ablations"), list):  # just names: their default variants
            data["ablations"] = {a: list(DEFAULT_VARIANTS.get(a, [])) for a in data["ablations"]}
        if isinstance(data.get("ablations"), str):
            data["ablations"] = {a: list(DEFAULT_VARIANTS.get(a, [])) for a in data["ablations"].split(",") if a}
        cfg = cls(**data, eval=EvalSelection(**ev))
        cfg.validate()
        return cfg

    def validate(self) -> None:
        if not self.dataset:
            raise VlaBenchError("ablate config: dataset is required (a LeRobot v3.0 dataset from vla-bench record)")
        if not (Path(self.dataset) / "meta" / "info.json").exists():
            raise VlaBenchError(f"ablate: dataset {self.dataset} is missing or incomplete (no meta/info.json); "
                                "record one with vla-bench record")
        if self.train_config and not Path(self.train_config).exists():
            raise VlaBenchError(f"ablate: train_config {self.train_config} does not exist")
        if not isinstance(self.train, dict):
            raise VlaBenchError("ablate config: train must be a mapping of TrainConfig fields")
        if not self.seeds:
            raise VlaBenchError("ablate config: seeds must list at least one seed")
        if len(set(self.seeds)) != len(self.seeds):
            raise VlaBenchError(f"ablate config: repeated seed in {self.seeds}")
        if not isinstance(self.ablations, dict) or not self.ablations:
            raise VlaBenchError(f"ablate config: ablations must map some of {', '.join(ABLATIONS)} to variant lists")
        for a, variants in self.ablations.items():
            if a not in ABLATIONS:
                raise VlaBenchError(f"ablate: unknown ablation {a!r}; choose from {', '.join(ABLATIONS)}")
            if isinstance(variants, str):
                variants = self.ablations[a] = [v for v in variants.split(",") if v]
            if not variants:
                raise VlaBenchError(f"ablate: ablation {a!r} lists no variant")
            for v in variants:
                if v not in ABLATIONS[a]:
                    raise VlaBenchError(f"ablate: unknown variant {v!r} of ablation {a!r}; choose from "
                                        f"{', '.join(ABLATIONS[a])}")
            if len(set(variants)) != len(variants):
                raise VlaBenchError(f"ablate: ablation {a!r} lists a variant twice")
        bad = [b for b in self.baselines if b not in BASELINES]
        if bad:
            raise VlaBenchError(f"ablate: unknown baseline {bad[0]!r}; choose from {', '.join(BASELINES)}")
        fixed = sorted(set(self.train) & {"mask_rule", "visual_cot"})
        if fixed:
            raise VlaBenchError(f"ablate: train sets {', '.join(fixed)}, which the variants set; leave them out")
        if "seed" in self.train:
            raise VlaBenchError("ablate: set the seeds with seeds: [..], not train.seed")
        if self.eval.workers < 0 or self.eval.steps < 1 or self.speed_calls < 0:
            raise VlaBenchError("ablate: eval.workers >= 0, eval.steps >= 1 and speed_calls >= 0 are required")
        clash = sorted(set(self.eval.policy_args) & {"checkpoint", "decoder", "mask", "steps", "image_steps",
                                                       "action_steps"})
        if clash:
            raise VlaBenchError(f"ablate: eval.policy_args sets {', '.join(clash)}, which the variants and "
                                "eval.steps / eval.id_steps decide")
        if self.eval.id_steps is not None and len(self.eval.id_steps) != 2:
            raise VlaBenchError("ablate: eval.id_steps must be [image_steps, action_steps]")
        self.base_train_config()  # unknown TrainConfig fields fail here, before anything runs

    def base_train_config(self, seed: int | None = None, model: str | None = None):
        from vla_bench.adapters.udvla.masks import RULES
        from vla_bench.adapters.udvla.train_udvla import TrainConfig

        over = dict(self.train)
        if self.threads and "threads" not in over:
            over["threads"] = self.threads
        if model is not None:
            over.update(MODELS[model])
        if seed is not None:
            over["seed"] = seed
        cfg = TrainConfig.from_yaml(self.train_config, over)
        if cfg.mask_rule not in RULES:
            raise VlaBenchError(f"ablate: unknown mask rule {cfg.mask_rule!r}")
        return cfg

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _int(v, name: str) -> int:
    try:
        return int(v)
    except (TypeError, ValueError):
        raise VlaBenchError(f"ablate config: {name} must be an integer, got {v!r}") from None


# ---------------------------------------------------------------------------------------------- plan


@dataclass(frozen=True)
class Cell:
    model: str
    decoder: str
    seed: int

    @property
    def run_name(self) -> str:
        return f"{self.model}-{self.decoder}-s{self.seed}"

    @property
    def model_dir_name(self) -> str:
        return f"{self.model}-s{self.seed}"


def plan(cfg: AblateConfig) -> list[Cell]:
    """The (model, decoder, seed) cells in run order: seed by seed, ablation by ablation, no cell twice; within a
    seed the Jacobi cell runs last (its success equals greedy AR's by construction and it is the slowest), so a
    run cut short loses it first."""
    cells: list[Cell] = []
    for seed in cfg.seeds:
        own: list[Cell] = []
        for a, variants in cfg.ablations.items():
            for v in variants:
                model, dec, _ = ABLATIONS[a][v]
                c = Cell(model, dec, seed)
                if c not in own:
                    own.append(c)
        cells += [c for c in own if c.decoder != "jacobi"] + [c for c in own if c.decoder == "jacobi"]
    return cells


def policy_options(cfg: AblateConfig, model_dir: Path, decoder: str) -> dict[str, Any]:
    opts: dict[str, Any] = {**cfg.eval.policy_args, "checkpoint": str(model_dir), "decoder": decoder}
    if decoder == "jd3p":
        opts["steps"] = cfg.eval.steps
    elif decoder == "id":
        img, act = cfg.eval.id_steps or [cfg.eval.steps, max(1, cfg.eval.steps // 2)]
        opts["image_steps"], opts["action_steps"] = int(img), int(act)
    return opts


# ---------------------------------------------------------------------------------------------- stages


class Ablation:
    def __init__(self, cfg: AblateConfig, log=None, progress: bool = False) -> None:
        self.cfg, self.progress = cfg, progress
        self.out = Path(cfg.out)
        self.out.mkdir(parents=True, exist_ok=True)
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

        root = self.out / "shared"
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
        return self.out / "models" / cell.model_dir_name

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
        model of the run)."""
        return self._evaluate(f"{name}-s{seed}", BASELINES[name], {"checkpoint": str(model_dir)}, f"baseline-{name}")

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
        evaluate(EvalConfig(suite=ev.suite, split=ev.split, policy=policy, suite_options=dict(ev.suite_args),
                            policy_options=options, episodes=ev.episodes, episodes_per_task=ev.episodes_per_task,
                            tasks=ev.tasks, workers=ev.workers, run_name=run_name,
                            allow_train_episodes=ev.allow_train_episodes,
                            results_dir=str(self.out / "runs"), episode_timeout=ev.episode_timeout,
                            progress=self.progress, label=label))
        self.log(f"eval {run_name}: done in {time.time() - t0:.0f}s")
        return run

    def _expected_episodes(self) -> int | None:
        if getattr(self, "_n_expected", None) is None:
            try:
                from vla_bench.registry import make_suite
                from vla_bench.runner import select_episodes

                ev = self.cfg.eval
                suite = make_suite(ev.suite, **dict(ev.suite_args))
                split = ev.split or suite.default_split
                self._n_expected = len(select_episodes(suite, split, ev.episodes, ev.episodes_per_task, ev.tasks))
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
               "decode_mask": "causal" if cell.decoder in ("ar", "jacobi") else pol.mask_rule,
               "visual_cot": pol.layout.future_image, "decoding": pol.decoding(), "per_call": per_call}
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
            self.cells_done[cell] = {"run": run, "model_dir": d, "speed": sp}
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


# ---------------------------------------------------------------------------------------------- reports


def reference_rows(ablation: str) -> dict[str, dict[str, str]]:
    """The paper's rows of one ablation table, by the paper's row name."""
    if ablation == "decoding":
        from vla_bench.report import reference_path

        path = reference_path("decoding.csv")
    else:
        path = REPO_ROOT / "results" / "reference" / REFERENCE_FILES[ablation]
    if not Path(path).exists():
        return {k: {"method": k, "avg_len": str(v)} for k, v in PAPER_AVG_LEN.get(ablation, {}).items()}
    with open(path, newline="") as fh:
        return {r["method"]: r for r in csv.DictReader(fh)}


def _built(run) -> dict[str, Any]:
    built = run.manifest.get("policy_built") or {}
    return (built.get("options") or {}).get("resolved") or {}


def ablation_report(cfg: AblateConfig, ablation: str, out: Path) -> dict[str, Any]:
    from vla_bench.compare import compare_runs
    from vla_bench.metrics import success_rate
    from vla_bench.report import load_runs

    refs = reference_rows(ablation)
    variants = cfg.ablations[ablation]
    choice = PAPER_CHOICE[ablation]
    rows, pairs = [], []
    shared: dict[tuple[str, str], list] = {}        # (A, B) -> each seed's paired episodes
    pooled_runs: dict[str, list] = {}               # variant -> each seed's results
    for seed in cfg.seeds:
        runs = {}
        for v in variants:
            model, dec, paper_name = ABLATIONS[ablation][v]
            cell = Cell(model, dec, seed)
            run_dir = out / "runs" / cell.run_name
            row: dict[str, Any] = {"ablation": ablation, "variant": v, "seed": seed, "model": model, "decoder": dec,
                                   "train": MODELS[model], "run": str(run_dir), "paper_row": paper_name or None}
            ref = refs.get(paper_name) if paper_name else None
            if ref:
                row["paper_avg_len"] = float(ref["avg_len"])
                if ablation == "decoding":
                    row["paper_tokens_per_s"] = float(ref["tokens_per_s"])
                    row["paper_speedup"] = float(ref["speedup"])
            mj = out / "models" / cell.model_dir_name / "udvla.json"
            if mj.exists():
                tc = json.loads(mj.read_text())["policy"]["train_config"]
                row["trained_mask"] = tc.get("mask_rule")
                row["trained_visual_cot"] = tc.get("visual_cot", True)
                row["future_offset"] = tc.get("future_offset")
                row["trained_steps"] = json.loads(mj.read_text())["policy"].get("trained_steps")
            ts = out / "models" / cell.model_dir_name / "train_summary.json"
            if ts.exists():
                s = json.loads(ts.read_text())
                row["loss_last50"] = s.get("loss_last50")
                row["sequence_tokens"] = s.get("sequence_tokens")
                row["gen_window"] = s.get("gen_window")
            sp = out / "speed" / f"{cell.run_name}.json"
            if sp.exists():
                row["speed"] = json.loads(sp.read_text())
            if (run_dir / "manifest.json").exists() and (run_dir / "episodes.jsonl").exists():
                run = load_runs([run_dir])[0]
                runs[v] = run
                r = success_rate(run.results)
                row.update({"n": r.n, "successes": r.k, "rate": r.value if r.n else None, "ci95": list(r.ci),
                            "errors": sum(e.error is not None for e in run.results)})
                b = _built(run)
                row["decode_mask"] = "causal" if dec in ("ar", "jacobi") else b.get("mask")
                row["decode_visual_cot"] = b.get("visual_cot")
                row["decode_steps"] = b.get("steps") if dec == "jd3p" else (b.get("id_steps") if dec == "id" else None)
                row["decoding"] = b.get("decoding")  # temperature, schedule, confidence, after_eoa (None: older run)
            else:
                row.update({"n": 0, "successes": 0, "rate": None, "ci95": None, "pending": True})
            rows.append(row)
        for bname in cfg.baselines:
            run_dir = out / "runs" / f"{bname}-s{seed}"
            row = {"ablation": ablation, "variant": f"baseline:{bname}", "seed": seed, "model": None,
                   "decoder": None, "policy": BASELINES[bname], "run": str(run_dir), "baseline": True}
            if (run_dir / "manifest.json").exists() and (run_dir / "episodes.jsonl").exists():
                brun = load_runs([run_dir])[0]
                r = success_rate(brun.results)
                row.update({"n": r.n, "successes": r.k, "rate": r.value if r.n else None, "ci95": list(r.ci),
                            "errors": sum(e.error is not None for e in brun.results)})
                for v in [v for v in variants if v in runs]:
                    try:
                        c = compare_runs(brun, runs[v])
                    except VlaBenchError as exc:
                        pairs.append({"seed": seed, "a": row["variant"], "b": v, "error": str(exc)})
                        continue
                    pairs.append({"seed": seed, "a": row["variant"], "b": v, **_pair(c.success)})
                    shared.setdefault((row["variant"], v), []).append(c.shared)
            else:
                row.update({"n": 0, "successes": 0, "rate": None, "ci95": None, "pending": True})
            rows.append(row)
        names = [v for v in variants if v in runs]
        for i, va in enumerate(names):
            for vb in names[i + 1:]:
                a, b = (va, vb) if vb == choice or va != choice else (vb, va)  # B = the paper's choice
                try:
                    c = compare_runs(runs[a], runs[b])
                except VlaBenchError as exc:
                    pairs.append({"seed": seed, "a": a, "b": b, "error": str(exc)})
                    continue
                pairs.append({"seed": seed, "a": a, "b": b, **_pair(c.success)})
                shared.setdefault((a, b), []).append(c.shared)
        for v, run in runs.items():
            pooled_runs.setdefault(v, []).append(run.results)
    pooled = _pooled(cfg, variants, pooled_runs, shared)
    return {"ablation": ablation, "paper_choice": choice, "variants": variants, "seeds": cfg.seeds, "rows": rows,
            "paired": pairs, "pooled": pooled,
            "config": {"dataset": cfg.dataset, "train_config": cfg.train_config, "train": cfg.train,
                       "eval": dataclasses.asdict(cfg.eval), "speed_calls": cfg.speed_calls, "threads": cfg.threads},
            "paper_ordering_worst_to_best": [v for v in DEFAULT_VARIANTS[ablation] if v in variants]}


def _pooled(cfg: AblateConfig, variants: list[str], results: dict[str, list], shared: dict) -> dict[str, Any] | None:
    """With several seeds: each variant's episodes of every seed together (n = seeds x episodes), and each pair
    compared over (seed, episode) pairs. Only variants (and pairs) finished in every seed are pooled."""
    from vla_bench.compare import paired_success
    from vla_bench.metrics import success_rate

    k = len(cfg.seeds)
    if k < 2:
        return None
    rows = []
    for v in variants:
        if len(results.get(v, [])) == k:
            r = success_rate([e for res in results[v] for e in res])
            rows.append({"variant": v, "n": r.n, "successes": r.k, "rate": r.value if r.n else None,
                         "ci95": list(r.ci)})
    pairs = [{"a": a, "b": b, **_pair(paired_success([p for seed_pairs in per_seed for p in seed_pairs]))}
             for (a, b), per_seed in shared.items() if len(per_seed) == k]
    return {"seeds": cfg.seeds, "rows": rows, "paired": pairs}


def _pair(s: dict[str, Any]) -> dict[str, Any]:
    return {"n": s["n"], "a_rate": s["a"]["rate"], "b_rate": s["b"]["rate"], "diff": s["diff"], "ci95": s["ci"],
            "both": s["both"], "a_only": s["a_only"], "b_only": s["b_only"], "neither": s["neither"],
            "p_value": s["p_value"], "test": s["test"], "ci_method": s["ci_method"]}


def _pct(v) -> str:
    return "–" if v is None else f"{100 * v:.1f}%"


def _ci(ci) -> str:
    return "–" if not ci else f"[{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"


TITLES = {"attention": "Attention mask (paper Table 5)", "visual_cot": "Visual chain of thought (paper Table 6)",
          "decoding": "Decoding (paper Table 7)"}


def report_markdown(rep: dict[str, Any]) -> str:
    a = rep["ablation"]
    ev = rep["config"]["eval"]
    lines = [f"### {TITLES[a]}", "",
             f"{ev['suite']} {ev.get('split') or ''}, suite args {ev.get('suite_args') or {}}, "
             f"{ev.get('episodes_per_task') or '-'} episodes per task of "
             f"{', '.join(ev.get('tasks') or ['all tasks'])}; JD3P {ev['steps']} steps. Success: the episode's "
             "success (with chain_length=1: the first subtask), Wilson 95% interval. Paper: CALVIN ABCD->D avg. "
             "len. (8B model), not comparable in scale, only in ordering.", ""]
    head = ["variant", "seed", "model (trained mask, visual CoT)", "decoder (decode mask)", "success", "95% CI",
            "n", "calls/s", "forwards/call", "FAST valid", "paper avg. len."]
    if a == "decoding":
        head.append("paper tokens/s")
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rep["rows"]:
        sp = r.get("speed") or {}
        if r.get("baseline"):
            cells = [r["variant"], str(r["seed"]), f"`{r['policy'].split(':')[-1]}` (constant chunk)", "–",
                     "pending" if r.get("pending") else f"{_pct(r['rate'])} ({r['successes']}/{r['n']})",
                     _ci(r.get("ci95")), str(r["n"]), "–", "–", "–", "–"] + (["–"] if a == "decoding" else [])
            lines.append("| " + " | ".join(cells) + " |")
            continue
        model = f"{r['model']} ({r.get('trained_mask', '?')}, {'yes' if r.get('trained_visual_cot', True) else 'no'}"
        if r.get("future_offset") is not None and r.get("trained_visual_cot", True):
            model += f", +{r['future_offset']}"
        model += ")"
        cells = [r["variant"], str(r["seed"]), model, f"{r['decoder']} ({r.get('decode_mask', '?')})",
                 "pending" if r.get("pending") else f"{_pct(r['rate'])} ({r['successes']}/{r['n']})",
                 _ci(r.get("ci95")), str(r["n"]),
                 f"{sp['calls_per_s']:.2f}" if sp.get("calls_per_s") else "–",
                 f"{sp['forwards_per_call']:.1f}" if sp.get("forwards_per_call") else "–",
                 f"{sp['fast_decodes'] - sp['fast_fallbacks']}/{sp['fast_decodes']}" if sp.get("fast_decodes") else "–",
                 f"{r['paper_avg_len']:.2f}" if r.get("paper_avg_len") is not None else "–"]
        if a == "decoding":
            cells.append(f"{r['paper_tokens_per_s']:.1f}" if r.get("paper_tokens_per_s") is not None else "–")
        lines.append("| " + " | ".join(cells) + " |")
    if rep["paired"]:
        lines += ["", "Paired on identical episodes (`vla_bench.compare`; B - A, Newcombe 95% interval, exact McNemar "
                  "p):", "", "| seed | A | B | n | A only | B only | B - A | 95% CI | p |", "|---|---|---|---|---|---|---|---|---|"]
        for p in rep["paired"]:
            if "error" in p:
                lines.append(f"| {p['seed']} | {p['a']} | {p['b']} | – | – | – | – | – | {p['error'][:60]} |")
                continue
            lines.append(f"| {p['seed']} | {p['a']} | {p['b']} | {p['n']} | {p['a_only']} | {p['b_only']} | "
                         f"{100 * p['diff']:+.1f} pts | {_ci(p['ci95'])} | {p['p_value']:.3f} |")
    pooled = rep.get("pooled")
    if pooled and pooled["rows"]:
        seeds = ", ".join(str(x) for x in pooled["seeds"])
        lines += ["", f"Seeds {seeds} pooled (each seed's episodes together; pairs over (seed, episode)):", "",
                  "| variant | success | 95% CI | n |", "|---|---|---|---|"]
        lines += [f"| {r['variant']} | {_pct(r['rate'])} ({r['successes']}/{r['n']}) | {_ci(r['ci95'])} | {r['n']} |"
                  for r in pooled["rows"]]
        if pooled["paired"]:
            lines += ["", "| A | B | n | A only | B only | B - A | 95% CI | p |", "|---|---|---|---|---|---|---|---|"]
            lines += [f"| {p['a']} | {p['b']} | {p['n']} | {p['a_only']} | {p['b_only']} | {100 * p['diff']:+.1f} pts "
                      f"| {_ci(p['ci95'])} | {p['p_value']:.3f} |" for p in pooled["paired"]]
    return "\n".join(lines) + "\n"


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
