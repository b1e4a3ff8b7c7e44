# The two commands of the quick start: `make demo` and `make test`. Both build .venv themselves.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.sodp-installed
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
export TOKENIZERS_PARALLELISM ?= false

.PHONY: demo test test-readme lint venv sysdeps clean-venv

venv: $(STAMP)

# System libraries the wheels need but do not ship: Mesa's EGL (MuJoCo rendering on the CPU), libusb (open3d
# imports it) and FFmpeg's shared libraries (torchcodec, LeRobot's video decoder, loads them at every LeRobot
# import and prints a long traceback without them). Installed with apt-get when missing and we are root;
# otherwise a clear error.
SYSLIBS := libEGL_mesa.so.0:libegl-mesa0 libEGL.so.1:libegl1 libGL.so.1:libgl1 libusb-1.0.so.0:libusb-1.0-0 \
	libavdevice.so.:ffmpeg
sysdeps:
	@missing=""; \
	for pair in $(SYSLIBS); do lib=$${pair%%:*}; pkg=$${pair##*:}; \
	  ldconfig -p | grep -q "$$lib" || missing="$$missing $$pkg"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing system libraries:$$missing libgl1-mesa-dri"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing libgl1-mesa-dri >/dev/null; \
	  else echo "error: missing system libraries:$$missing (install them with your package manager)" >&2; exit 1; fi; \
	fi

# Find a Python >= 3.12, < 3.14: python3.12 / python3.13 on PATH (pyenv shims that refuse to run are
# skipped), then pyenv-installed versions. Builds .venv and installs the project editable with the dev and ray
# extras (the test suite runs the Ray executor of `python -m eval.reproduce` on a local instance) and PushT
# (the pusht extra, then gym-pusht without its opencv-python: pyproject.toml says why).
$(STAMP): pyproject.toml | sysdeps
	@set -e; \
	ok() { "$$1" -c 'import sys; sys.exit(0 if (3, 12) <= sys.version_info[:2] < (3, 14) else 1)' >/dev/null 2>&1; }; \
	py=""; \
	if [ -x "$(PY)" ] && ok "$(PY)"; then py="$(PY)"; fi; \
	for c in python3.12 python3.13; do \
	  if [ -z "$$py" ] && command -v $$c >/dev/null 2>&1 && ok "$$(command -v $$c)"; then py="$$(command -v $$c)"; fi; \
	done; \
	if [ -z "$$py" ]; then \
	  root="$$(pyenv root 2>/dev/null || echo "$$HOME/.pyenv")"; \
	  for c in $$(ls -d "$$root"/versions/3.12* "$$root"/versions/3.13* 2>/dev/null); do \
	    if [ -z "$$py" ] && [ -x "$$c/bin/python3" ] && ok "$$c/bin/python3"; then py="$$c/bin/python3"; fi; \
	  done; \
	fi; \
	if [ -z "$$py" ]; then \
	  echo "error: no Python >= 3.12, < 3.14 found (tried python3.12, python3.13 and pyenv versions)." >&2; \
	  echo "       install one (e.g. 'pyenv install 3.12') and run make again." >&2; exit 1; \
	fi; \
	if [ "$$py" != "$(PY)" ]; then echo "building $(VENV) with $$py"; "$$py" -m venv "$(VENV)"; fi; \
	"$(PY)" -m pip install -q --upgrade pip; \
	"$(PY)" -m pip install -q -e '.[dev,ray,pusht]'; \
	"$(PY)" -m pip install -q --no-deps 'gym-pusht>=0.1.5,<0.2'; \
	touch "$(STAMP)"

demo: $(STAMP) sysdeps
	$(PY) -m lerobot_sodp.scripts.demo

# One worker per core, at most 4: most tests spend their time starting LeRobot subprocesses on one core.
# `--durations` names the slowest tests, what to look at when the suite nears its 15-minute bar.
# `loadgroup` keeps the files that share an expensive module fixture (a lerobot-train run) on one worker.
test: $(STAMP) sysdeps
	HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 $(PY) -m pytest -q -n auto --maxprocesses=4 --dist loadgroup --durations=15

# Every command of the README, verbatim and in order, at tiny budgets (a slow test: several minutes).
test-readme: $(STAMP) sysdeps
	HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 $(PY) -m pytest -q -m slow tests/test_readme_chain.py

lint: $(STAMP)
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check .

clean-venv:
	rm -rf $(VENV)
