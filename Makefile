# vla-bench: `make eval` runs an evaluation, `make test` the tests. Both set everything up on first use.
SHELL := /bin/bash
PYTHON_BIN ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
SUITE ?= calvin
POLICY ?= $(if $(filter calvin,$(SUITE)),calvin-expert,$(SUITE)-expert)
EPISODES ?= 3
WORKERS ?= 1
SPLIT ?=
ARGS ?=
# Development machines and CI keep the upstream assets beside the repository; users get them from
# `vla-bench assets fetch` (run automatically by `make eval` when they are missing).
ifneq ($(wildcard ../shared/assets),)
export VLA_BENCH_ASSETS ?= $(abspath ../shared/assets)
endif

.PRECIOUS: $(VENV)/.stamp-%
.PHONY: eval test bench bench-decoding report install install-% system clean help train-demo train-demo-record train-demo-train train-demo-eval train-demo-floors ablate ablate-l1-data ablate-heldout \
	train-demo-libero train-demo-libero-record train-demo-libero-train train-demo-libero-val train-demo-libero-eval train-demo-libero-select

help:
	@echo "make eval [SUITE=calvin|libero|simpler] [POLICY=...] [EPISODES=3] [WORKERS=1] [ARGS='...']"
	@echo "make test | make bench | make bench-decoding | make report [RUNS='results/...'] (results/report/report.html)"
	@echo "make train-demo | make train-demo-libero | make ablate | make ablate-heldout (docs/training.md, docs/ablations.md)"
	@echo "make test-lerobot | make lerobot-demo | make lerobot-demo-calvin (docs/lerobot.md)"

# the LeRobot loop: .venv-lerobot, make install-lerobot / test-lerobot (docs/lerobot.md)
include mk/lerobot.mk

$(VENV)/bin/activate:
	@command -v $(PYTHON_BIN) >/dev/null || { echo "need $(PYTHON_BIN) (Python 3.11)"; exit 1; }
	$(PYTHON_BIN) -m venv $(VENV)
	$(PIP) install -q --upgrade pip setuptools wheel

# torch is pinned: the CPU wheel; an unpinned torch would pull a multi-GB CUDA build.
$(VENV)/.stamp-%: $(VENV)/bin/activate pyproject.toml setup.py
	$(PIP) install -q torch==2.13.0
	@# setuptools prints an informational notice ("Editable installation ... folders with the same name") for
	@# every editable install of a package_dir-mapped layout (suites/ -> vla_bench.suites); it is not a warning
	@# about this project's configuration, so that one notice is filtered (any other warning still shows).
	PYTHONWARNINGS="ignore:Editable installation" $(PIP) install -q -e '.[$*]'
	@touch $@

install-%: $(VENV)/.stamp-%
	@true

install: install-all

