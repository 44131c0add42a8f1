"""`vla-bench ablate`'s configuration: the variant tables (which model fields and decoder each variant sets), the
paper's numbers and choices, and ``AblateConfig`` / ``EvalSelection`` (the YAML file, presets, ``--set``)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vla_bench.runner import Selection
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
    # the release's block mask (`build_blockwise_attn_mask`): current views, future views and actions one
    # bidirectional block, which the paper's 4.64 was measured with (docs/udvla.md)
    "released": {"mask_rule": "released"},
}
# the fields a model variant may change and still share the base config's prep (normaliser, FAST, VQ, codes)
SEQUENCE_ONLY_FIELDS = {"mask_rule", "visual_cot", "future_offset", "seed"}

# decoding -> (decoder, the policy options it sets on top of the cell's steps). The four plain names decode with
# each decoder's defaults (AR and Jacobi greedy; JD3P and ID at temperature 1, the ``paper`` variant: literal
# schedule, max-probability confidence, slots after EOA frozen), as the decoding ablation always has. The others
# are the matched settings of ``decoding_matched``: greedy JD3P at 24 / 48 / T steps (T = the generated window's
# length, ``steps=window``) under either schedule, sampled AR, greedy ID.
DECODINGS: dict[str, tuple[str, dict[str, Any]]] = {
    "ar": ("ar", {}), "jacobi": ("jacobi", {}), "id": ("id", {}), "jd3p": ("jd3p", {}),
    "ar-t1": ("ar", {"temperature": 1.0}),
    "id-greedy": ("id", {"temperature": 0.0}),
    **{f"jd3p-greedy-{n}-{sched}": ("jd3p", {"temperature": 0.0, "steps": n, "schedule": sched})
       for sched in ("literal", "release") for n in (24, 48, "window")},
}

# ablation -> variant -> (model, decoding, the paper's row name)
ABLATIONS: dict[str, dict[str, tuple[str, str, str]]] = {
    "attention": {"causal": ("causal", "jd3p", "Causal"),
                  "bidirectional": ("bidirectional", "jd3p", "Bidirectional"),
                  "hybrid": ("hybrid", "jd3p", "Hybrid"),
                  "released": ("released", "jd3p", "")},
    "visual_cot": {"null": ("actions_only", "jd3p", "Null"),
                   "current_image": ("current_image", "jd3p", "Current Image"),
                   "future_image": ("hybrid", "jd3p", "Future Image"),
                   "future_image_k20": ("future_k20", "jd3p", "")},
    "decoding": {"ar": ("causal", "ar", "AR"), "jacobi": ("causal", "jacobi", "Jacobi"),
                 "id": ("hybrid", "id", "ID"), "jd3p": ("hybrid", "jd3p", "JD3P")},
    # every decoder on ONE model (causal: AR needs it, and JD3P's 45.3% vs AR's 68.8% was measured on it) under
    # matched settings, each paired with greedy AR
    "decoding_matched": {
        "ar": ("causal", "ar", "AR"), "ar_t1": ("causal", "ar-t1", ""), "jd3p_t1": ("causal", "jd3p", ""),
        **{f"jd3p_greedy_{n}_{sched}": ("causal", f"jd3p-greedy-{n}-{sched}", "")
           for sched in ("literal", "release") for n in (24, 48, "window")},
        "id_greedy": ("causal", "id-greedy", "")},
}
DEFAULT_VARIANTS = {"attention": ["causal", "bidirectional", "hybrid", "released"],
                    "visual_cot": ["null", "future_image"], "decoding": ["ar", "jacobi", "id", "jd3p"],
                    "decoding_matched": list(ABLATIONS["decoding_matched"])}
# the ablations a config runs when it names none (decoding_matched is asked for by name, as the presets do)
PAPER_ABLATIONS = ("attention", "visual_cot", "decoding")
# the paper's own choice in each ablation: every other variant is compared with it (B = this, A = the other)
PAPER_CHOICE = {"attention": "hybrid", "visual_cot": "future_image", "decoding": "jd3p", "decoding_matched": "ar"}
# ablations whose pairs are all against one reference variant, which is A (B - A > 0: B beats the reference);
# the others pair every two variants
PAIRED_AGAINST = {"decoding_matched": "ar"}
# baselines evaluated on the same episodes and added to every table (A in a pair with each variant): name ->
# (policy, what its options come from: "checkpoint" = the seed's last model, "data" = the recording, "" = none).
# midpoint is the chunk of an invalid FAST decode; the others are the floors of `vla-bench list`.
BASELINES: dict[str, tuple[str, str]] = {
    "midpoint": ("vla_bench.adapters.udvla.train_report:MidpointPolicy", "checkpoint"),
    "constant": ("constant", "data"), "mean-trajectory": ("mean-trajectory", "data"),
    "random": ("random", ""), "zero": ("zero", ""),
}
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
# ``--preset medium``: the run of benchmarks/ABLATIONS.md sized to the budget (3 h on 2 cores, one process
# per seed: ``make ablate``): 1500 steps (train-demo's model learned valid FAST by 2500; 400 did not), hidden 96
# (0.55 s/step on one core with the other busy, 0.72 at hidden 128), 2 seeds, 4 episodes per task (32 per cell).
_MEDIUM_TRAIN = {"hidden_size": 96, "intermediate_size": 288, "layers": 4, "heads": 4, "kv_heads": 2, "steps": 1500,
                 "batch_size": 16, "checkpoint_every": 250, "holdout_episodes": 0}
_CALVIN_EVAL = {"suite": "calvin", "split": "D_D", "suite_options": {"chain_length": 1}, "tasks": CALVIN_ARTICULATED,
                "episodes_per_task": 4, "workers": 1, "steps": 24, "id_steps": [24, 12]}
PRESETS: dict[str, dict[str, Any]] = {  # (deep-copied when used)
    "medium": {
        "train_config": "docs/train-demo.yaml",
        "train": _MEDIUM_TRAIN,
        "seeds": [0, 1],
        "ablations": {"attention": ["causal", "bidirectional", "hybrid", "released"],
                      "visual_cot": ["null", "future_image"], "decoding": ["ar", "jacobi", "id", "jd3p"],
                      "decoding_matched": list(ABLATIONS["decoding_matched"])},
        "eval": _CALVIN_EVAL,
        "speed_calls": 12, "threads": 1, "l1_samples": 24,
    },
    # ``--preset heldout``: the attention and visual-CoT models of ``medium`` (``--set models_dir=...``: no
    # retraining) on the protocol of docs/training.md: CALVIN sequences 10..13 of each task, which the
    # train-demo recording (0..9) does not hold, so the runner refuses a recorded one, beside every floor
    "heldout": {
        "train_config": "docs/train-demo.yaml",
        "train": _MEDIUM_TRAIN,  # the same models: found trained in models_dir
        "seeds": [0, 1],
        "ablations": {"attention": ["causal", "bidirectional", "hybrid", "released"],
                      "visual_cot": ["null", "future_image"]},
        "eval": {**_CALVIN_EVAL, "episodes_per_task": None, "episode_range_per_task": "10:14",
                 "allow_train_episodes": False},
        "baselines": ["midpoint", "constant", "mean-trajectory", "random", "zero"],
        "speed_calls": 0, "threads": 1,
    },
    "small": {
        "train_config": "docs/train-demo.yaml",
        "train": {**_MEDIUM_TRAIN, "steps": 400, "warmup": 40, "vq_steps": 400, "checkpoint_every": 100},
        "seeds": [0],
        "ablations": {"attention": ["causal", "bidirectional", "hybrid"], "visual_cot": ["null", "future_image"],
                      "decoding": ["ar", "jacobi", "id", "jd3p"]},
        "eval": {**_CALVIN_EVAL, "episodes_per_task": 1},
        "speed_calls": 6, "threads": 1,
    },
}


# ---------------------------------------------------------------------------------------------- config


@dataclass(kw_only=True)
class EvalSelection(Selection):
    """Which episodes every variant is evaluated on (identical for all: a ``vla_bench.runner.Selection``, with
    the held-out ranges and ids of ``eval``) and how. ``suite_args`` is accepted as the older spelling of
    ``suite_options`` in a config file."""

    suite: str = "calvin"
    split: str | None = "D_D"
    suite_options: dict[str, Any] = field(default_factory=lambda: {"chain_length": 1})
    episodes_per_task: int | None = 4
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
    ablations: dict[str, list[str]] = field(default_factory=lambda: {k: list(DEFAULT_VARIANTS[k])
                                                                     for k in PAPER_ABLATIONS})
    eval: EvalSelection = field(default_factory=EvalSelection)
    speed_calls: int = 6               # decoding calls timed per cell (same dataset observations for every cell)
    baselines: list[str] = field(default_factory=lambda: ["midpoint"])  # see BASELINES ([] for none)
    # where the trained models are (default OUT/models; their shared prep beside it, in ../shared): another run's
    # folder reuses its models, e.g. to evaluate them on other episodes into another OUT without retraining
    models_dir: str | None = None
    # action-chunk L1 per cell: on l1_samples frames of this recording (held-out frames: episodes the models were
    # not trained on; default the training dataset, reported as such), 0 = not measured
    l1_data: str | None = None
    l1_samples: int = 0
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
        ev = dict(ev)
        if "suite_args" in ev:  # the older spelling
            if "suite_options" in ev:
                raise VlaBenchError("ablate config: eval has both suite_args and suite_options; keep suite_options")
            ev["suite_options"] = ev.pop("suite_args")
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
        if isinstance(ev.get("suite_options"), str):  # --set eval.suite_options=chain_length=1
            from vla_bench.registry import parse_options

            ev["suite_options"] = parse_options([x for x in ev["suite_options"].split(",") if x],
                                                "eval.suite_options")
        if isinstance(data.get("baselines"), str):
            data["baselines"] = [b for b in data["baselines"].split(",") if b]
        if data.get("baselines") is None and "baselines" in data:
            data["baselines"] = []
        if isinstance(data.get("seeds"), (int, str)):
            data["seeds"] = [s for s in str(data["seeds"]).split(",") if s]
        if "seeds" in data:
            data["seeds"] = [_int(s, "seeds") for s in data["seeds"]]
        for k in ("speed_calls", "threads", "prep_seed", "l1_samples"):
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
        if self.l1_data and not (Path(self.l1_data) / "meta" / "info.json").exists():
            raise VlaBenchError(f"ablate: l1_data {self.l1_data} is missing or incomplete (no meta/info.json)")
        if self.l1_samples < 0:
            raise VlaBenchError("ablate: l1_samples must be >= 0")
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
    decoder: str   # a decoding of ``DECODINGS``: the decoder's name, or a decoder under matched settings
    seed: int

    @property
    def decoder_kind(self) -> str:
        """ar, jacobi, id or jd3p."""
        return DECODINGS[self.decoder][0]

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
        cells += [c for c in own if c.decoder_kind != "jacobi"] + [c for c in own if c.decoder_kind == "jacobi"]
    return cells


def policy_options(cfg: AblateConfig, model_dir: Path, decoding: str) -> dict[str, Any]:
    """The udvla options of one cell: the decoding's decoder and settings (``DECODINGS``) over the run's steps."""
    decoder, settings = DECODINGS[decoding]
    opts: dict[str, Any] = {**cfg.eval.policy_args, "checkpoint": str(model_dir), "decoder": decoder}
    if decoder == "jd3p":
        opts["steps"] = cfg.eval.steps
    elif decoder == "id":
        img, act = cfg.eval.id_steps or [cfg.eval.steps, max(1, cfg.eval.steps // 2)]
        opts["image_steps"], opts["action_steps"] = int(img), int(act)
    return {**opts, **settings}


def baseline_options(cfg: AblateConfig, name: str, model_dir: Path) -> tuple[str, dict[str, Any]]:
    policy, source = BASELINES[name]
    opts = {"checkpoint": {"checkpoint": str(model_dir)}, "data": {"data": cfg.dataset}, "": {}}[source]
    return policy, opts
