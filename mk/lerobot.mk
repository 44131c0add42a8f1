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

$(LEROBOT_VENV)/.stamp: pyproject.toml setup.py mk/lerobot.mk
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
	@touch $@

.PHONY: install-lerobot test-lerobot
install-lerobot: $(LEROBOT_VENV)/.stamp
	@true

# The tests run under .venv (the CALVIN simulator, `vla-bench record` and `eval`) and run LeRobot in .venv-lerobot
# (LeRobotDataset, lerobot-train, and the policy service through --policy-python .venv-lerobot/bin/python).
# CALVIN from .venv: install-calvin, or nothing to do when install-all has built it
test-lerobot: $(LEROBOT_VENV)/.stamp $(if $(wildcard $(or $(VENV),.venv)/.stamp-all),install-all,install-calvin)
	$(or $(PY),.venv/bin/python) -m pytest -q tests/test_lerobot_loop.py $(ARGS)