# System packages (Mesa for CPU rendering; Chromium for the HTML report's browser test); each script is
# idempotent and quick when done.
system:
	@for s in suites/*/setup_system.sh tests/setup_chromium.sh; do [ -f "$$s" ] && bash "$$s" || exit 1; done

assets-%: install-%
	@$(VENV)/bin/vla-bench assets show $* | grep -q "^$*: found" || $(VENV)/bin/vla-bench assets fetch $*

eval: install-$(SUITE)
	@if [ -f suites/$(SUITE)/setup_system.sh ]; then bash suites/$(SUITE)/setup_system.sh; fi
	@if [ "$(SUITE)" != "libero" ]; then $(MAKE) --no-print-directory assets-$(SUITE); fi
	$(VENV)/bin/vla-bench eval --suite $(SUITE) --policy $(POLICY) --episodes $(EPISODES) \
		--workers $(WORKERS) $(if $(SPLIT),--split $(SPLIT)) $(ARGS)

# openpi-client (for the interop tests) pins numpy<2 but works with numpy 2: install it without its deps.
$(VENV)/.stamp-testdeps: $(VENV)/.stamp-all
	$(PIP) install -q --no-deps openpi-client==0.1.2
	@touch $@

# A second venv without torch (tests/test_policy_python.py): vla-bench's core and the remote extra only, as a
# model's own venv would have them for --policy-python / `vla-bench serve`; built once (the stamp).
CORE_VENV := .venv-core
CORE_DEPS_PY := import tomllib; p = tomllib.load(open("pyproject.toml", "rb"))["project"]; \
	print("\n".join(p["dependencies"] + p["optional-dependencies"]["remote"]))
$(CORE_VENV)/.stamp: pyproject.toml setup.py
	@command -v $(PYTHON_BIN) >/dev/null || { echo "need $(PYTHON_BIN) (Python 3.11)"; exit 1; }
	rm -rf $(CORE_VENV) && $(PYTHON_BIN) -m venv $(CORE_VENV)
	PYTHONWARNINGS="ignore:Editable installation" $(CORE_VENV)/bin/pip install -q -e . --no-deps
	$(PYTHON_BIN) -c '$(CORE_DEPS_PY)' | xargs -d '\n' $(CORE_VENV)/bin/pip install -q
	@touch $@

test: install-all $(VENV)/.stamp-testdeps $(CORE_VENV)/.stamp system
	$(PY) -m pytest -q $(ARGS)

bench: install-all system
	$(PY) benchmarks/run_all.py

bench-decoding: install-udvla
	$(PY) benchmarks/bench_decoding.py

# Every run under results/ (a folder with a manifest.json), or RUNS='...': results/report/report.html (one
# self-contained file: tables, plots, episode gallery) beside report.md/.json/.csv.
REPORT_RUNS = $(or $(RUNS),$(patsubst %/manifest.json,%,$(wildcard results/*/manifest.json)))
report: install-calvin
	@if [ -z "$(strip $(REPORT_RUNS))" ]; then echo "no runs under results/: run make eval first"; exit 1; fi
	$(VENV)/bin/vla-bench report $(REPORT_RUNS) --reference --format html --out results/report

# CPU recipe of docs/training.md: record the CALVIN expert on articulated first subtasks (a documented task filter),
# train a small UD-VLA on it, evaluate it on sequences it did not record, beside the floors on the same episodes.
TRAIN_DIR ?= results/udvla-demo
TRAIN_TASKS ?= open_drawer close_drawer move_slider_left move_slider_right turn_on_lightbulb turn_off_lightbulb turn_on_led turn_off_led
TRAIN_PER_TASK ?= 10
TRAIN_EVAL_PER_TASK ?= 4
TRAIN_CONFIG ?= docs/train-demo.yaml
TRAIN_STEPS_DECODE ?= 24
TASK_ARGS = $(foreach t,$(TRAIN_TASKS),--task $(t))
# recorded: each task's first TRAIN_PER_TASK sequences; evaluated: the next TRAIN_EVAL_PER_TASK (held out: eval
# refuses a checkpoint's training episodes)
TRAIN_REC_SEL ?= $(TASK_ARGS) --episode-range-per-task 0:$(TRAIN_PER_TASK)
TRAIN_EVAL_SEL ?= $(TASK_ARGS) --episode-range-per-task $(TRAIN_PER_TASK):$(shell echo $$(($(TRAIN_PER_TASK) + $(TRAIN_EVAL_PER_TASK))))
# chain_length=1: only each sequence's first (articulated) subtask is recorded and evaluated (a listed deviation)
EVAL_COMMON = --suite calvin --split D_D --suite-arg chain_length=1 $(TRAIN_EVAL_SEL) --workers 2 \
	--results-dir $(TRAIN_DIR)/eval --no-report
# the floors, on the same episodes: what a score needs no learning (or no eyes) for
TRAIN_FLOORS = random zero constant constant-midpoint mean-trajectory blind-udvla
TRAIN_RUNS = $(TRAIN_DIR)/eval/udvla $(foreach f,$(TRAIN_FLOORS),$(TRAIN_DIR)/eval/$(f))

train-demo-record: install-calvin assets-calvin
	$(VENV)/bin/vla-bench record --suite calvin --split D_D --suite-arg chain_length=1 --policy calvin-expert $(TRAIN_REC_SEL) \
		$(foreach t,$(TRAIN_TASKS),--subtask $(t)) --image-size 64 --workers 2 --out $(TRAIN_DIR)/data

train-demo-train: install-all
	$(VENV)/bin/vla-bench train udvla --data $(TRAIN_DIR)/data --out $(TRAIN_DIR)/ckpt --config $(TRAIN_CONFIG)

