# The two commands a new user runs (README): `make workbench` and `make test`.
PY       ?= python3
VENV     := .venv
VPY      := $(VENV)/bin/python
STAMP    := $(VENV)/.installed
HOST     ?= 127.0.0.1
PORT     ?= 8501
PYTEST_ARGS ?=

export HF_HUB_OFFLINE := 1
export TRANSFORMERS_OFFLINE := 1
export MUJOCO_GL ?= egl

.PHONY: setup chromium test test-all workbench lint clean

setup: $(STAMP) chromium

# Debian's chromium: kaleido's figure export and the real-browser test drive it
# (never `playwright install`: browser downloads fail here).
chromium:
	@command -v chromium >/dev/null 2>&1 || { \
		echo "installing Debian chromium (figure export, browser test)"; \
		(apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium) \
		|| echo "warning: could not install chromium; figure export falls back to HTML, the browser test skips (fails under CI=true)"; }

# torch==2.13.0 first: it is the CPU wheel on disk; letting pip resolve torch itself pulls a
# multi-GB CUDA build.
$(STAMP): pyproject.toml
	test -x $(VPY) || $(PY) -m venv $(VENV)
	$(VPY) -m pip install -q --upgrade pip
	$(VPY) -m pip install -q torch==2.13.0
	$(VPY) -m pip install -q -e '.[dev]'
	$(VPY) -m pip check
	touch $(STAMP)

# lint-imports first: the import contracts of pyproject.toml ([tool.importlinter]).
# pytest-xdist runs one test file per core (--dist loadfile keeps a file's module fixtures,
# such as the browser test's server, in one process); at most 4 workers, whatever the affinity
# mask says (a container may show more CPUs than its quota, and each worker holds 1-2 GB), and
# a crashed worker (out of memory, say) replaced at most twice.
XDIST    := -n auto --maxprocesses 4 --max-worker-restart 2 --dist loadfile
# PYTHONUNBUFFERED: the progress reaches a CI log as it happens, even if the run is cut.
test: setup
	$(VENV)/bin/lint-imports
	PYTHONUNBUFFERED=1 $(VPY) -m pytest -q -rs --durations=15 $(XDIST) $(PYTEST_ARGS)

test-all: setup
	$(VENV)/bin/lint-imports
	PYTHONUNBUFFERED=1 $(VPY) -m pytest -q -rs --durations=15 $(XDIST) -m '' $(PYTEST_ARGS)

workbench: setup
	$(VENV)/bin/streamlit run workbench/app.py --server.address $(HOST) --server.port $(PORT) \
		--server.headless true --browser.gatherUsageStats false

lint: setup
	$(VENV)/bin/ruff check cfohlr workbench pages tests benchmarks

clean:
	rm -rf $(VENV) .pytest_cache
