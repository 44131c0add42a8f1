# LeRobot loop (issue #28, docs/lerobot.md): a third venv, .venv-lerobot, with LeRobot's own code for
# tests/test_lerobot_loop.py and for `--policy lerobot --policy-python .venv-lerobot/bin/python`. Included from the Makefile.
# LeRobot 0.4.x pins torch<2.11, so it cannot share .venv (torch 2.13). PyPI's only torch<2.11 for Linux x86-64
# is the CUDA build (about 3 GB with its nvidia-* wheels); it runs on a CPU. Built once (the stamp), then cached.
LEROBOT_VENV := .venv-lerobot
LEROBOT_VERSION ?= 0.4.4
LEROBOT_TORCH ?= torch==2.10.0 torchvision==0.25.0
# vla-bench's core and remote extra, without torch (as --policy-python needs them; same list as .venv-core)
LEROBOT_CORE_DEPS_PY := import tomllib; p = tomllib.load(open("pyproject.toml", "rb"))["project"]; \
	print("\n".join(p["dependencies"] + p["optional-dependencies"]["remote"]))

# The stamp holds the spec it was built with: rebuilt when pyproject.toml or setup.py change or the spec does (not on
# every edit of this file, which also holds the lerobot-demo recipe)
LEROBOT_SPEC = lerobot==$(LEROBOT_VERSION) $(LEROBOT_TORCH)
ifneq ($(file < $(LEROBOT_VENV)/.stamp),$(LEROBOT_SPEC))
.PHONY: $(LEROBOT_VENV)/.stamp
endif
$(LEROBOT_VENV)/.stamp: pyproject.toml setup.py
	@command -v $(PYTHON_BIN) >/dev/null || { echo "need $(PYTHON_BIN) (Python 3.11)"; exit 1; }
	rm -rf $(LEROBOT_VENV) && $(PYTHON_BIN) -m venv $(LEROBOT_VENV)
	@echo '*' > $(LEROBOT_VENV)/.gitignore  # git ignores the venv without a .gitignore entry (as venv does from 3.13)
	$(LEROBOT_VENV)/bin/pip install -q --upgrade pip
	@# one resolve: LeRobot with its torch pin and our core's dependencies together, so pip picks versions all accept
	$(PYTHON_BIN) -c '$(LEROBOT_CORE_DEPS_PY)' | xargs -d '\n' $(LEROBOT_VENV)/bin/pip install -q \
		lerobot==$(LEROBOT_VERSION) $(LEROBOT_TORCH)
	@# torchcodec (LeRobot's default video decoder) needs FFmpeg's shared libraries from the system (libavutil.so.56..60),
	@# which a bare machine lacks: without it LeRobot decodes with PyAV, which ships its own FFmpeg (its own fallback)
	$(LEROBOT_VENV)/bin/pip uninstall -q -y torchcodec
	PYTHONWARNINGS="ignore:Editable installation" $(LEROBOT_VENV)/bin/pip install -q -e . --no-deps
	$(LEROBOT_VENV)/bin/python -c 'import lerobot, torch, vla_bench; print("lerobot", lerobot.__version__, "torch", torch.__version__)'
	@echo '$(LEROBOT_SPEC)' > $@

.PHONY: install-lerobot test-lerobot
install-lerobot: $(LEROBOT_VENV)/.stamp
	@true

# The tests run under .venv (the CALVIN simulator, `vla-bench record` and `eval`) and run LeRobot in .venv-lerobot
# (LeRobotDataset, lerobot-train, and the policy service through --policy-python .venv-lerobot/bin/python).
# CALVIN from .venv: install-calvin, or nothing to do when install-all has built it
test-lerobot: $(LEROBOT_VENV)/.stamp $(if $(wildcard $(or $(VENV),.venv)/.stamp-all),install-all,install-calvin)
	$(or $(PY),.venv/bin/python) -m pytest -q tests/test_lerobot_loop.py $(ARGS)

