"""``LeRobotPolicy``: a LeRobot ``pretrained_model`` folder (``lerobot-train``'s
``checkpoints/<step>/pretrained_model``: config.json, model.safetensors and the saved pre/post-processor
pipelines with their normaliser stats) evaluated as a vla-bench policy.

Loading is LeRobot's own: ``PreTrainedConfig.from_pretrained``, ``policies.factory.get_policy_class`` and
``make_pre_post_processors(pretrained_path=...)``, as ``lerobot-eval`` does it, so normalisation is exactly what
training saved. Each call maps our ``Observation`` to LeRobot's batch keys from the policy's ``input_features``:

* ``observation.images.<camera>``: ``obs.images[<camera>]`` (the names ``vla-bench record`` writes), resized
  to the feature's size with PIL bicubic as ``vla-bench record`` stored it, float CHW in [0, 1]; another
  mapping with ``cameras={<lerobot camera>: <suite camera>}``;
* ``observation.state``: ``obs.proprio``; ``task``: ``obs.instruction``.

Execution (``execution=``):

* ``chunk`` (the default where it is exact: the policy has ``predict_action_chunk``, one observation step and
  no temporal ensembling: ACT; SmolVLA and pi0 queue the same way, untested here): ``predict_action_chunk(batch)[:, :n_action_steps]`` for
  all sessions of a batch in one forward pass, returned as a chunk that the runner executes open loop. That is
  what ``select_action`` does (it queues that slice and pops one action a step), without rendering the frames
  it would not read.
* ``step`` (ACT with ``temporal_ensemble_coeff``, Diffusion's observation history, ...): ``select_action`` one
  action a call, on a per-session copy of the policy (shared weights, its own queues).

Options: ``path``, ``device``, ``execution``, ``n_action_steps`` (actions executed per chunk), ``cameras``, and
``overrides`` (inference-time config fields, e.g. ``{temporal_ensemble_coeff: 0.01}`` with ``n_action_steps=1``).
``policy.reset()`` runs at every session reset (an episode; for CALVIN every subtask, as its protocol resets).
"""
from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np

from vla_bench.policy import Session, SessionPolicy
from vla_bench.types import Observation, VlaBenchError

IMAGE_PREFIX = "observation.images."
STATE_KEY = "observation.state"
EXECUTIONS = ("auto", "chunk", "step")
INSTALL_HINT = ("LeRobot pins torch<2.11, so it has its own venv: build it with `make install-lerobot` and run "
                "under --policy-python .venv-lerobot/bin/python (docs/lerobot.md)")


def _import_lerobot():
    """LeRobot's loading API, imported here only (the core and this module's import never need it)."""
    try:
        import torch
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.configs.types import FeatureType
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    except ImportError as exc:
        raise VlaBenchError(f"lerobot: LeRobot is not importable here ({exc}); {INSTALL_HINT}") from None
    return torch, PreTrainedConfig, FeatureType, get_policy_class, make_pre_post_processors


def find_pretrained(path: str | Path) -> Path:
    """The ``pretrained_model`` folder of ``path``: that folder itself, a checkpoint folder
    (``checkpoints/000020``) holding one, or a ``lerobot-train`` output folder (its ``checkpoints/last``)."""
    root = Path(path).expanduser()
    if not root.exists():
        raise VlaBenchError(f"lerobot: {root} does not exist (pass --policy-arg path=<lerobot-train output or its "
                            "checkpoints/<step>/pretrained_model folder>)")
    for cand in (root, root / "pretrained_model", root / "checkpoints" / "last" / "pretrained_model"):
        if (cand / "config.json").is_file():
            break
    else:
        held = sorted(p.name for p in root.iterdir())[:8] if root.is_dir() else []
        raise VlaBenchError(f"lerobot: {root} is not a LeRobot pretrained_model folder (no config.json there, nor in "
                            f"pretrained_model/ or checkpoints/last/pretrained_model/); it holds "
                            f"{', '.join(held) if held else 'nothing'}")
    missing = [f for f in ("model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json")
               if not (cand / f).is_file()]
    if missing:
        raise VlaBenchError(f"lerobot: {cand} lacks {', '.join(missing)} (a checkpoint saved by LeRobot >= 0.4 "
                            "has its model and its pre/post-processor pipelines with their normaliser stats)")
    return cand.resolve()  # `checkpoints/last` is a link that moves on: record the step it points to