# the floors that need no checkpoint (blind-udvla does: train-demo-eval), on the held-out sequences
train-demo-floors: install-calvin
	$(VENV)/bin/vla-bench eval $(EVAL_COMMON) --policy random --run-name random
	$(VENV)/bin/vla-bench eval $(EVAL_COMMON) --policy zero --run-name zero
	$(VENV)/bin/vla-bench eval $(EVAL_COMMON) --policy constant --policy-arg data=$(TRAIN_DIR)/data --run-name constant
	$(VENV)/bin/vla-bench eval $(EVAL_COMMON) --policy constant --policy-arg data=$(TRAIN_DIR)/data \
		--policy-arg stat=midpoint --run-name constant-midpoint --label constant-midpoint
	$(VENV)/bin/vla-bench eval $(EVAL_COMMON) --policy mean-trajectory --policy-arg data=$(TRAIN_DIR)/data \
		--run-name mean-trajectory

train-demo-eval: install-all
	OMP_NUM_THREADS=1 $(VENV)/bin/vla-bench eval $(EVAL_COMMON) --policy udvla --run-name udvla \
		--policy-arg checkpoint=$(TRAIN_DIR)/ckpt --policy-arg steps=$(TRAIN_STEPS_DECODE)
	$(MAKE) --no-print-directory train-demo-floors
	OMP_NUM_THREADS=1 $(VENV)/bin/vla-bench eval $(EVAL_COMMON) --policy blind --policy-arg inner=udvla \
		--policy-arg checkpoint=$(TRAIN_DIR)/ckpt --policy-arg steps=$(TRAIN_STEPS_DECODE) --run-name blind-udvla \
		--label 'blind(udvla)'
	$(VENV)/bin/vla-bench report $(TRAIN_RUNS) --format md --out $(TRAIN_DIR)/report
	@for f in $(TRAIN_FLOORS); do $(VENV)/bin/vla-bench compare $(TRAIN_DIR)/eval/$$f $(TRAIN_DIR)/eval/udvla \
		--out $(TRAIN_DIR)/compare/$$f > /dev/null || exit 1; done; echo "paired: $(TRAIN_DIR)/compare/*/compare.md"
	OMP_NUM_THREADS=1 $(PY) -m vla_bench.adapters.udvla.train_report --data $(TRAIN_DIR)/data \
		--checkpoint $(TRAIN_DIR)/ckpt --runs $(TRAIN_RUNS) --png $(TRAIN_DIR)/future.png --out $(TRAIN_DIR)/report.json

train-demo: train-demo-record train-demo-train train-demo-eval

# The LIBERO-Goal recipe (docs/training.md): the instruction decides the motion in its one shared scene. Recorded:
# init states LIBERO_REC of every task; validation (tuning only): LIBERO_VAL; evaluated once: the official trials
# LIBERO_EVAL (0:10, seed-0 preset), beside the floors on the same episodes. Rendered at LIBERO_RENDER (a listed
# deviation from 256, printed under every table) in recording and evaluation alike.
LIBERO_DIR ?= results/udvla-libero
LIBERO_TASKS ?=
LIBERO_REC ?= 10:18
LIBERO_VAL ?= 40:50
LIBERO_EVAL ?= 0:10
LIBERO_RENDER ?= 128
LIBERO_CONFIG ?= docs/train-demo-libero.yaml
LIBERO_WORKERS ?= 2
LIBERO_TRAIN_ARGS ?=
# The evaluated tasks: the five on which the floors' best (mean-trajectory, 39/100 over all ten) solved at most 1 of 10
# trials, chosen from the floors' runs on all ten tasks before UD-VLA was evaluated (BENCHMARKS.md); LIBERO_EVAL_TASKS=
# (empty) evaluates all ten.
LIBERO_EVAL_TASKS ?= $(or $(LIBERO_TASKS),put_the_wine_bottle_on_top_of_the_cabinet \
	open_the_top_drawer_and_put_the_bowl_inside push_the_plate_to_the_front_of_the_stove \
	put_the_cream_cheese_in_the_bowl put_the_bowl_on_the_plate)
LIBERO_SUITE = --suite libero --split libero_goal --suite-arg image_size=$(LIBERO_RENDER)
LIBERO_EVAL_COMMON = $(LIBERO_SUITE) $(foreach t,$(LIBERO_EVAL_TASKS),--task $(t)) \
	--episode-range-per-task $(LIBERO_EVAL) --workers $(LIBERO_WORKERS) \
	--results-dir $(LIBERO_DIR)/eval --no-report