# `make lerobot-demo` (#28 part 4, docs/lerobot.md): the loop as one recipe on the LIBERO-Goal recipe's own data and
# episodes. Recorded by the harness (train-demo-libero-record: $(LIBERO_DIR)/data, init states LIBERO_REC; it resumes,
# or finds the recording done), trained with LeRobot's own `lerobot-train` (ACT, CPU) into $(LEROBOT_DIR)/train,
# evaluated with `--policy lerobot` from .venv-lerobot on the held-out official trials LIBERO_EVAL into
# $(LIBERO_DIR)/eval/$(LEROBOT_RUN), beside UD-VLA and the floors; then paired comparisons against every one of those
# runs that exists and one report over them all. Each stage resumes: lerobot-train from checkpoints/last (--resume),
# eval from its episodes.jsonl, and compare/report are recomputed (seconds).
# Full size: LeRobot's ACT with a smaller transformer (dim 256, feed-forward 1024; ResNet-18 kept, from scratch: no
# ImageNet download here), batch 8, chunk 50, 3000 steps (2.3 epochs of the 10332 frames): 34 min on 2 cores
# (lerobot-train's updt_s 0.66 s/step on average; docs/lerobot.md, BENCHMARKS.md).
LEROBOT_DIR ?= results/lerobot-libero
LEROBOT_RUN ?= act
LEROBOT_STEPS ?= 3000
LEROBOT_BATCH ?= 8
LEROBOT_CHUNK ?= 50
LEROBOT_ACTION_STEPS ?= $(LEROBOT_CHUNK)
LEROBOT_SAVE_FREQ ?= 500
LEROBOT_DATA_WORKERS ?= 1
LEROBOT_BACKBONE ?= null
LEROBOT_POLICY_ARGS ?= --policy.dim_model=256 --policy.dim_feedforward=1024
LEROBOT_TRAIN_ARGS ?=
LEROBOT_EVAL_ARGS ?=
LEROBOT_ENV = HF_HUB_OFFLINE=1 WANDB_MODE=disabled TOKENIZERS_PARALLELISM=false
LEROBOT_TRAIN_DIR = $(abspath $(LEROBOT_DIR))/train
LEROBOT_OTHERS = udvla $(LIBERO_FLOORS)

# $(call lerobot_train,DATASET,TRAIN_DIR,REPO_ID,STEPS,CHUNK,ACTION_STEPS): lerobot-train ACT on DATASET into TRAIN_DIR,
# or resume it from checkpoints/last, or nothing when it holds STEPS steps.
# steps, batch, chunk ... only apply to a fresh run; a resumed one keeps its train_config.json, except STEPS
# (raise it to train on) and LEROBOT_SAVE_FREQ. A folder without a checkpoint yet (stopped before the first save)
# starts again.
define lerobot_train
	@set -e; state=$(2)/checkpoints/last/training_state/training_step.json; \
	if [ -f $$state ]; then step=$$(tr -dc 0-9 < $$state); \
		if [ $$step -ge $(4) ]; then echo "lerobot-train: done ($$step steps, $(2)/checkpoints/last)"; exit 0; fi; \
		echo "lerobot-train: resuming at step $$step of $(4)"; \
		set -x; $(LEROBOT_ENV) $(LEROBOT_VENV)/bin/lerobot-train \
			--config_path=$(2)/checkpoints/last/pretrained_model/train_config.json --resume=true \
			--steps=$(4) --save_freq=$(LEROBOT_SAVE_FREQ); \
	else rm -rf $(2); mkdir -p $(dir $(2)); set -x; \
		$(LEROBOT_ENV) $(LEROBOT_VENV)/bin/lerobot-train --dataset.repo_id=$(3) \
			--dataset.root=$(abspath $(1)) --dataset.video_backend=pyav \
			--policy.type=act --policy.device=cpu --policy.push_to_hub=false \
			--policy.pretrained_backbone_weights=$(LEROBOT_BACKBONE) \
			--policy.chunk_size=$(5) --policy.n_action_steps=$(6) $(LEROBOT_POLICY_ARGS) \
			--steps=$(4) --batch_size=$(LEROBOT_BATCH) --num_workers=$(LEROBOT_DATA_WORKERS) \
			--save_freq=$(LEROBOT_SAVE_FREQ) --log_freq=50 --eval_freq=0 --wandb.enable=false \
			--output_dir=$(2) $(LEROBOT_TRAIN_ARGS); \
	fi
endef