def _parse_cameras(cameras: Any) -> dict[str, str]:
    """``cameras`` option: {lerobot camera: suite camera}, as a map or "top=rgb_static,wrist=rgb_gripper"."""
    if cameras is None:
        return {}
    if isinstance(cameras, str):
        pairs = [p.partition("=") for p in cameras.split(",") if p.strip()]
        if any(not sep for _, sep, _ in pairs):
            raise VlaBenchError(f"lerobot: cameras={cameras!r}: write it as lerobot_camera=suite_camera[,...]")
        cameras = {k.strip(): v.strip() for k, _, v in pairs}
    if not isinstance(cameras, dict):
        raise VlaBenchError(f"lerobot: cameras must map LeRobot camera names to the suite's, got {cameras!r}")
    return {str(k).removeprefix(IMAGE_PREFIX): str(v) for k, v in cameras.items()}


class LeRobotPolicy(SessionPolicy):
    name = "lerobot"
    cameras = None      # the suite's cameras; only those the policy reads are rendered (lazy images)
    image_size = None   # the suite's own size: images are resized here as `vla-bench record` stored them

    def __init__(self, path: str, device: str = "cpu", execution: str = "auto", n_action_steps: int | None = None,
                 cameras: Any = None, overrides: dict[str, Any] | None = None):
        if execution not in EXECUTIONS:
            raise VlaBenchError(f"lerobot: execution must be one of {', '.join(EXECUTIONS)}, got {execution!r}")
        folder = find_pretrained(path)
        torch, PreTrainedConfig, FeatureType, get_policy_class, make_pre_post_processors = _import_lerobot()
        if str(device).startswith("cuda") and not torch.cuda.is_available():
            raise VlaBenchError(f"lerobot: device={device!r} but torch sees no CUDA device")
        self.torch = torch
        self.folder, self.device = folder, str(device)
        cfg = PreTrainedConfig.from_pretrained(folder)
        cfg.pretrained_path, cfg.device = str(folder), self.device
        if n_action_steps is not None:
            chunk = getattr(cfg, "chunk_size", None)
            if not isinstance(n_action_steps, int) or n_action_steps < 1 or (chunk and n_action_steps > chunk):
                raise VlaBenchError(f"lerobot: n_action_steps must be an integer in 1..{chunk or 'chunk_size'}, "
                                    f"got {n_action_steps!r}")
            cfg.n_action_steps = n_action_steps
        if overrides is not None and not isinstance(overrides, dict):
            raise VlaBenchError(f"lerobot: overrides must map config fields to values, got {overrides!r}")
        for k, v in (overrides or {}).items():  # inference-time fields, e.g. ACT's temporal_ensemble_coeff
            if not hasattr(cfg, k):
                raise VlaBenchError(f"lerobot: the {cfg.type} config has no field {k!r} (see {folder / 'config.json'})")
            setattr(cfg, k, v)
        self.cfg = cfg
        try:
            self.model = get_policy_class(cfg.type).from_pretrained(folder, config=cfg)
            # the pipelines saved beside the weights: normaliser stats as trained; device as asked here
            self.pre, self.post = make_pre_post_processors(
                cfg, pretrained_path=str(folder), preprocessor_overrides={"device_processor": {"device": self.device}})
        except (OSError, ValueError, KeyError, RuntimeError) as exc:
            raise VlaBenchError(f"lerobot: could not load the {cfg.type} policy in {folder}: "
                                f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}") from None
        self.model.eval()
        feats = dict(cfg.input_features)
        self.image_keys = [k for k, f in feats.items() if f.type is FeatureType.VISUAL]
        self.image_shapes = {k: tuple(feats[k].shape) for k in self.image_keys}  # (C, H, W)
        self.state_dim = int(feats[STATE_KEY].shape[0]) if STATE_KEY in feats else None
        unknown = sorted(set(feats) - set(self.image_keys) - {STATE_KEY})
        if unknown:  # e.g. observation.environment_state: no Observation field says what it was trained on
            raise VlaBenchError(f"lerobot: the policy reads {', '.join(unknown)}, which vla-bench does not provide "
                                f"(it gives {IMAGE_PREFIX}<camera> from the cameras and {STATE_KEY} from proprio)")
        self.camera_map = _parse_cameras(cameras)
        stray = sorted(set(self.camera_map) - {k.removeprefix(IMAGE_PREFIX) for k in self.image_keys})
        if stray:
            raise VlaBenchError(f"lerobot: cameras names {', '.join(stray)}, which the policy does not read; it reads "
                                f"{', '.join(self.image_keys) or 'no image'}")
        self.sources = {k: self.camera_map.get(k.removeprefix(IMAGE_PREFIX), k.removeprefix(IMAGE_PREFIX))
                        for k in self.image_keys}
        out = cfg.output_features.get("action")
        if out is None:
            raise VlaBenchError(f"lerobot: the policy in {folder} has no 'action' output feature")
        self.action_dim = int(out.shape[0])
        chunks = (hasattr(self.model, "predict_action_chunk") and getattr(cfg, "n_action_steps", None)
                  and getattr(cfg, "temporal_ensemble_coeff", None) is None and getattr(cfg, "n_obs_steps", 1) == 1)
        if execution == "chunk" and not chunks:
            raise VlaBenchError(f"lerobot: execution=chunk is not exact for this {cfg.type} policy (temporal "
                                "ensembling, an observation history or no predict_action_chunk): use execution=step")
        self.execution = ("chunk" if chunks else "step") if execution == "auto" else execution
        self._options.update(path=str(folder), device=self.device, execution=self.execution)

    @classmethod
    def training_episodes(cls, path: str | None = None, **_: Any) -> dict[str, Any] | None:
        """The episodes the checkpoint was trained on, read without LeRobot: ``lerobot-train`` saves its
        ``train_config.json`` beside the weights, whose ``dataset.root`` is a ``vla-bench record`` dataset that
        names its episodes (``dataset.episodes``: the subset trained on). The runner refuses to evaluate on
        them (``--allow-train-episodes``). None when that cannot be told (e.g. a dataset recorded elsewhere)."""
        import json

        from vla_bench.record import dataset_source

        if not path:
            return None
        try:
            folder = find_pretrained(path)
            train = json.loads((folder / "train_config.json").read_text())
        except (VlaBenchError, OSError, ValueError):
            return None  # loading the policy says what is wrong with the folder
        ds = train.get("dataset") if isinstance(train, dict) else None
        src = dataset_source(ds["root"]) if isinstance(ds, dict) and ds.get("root") else None
        if src is None:
            return None
        chosen = ds.get("episodes")
        if isinstance(chosen, list):  # LeRobot episode index i is the dataset's i-th recorded episode id
            ids = src["episode_ids"]
            src["episode_ids"] = [ids[i] for i in chosen if isinstance(i, int) and 0 <= i < len(ids)]
        return src

    # ---- sessions
    def reset(self, session: Session) -> None:
        spec = session.action_spec
        if spec.dim != self.action_dim:
            raise VlaBenchError(f"lerobot: the policy's actions have {self.action_dim} dimensions, this suite's "
                                f"{spec.dim} ({spec.names and ', '.join(spec.names) or 'its action space'}): train "
                                "on a recording of this suite")
        if self.execution == "step":
            clone = session.state.get("model")
            if clone is None:
                clone = session.state["model"] = self._session_copy()
            clone.reset()
        else:
            self.model.reset()  # nothing queued between calls in chunk mode; kept for policies that reset state

    def _session_copy(self):
        """The model with its own per-episode state (action queue, ensembler, observation history) and shared
        weights: nn.Module's shallow copy shares parameters and submodules; plain attributes are copied."""
        torch = self.torch
        clone = copy.copy(self.model)
        shared = {"_parameters", "_buffers", "_modules", "_non_persistent_buffers_set", "config"}
        for k, v in list(vars(self.model).items()):
            if k in shared or k.endswith("hooks") or isinstance(v, (torch.nn.Module, torch.Tensor)):
                continue
            object.__setattr__(clone, k, copy.deepcopy(v))  # e.g. ACT's temporal_ensembler, Diffusion's _queues
        return clone

    # ---- observation -> LeRobot batch
    def _image(self, key: str, obs: Observation):
        cam = self.sources[key]
        if cam not in obs.images:
            have = sorted(obs.images)
            wants = ", ".join(f"{k} (camera {self.sources[k]!r})" for k in self.image_keys)
            free = [c for c in have if c not in self.sources.values()] or have or ["CAMERA"]  # an example only
            raise VlaBenchError(
                f"lerobot: the policy reads {wants}; the observation has no camera {cam!r} (it has: "
                f"{', '.join(have) or 'no camera'}): map them with --policy-arg "
                f"cameras='{{{key.removeprefix(IMAGE_PREFIX)}: {free[0]}}}'")
        img = np.asarray(obs.images[cam])
        if img.ndim != 3 or img.shape[2] != 3:
            raise VlaBenchError(f"lerobot: camera {cam!r} gives an image of shape {img.shape}, not (H, W, 3)")
        _, h, w = self.image_shapes[key]
        if img.shape[:2] != (h, w):  # as `vla-bench record` stored it (record._resize: PIL bicubic)
            from PIL import Image

            img = np.asarray(Image.fromarray(img.astype(np.uint8)).resize((w, h), Image.BICUBIC))
        t = self.torch.from_numpy(np.array(img, dtype=np.uint8)).permute(2, 0, 1)  # a copy: frames are read-only
        return t.to(self.torch.float32) / 255.0

    def _frame(self, obs: Observation) -> dict[str, Any]:
        item: dict[str, Any] = {k: self._image(k, obs) for k in self.image_keys}
        if self.state_dim is not None:
            state = np.asarray(obs.proprio, dtype=np.float32).reshape(-1)
            if state.shape[0] != self.state_dim:
                raise VlaBenchError(f"lerobot: the policy's {STATE_KEY} has {self.state_dim} dimensions, this "
                                    f"suite's proprio {state.shape[0]}: train on a recording of this suite")
            item[STATE_KEY] = self.torch.from_numpy(state)
        item["task"] = obs.instruction
        return item

    def _batch(self, observations: list[Observation]) -> dict[str, Any]:
        frames = [self._frame(o) for o in observations]
        batch = {k: self.torch.stack([f[k] for f in frames]) for k in frames[0] if k != "task"}
        batch["task"] = [f["task"] for f in frames]
        return self.pre(batch)

    def _actions(self, action) -> np.ndarray:
        arr = self.post(action).detach().to("cpu", self.torch.float64).numpy()
        if arr.shape[-1] != self.action_dim:  # a post-processor that changed the size: say so, not a shape error
            raise VlaBenchError(f"lerobot: the post-processor returned actions of size {arr.shape[-1]}, the policy's "
                                f"action feature has {self.action_dim}")
        return arr

    # ---- acting
    def act_batch(self, sessions: list[Session], observations: list[Observation]) -> list[np.ndarray]:
        torch = self.torch
        with torch.inference_mode():
            if self.execution == "chunk":  # one forward pass for the whole batch
                n = int(self.cfg.n_action_steps)
                chunks = self.model.predict_action_chunk(self._batch(observations))[:, :n]  # (B, n, dim)
                return list(self._actions(chunks))
            out = []
            for s, o in zip(sessions, observations):
                action = s.state["model"].select_action(self._batch([o]))  # (1, dim)
                out.append(self._actions(action)[0])
            return out

    def config(self) -> dict[str, Any]:
        import lerobot

        return {**self.options(), "type": self.cfg.type, "lerobot": getattr(lerobot, "__version__", "?"),
                "torch": self.torch.__version__, "input_features": {k: list(f.shape) for k, f in
                                                                   self.cfg.input_features.items()},
                "action_dim": self.action_dim, "n_action_steps": getattr(self.cfg, "n_action_steps", None),
                "chunk_size": getattr(self.cfg, "chunk_size", None), "cameras": self.sources}

    def close(self) -> None:
        self.model = None