LIBERO_FLOORS = random zero constant mean-trajectory blind-udvla
LIBERO_RUNS = $(LIBERO_DIR)/eval/udvla $(foreach f,$(LIBERO_FLOORS),$(LIBERO_DIR)/eval/$(f))
LIBERO_UDVLA = --policy-arg checkpoint=$(LIBERO_DIR)/ckpt --policy-arg steps=$(TRAIN_STEPS_DECODE)

train-demo-libero-record: install-all
	@bash suites/libero/setup_system.sh
	$(VENV)/bin/vla-bench record $(LIBERO_SUITE) $(foreach t,$(LIBERO_TASKS),--task $(t)) --policy libero-expert \
		--episode-range-per-task $(LIBERO_REC) \
		--image-size 64 --workers $(LIBERO_WORKERS) --out $(LIBERO_DIR)/data

train-demo-libero-train: install-all
	$(VENV)/bin/vla-bench train udvla --data $(LIBERO_DIR)/data --out $(LIBERO_DIR)/ckpt --config $(LIBERO_CONFIG) \
		$(LIBERO_TRAIN_ARGS)

# tuning only: the validation init states, never the evaluated trials
train-demo-libero-val: install-all
	@bash suites/libero/setup_system.sh
	OMP_NUM_THREADS=1 $(VENV)/bin/vla-bench eval $(LIBERO_SUITE) $(foreach t,$(LIBERO_EVAL_TASKS),--task $(t)) \
		--episode-range-per-task $(LIBERO_VAL) --workers $(LIBERO_WORKERS) \
		--results-dir $(LIBERO_DIR)/val --no-report --policy udvla --run-name udvla $(LIBERO_UDVLA)

# how LIBERO_EVAL_TASKS was chosen: the camera-free floors on the evaluated trials of all ten tasks (no UD-VLA run)
train-demo-libero-select: install-all
	@bash suites/libero/setup_system.sh
	@for f in mean-trajectory constant; do $(VENV)/bin/vla-bench eval $(LIBERO_SUITE) --episode-range-per-task $(LIBERO_EVAL) \
		--workers $(LIBERO_WORKERS) --results-dir $(LIBERO_DIR)/select --no-report --policy $$f \
		--policy-arg data=$(LIBERO_DIR)/data --run-name $$f || exit 1; done
	$(VENV)/bin/vla-bench report $(LIBERO_DIR)/select/mean-trajectory $(LIBERO_DIR)/select/constant --format md \
		--out $(LIBERO_DIR)/select/report

train-demo-libero-eval: install-all
	@bash suites/libero/setup_system.sh
	OMP_NUM_THREADS=1 $(VENV)/bin/vla-bench eval $(LIBERO_EVAL_COMMON) --policy udvla --run-name udvla $(LIBERO_UDVLA)
	OMP_NUM_THREADS=1 $(VENV)/bin/vla-bench eval $(LIBERO_EVAL_COMMON) --policy blind --policy-arg inner=udvla \
		$(LIBERO_UDVLA) --run-name blind-udvla --label 'blind(udvla)'
	$(VENV)/bin/vla-bench eval $(LIBERO_EVAL_COMMON) --policy mean-trajectory --policy-arg data=$(LIBERO_DIR)/data \
		--run-name mean-trajectory
	$(VENV)/bin/vla-bench eval $(LIBERO_EVAL_COMMON) --policy constant --policy-arg data=$(LIBERO_DIR)/data \
		--run-name constant
	$(VENV)/bin/vla-bench eval $(LIBERO_EVAL_COMMON) --policy zero --run-name zero
	$(VENV)/bin/vla-bench eval $(LIBERO_EVAL_COMMON) --policy random --run-name random
	$(VENV)/bin/vla-bench report $(LIBERO_RUNS) --format md --out $(LIBERO_DIR)/report
	@for f in $(LIBERO_FLOORS); do $(VENV)/bin/vla-bench compare $(LIBERO_DIR)/eval/$$f $(LIBERO_DIR)/eval/udvla \
		--out $(LIBERO_DIR)/compare/$$f > /dev/null || exit 1; done; echo "paired: $(LIBERO_DIR)/compare/*/compare.md"