# $(call lerobot_compare,EVAL_DIR,OTHERS,OUT): each run of EVAL_DIR named in OTHERS that exists (the baseline A)
# against B = $(LEROBOT_RUN), paired on the episodes both have, and one report over them all; a run not there (or
# with no episode yet) is named and left out
define lerobot_compare
	@set -e; act=$(1)/$(LEROBOT_RUN); runs=; \
	for r in $(2); do \
		if [ -s $(1)/$$r/episodes.jsonl ]; then runs="$$runs $(1)/$$r"; \
			$(VENV)/bin/vla-bench compare $(1)/$$r $$act --out $(3)/compare/$$r > /dev/null; \
			echo "paired: $(3)/compare/$$r/compare.md ($$r vs $(LEROBOT_RUN))"; \
		else echo "no run $(1)/$$r: not compared"; fi; \
	done; \
	$(VENV)/bin/vla-bench report $$act $$runs --format md --out $(3)/report > /dev/null; \
	echo "report: $(3)/report/report.md"
endef

# path= the checkpoint checkpoints/last points to, by its step: part of the run's config, so the run resumes only
# with that checkpoint (after training on, the old run is refused: another LEROBOT_RUN, or delete it). The adapter
# refuses the recorded episodes, named by the checkpoint's train_config.json.
LEROBOT_EVAL = --policy lerobot --policy-python $(LEROBOT_VENV)/bin/python --policy-workers 1 \
	--run-name $(LEROBOT_RUN) --label $(LEROBOT_RUN) $(LEROBOT_EVAL_ARGS) --policy-arg path=$$(readlink -f $(1)/checkpoints/last)/pretrained_model

.PHONY: lerobot-demo lerobot-demo-train lerobot-demo-eval lerobot-demo-compare
lerobot-demo-train: $(LEROBOT_VENV)/.stamp train-demo-libero-record
	$(call lerobot_train,$(LIBERO_DIR)/data,$(LEROBOT_TRAIN_DIR),local/libero-goal,$(LEROBOT_STEPS),$(LEROBOT_CHUNK),$(LEROBOT_ACTION_STEPS))

lerobot-demo-eval: lerobot-demo-train install-all
	@bash suites/libero/setup_system.sh
	OMP_NUM_THREADS=1 $(LEROBOT_ENV) $(VENV)/bin/vla-bench eval $(LIBERO_EVAL_COMMON) $(call LEROBOT_EVAL,$(LEROBOT_TRAIN_DIR))

lerobot-demo-compare: lerobot-demo-eval
	$(call lerobot_compare,$(LIBERO_DIR)/eval,$(LEROBOT_OTHERS),$(LEROBOT_DIR))

lerobot-demo: lerobot-demo-compare

# `make lerobot-demo-calvin`: the same loop on the CALVIN recipe (make train-demo): its recording ($(TRAIN_DIR)/data,
# the first 10 sequences of each of the 8 articulated tasks, first subtask only), an ACT trained on it into
# $(LEROBOT_CALVIN_DIR)/train, evaluated on the held-out sequences 10..13 of each task into $(TRAIN_DIR)/eval beside
# UD-VLA and the floors of make train-demo-eval (make train-demo-floors runs the floors alone). CALVIN runs at
# 30 Hz and a demonstration of these tasks is about 40 steps: a chunk of 20 (LEROBOT_CALVIN_CHUNK).
LEROBOT_CALVIN_DIR ?= results/lerobot-calvin
LEROBOT_CALVIN_STEPS ?= 3000
LEROBOT_CALVIN_CHUNK ?= 20
LEROBOT_CALVIN_ACTION_STEPS ?= $(LEROBOT_CALVIN_CHUNK)
LEROBOT_CALVIN_TRAIN_DIR = $(abspath $(LEROBOT_CALVIN_DIR))/train

.PHONY: lerobot-demo-calvin lerobot-demo-calvin-train lerobot-demo-calvin-eval
lerobot-demo-calvin-train: $(LEROBOT_VENV)/.stamp train-demo-record
	$(call lerobot_train,$(TRAIN_DIR)/data,$(LEROBOT_CALVIN_TRAIN_DIR),local/calvin-demo,$(LEROBOT_CALVIN_STEPS),$(LEROBOT_CALVIN_CHUNK),$(LEROBOT_CALVIN_ACTION_STEPS))

lerobot-demo-calvin-eval: lerobot-demo-calvin-train install-calvin
	OMP_NUM_THREADS=1 $(LEROBOT_ENV) $(VENV)/bin/vla-bench eval $(EVAL_COMMON) $(call LEROBOT_EVAL,$(LEROBOT_CALVIN_TRAIN_DIR))

lerobot-demo-calvin: lerobot-demo-calvin-eval
	$(call lerobot_compare,$(TRAIN_DIR)/eval,udvla $(TRAIN_FLOORS),$(LEROBOT_CALVIN_DIR))