train-demo-libero: train-demo-libero-record train-demo-libero-train train-demo-libero-eval

clean:
	rm -rf $(VENV) $(CORE_VENV) *.egg-info .pytest_cache

# The UD-VLA paper's ablations at small scale (docs/ablations.md): `vla-bench ablate --preset medium` on the
# train-demo recording, one process per seed (one core each) into the same folder, then one run over all seeds
# that finds everything done and writes the combined tables. ABLATE_PRESET=small is the 1-hour miniature.
# ABLATE_ARGS adds options, e.g. ABLATE_ARGS='--set eval.episodes_per_task=2'. After medium, `--preset heldout`: the same
# models (not retrained) on the held-out sequences beside every floor, into ABLATE_OUT-heldout (ABLATE_HELDOUT=0:
# not run). The decoding cells' action L1 is measured on ABLATE_L1_DATA: the expert on those held-out sequences
# (make ablate-l1-data), frames no model was trained on.
ABLATE_DATA ?= $(TRAIN_DIR)/data
ABLATE_OUT ?= results/ablate-medium
ABLATE_PRESET ?= medium
ABLATE_SEEDS ?= 0 1
ABLATE_ARGS ?=
ABLATE_HELDOUT ?= 1
ABLATE_L1_DATA ?= $(TRAIN_DIR)/heldout-data
ABLATE_BIN = OMP_NUM_THREADS=1 $(VENV)/bin/vla-bench ablate --data $(ABLATE_DATA)
comma := ,
empty :=
space := $(empty) $(empty)
# $(call ablate_seeds,PRESET,OUT,ARGS): one process per seed, then one over all seeds (the combined tables)
define ablate_seeds
	@mkdir -p $(2)
	@pids=""; for s in $(ABLATE_SEEDS); do \
		echo "seed $$s: log in $(2)/seed$$s.log"; \
		$(ABLATE_BIN) --preset $(1) --out $(2) $(3) --set seeds=$$s $(ABLATE_ARGS) > $(2)/seed$$s.log 2>&1 & pids="$$pids $$!"; \
	done; rc=0; for p in $$pids; do wait $$p || rc=1; done; \
	test $$rc = 0 || { echo "a seed's run failed: see $(2)/seed*.log (rerun make ablate to resume)"; exit 1; }
	$(ABLATE_BIN) --preset $(1) --out $(2) $(3) --set seeds=$(subst $(space),$(comma),$(strip $(ABLATE_SEEDS))) $(ABLATE_ARGS)
endef
.PHONY: ablate-l1-data
ablate-l1-data: install-calvin assets-calvin
	$(VENV)/bin/vla-bench record --suite calvin --split D_D --suite-arg chain_length=1 --policy calvin-expert \
		$(TRAIN_EVAL_SEL) $(foreach t,$(TRAIN_TASKS),--subtask $(t)) --image-size 64 --workers 2 --out $(ABLATE_L1_DATA)
ablate: install-all ablate-l1-data
	@test -f $(ABLATE_DATA)/meta/info.json || { echo "no dataset at $(ABLATE_DATA): run make train-demo-record first"; exit 1; }
	$(call ablate_seeds,$(ABLATE_PRESET),$(ABLATE_OUT),--set l1_data=$(ABLATE_L1_DATA))
	$(if $(and $(filter 1,$(ABLATE_HELDOUT)),$(filter medium,$(ABLATE_PRESET))),$(MAKE) --no-print-directory ablate-heldout)
# --preset heldout alone, on the models in ABLATE_MODELS (trained there when missing), into ABLATE_OUT-heldout;
# ABLATE_HELDOUT_ARGS e.g. '--set ablations=attention' (one ablation at a time fits a 3-hour session)
ABLATE_MODELS ?= $(ABLATE_OUT)/models
ABLATE_HELDOUT_ARGS ?=
ablate-heldout: install-all
	@test -f $(ABLATE_DATA)/meta/info.json || { echo "no dataset at $(ABLATE_DATA): run make train-demo-record first"; exit 1; }
	$(call ablate_seeds,heldout,$(ABLATE_OUT)-heldout,--set models_dir=$(ABLATE_MODELS) $(ABLATE_HELDOUT_ARGS))
