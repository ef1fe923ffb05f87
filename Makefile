# edgebc — one venv, two entry points (`make demo`, `make test`), benchmarks with `make bench`.
SHELL := /bin/bash
.SHELLFLAGS := -o pipefail -c
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.stamp-$(shell sha256sum pyproject.toml | cut -c1-16)
export PIP_DISABLE_PIP_VERSION_CHECK := 1
# Tests and benchmarks run on 2 cores: keep thread pools from oversubscribing them.
export OMP_NUM_THREADS ?= 2

.PHONY: venv demo test lint bench clean browser interop

venv: $(STAMP)

# The stamp is keyed on pyproject.toml: a changed dependency list re-installs, an unchanged one is a no-op.
$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@echo "edgebc: installing into $(VENV) (first time takes a few minutes)"
	@$(PY) -m pip install -q --upgrade pip setuptools wheel 2>&1 | { grep -v "is ignored" || true; }
	@$(PY) -m pip install -q -e ".[all,dev]" 2>&1 | { grep -v "is ignored" || true; }
	@rm -f $(VENV)/.stamp-*
	@touch $(STAMP)

# The whole pipeline on its defaults: collect -> train -> export int8 -> profile -> drive held-out routes.
# With actors: the data holds the expert yielding to every scenario's walkers and cars, and the held-out routes
# are driven once per scenario among light background traffic (6 x 6 = 36 episodes keeps the demo near 6 min
# on 2 cores). `make demo SCENARIOS= TRAFFIC=none` is the actor-free world.
DEMO         ?= demo-out
SCENARIOS    ?= all
TRAFFIC      ?= light
DEMO_ROUTES  ?= 6
BIN          := $(VENV)/bin
ACTORS       := $(if $(SCENARIOS),--scenario $(SCENARIOS)) --traffic $(TRAFFIC)
# With actors the labels are the expert's rule on the perceived tracks (what the tracks layer shows), not on the
# true actors: on the 120-episode perceived suite that took the bundle from 75.8 % to 85.0 % (README, edge-run).
# EXPERT_SEES=truth is the privileged teacher. The int8 export calibrates on percentiles: with minmax this
# recipe's bundle agreed with its checkpoint on 98.9 % of held-out frames (below the 99 % parity gate), 99.6 %
# with percentile.
EXPERT_SEES  ?= tracks
LABELS       := $(if $(or $(SCENARIOS),$(filter-out none,$(TRAFFIC))),--expert-sees $(EXPERT_SEES))
demo: venv
	$(BIN)/edge-collect --out $(DEMO)/data --frames 20000 --town-seed 0-9 --dart-prob 0.1 $(ACTORS) $(LABELS)
	$(BIN)/edge-train $(DEMO)/data --out $(DEMO)/run --backbone edgecnn --threads 2
	$(BIN)/edge-export $(DEMO)/run --out $(DEMO)/bundle --int8 --calib $(DEMO)/data --calib-method percentile
	$(BIN)/edge-profile $(DEMO)/bundle --profile cpu-2core --out $(DEMO)/profile
	$(BIN)/edge-run $(DEMO)/bundle --routes $(DEMO_ROUTES) $(ACTORS) --out $(DEMO)/closed-loop
	@$(PY) -m bench.demo_summary $(DEMO)

test: venv lint browser interop
	$(PY) -m pytest -q

# LeRobot's own library for the edge-dataset tests (tests/interop): lerobot 0.4.4 pins torch<2.11 and edgebc
# torch 2.14, so it has a venv of its own, installed from a lock file with --no-deps (no resolver run, the
# same versions everywhere) and cached by a stamp keyed on that file, like .venv. The index's torch 2.10 is
# the CUDA build: the first install is about 8 GB. Where it cannot be built, make stops here, saying so.
LEROBOT_VENV  := .venv-lerobot
LEROBOT_LOCK  := tests/interop/lerobot-lock.txt
LEROBOT_STAMP := $(LEROBOT_VENV)/.stamp-$(shell sha256sum $(LEROBOT_LOCK) | cut -c1-16)
interop: $(LEROBOT_STAMP)

$(LEROBOT_STAMP): $(LEROBOT_LOCK)
	@test -x $(LEROBOT_VENV)/bin/python || $(PYTHON) -m venv $(LEROBOT_VENV) \
	  || { echo "edgebc: cannot create $(LEROBOT_VENV) with $(PYTHON): the LeRobot interop tests cannot run"; exit 1; }
	@echo "edgebc: installing lerobot 0.4.4 into $(LEROBOT_VENV) for the interop tests (first time: ~8 GB, minutes)"
	@$(LEROBOT_VENV)/bin/python -m pip install -q --no-deps -r $(LEROBOT_LOCK) 2>&1 | { grep -v "is ignored" || true; } \
	  || { echo "edgebc: pip could not install $(LEROBOT_LOCK) into $(LEROBOT_VENV): the LeRobot interop tests cannot run"; exit 1; }
	@$(LEROBOT_VENV)/bin/python -c "from lerobot.datasets.lerobot_dataset import LeRobotDataset" 2>/dev/null \
	  || { echo "edgebc: lerobot does not import in $(LEROBOT_VENV): the LeRobot interop tests cannot run"; exit 1; }
	@rm -f $(LEROBOT_VENV)/.stamp-*
	@touch $(LEROBOT_STAMP)

# The teleop page tests drive the system's Chromium through Playwright (pip's playwright cannot download a
# browser here). Installed with apt when missing; where apt is unavailable those tests skip and say why.
browser:
	@if ! command -v chromium >/dev/null; then \
	  if command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ]; then \
	    echo "edgebc: installing chromium for the browser tests (apt-get, a minute or two)"; \
	    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; } >/dev/null 2>&1 \
	      || echo "edgebc: apt-get install chromium failed: the browser tests will skip"; \
	  else \
	    echo "edgebc: chromium is missing and apt-get is not usable here: the browser tests will skip"; \
	  fi; \
	fi

# Style (ruff) and the layer contract (import-linter, [tool.importlinter] in pyproject.toml). The
# packages are installed as edgebc.* through package-dir, which import-linter cannot follow from an
# editable install, so it reads them through a folder of links laid out as installed.
LAYERS := build/layers
lint: venv
	$(BIN)/ruff check .
	@rm -rf $(LAYERS) && mkdir -p $(LAYERS)/edgebc
	@for p in runtime bc export simharness serve dagger profiles testing interop; do ln -s $(CURDIR)/$$p $(LAYERS)/edgebc/$$p; done
	@ln -s $(CURDIR)/bench $(LAYERS)/bench
	cd $(LAYERS) && PYTHONPATH=. $(CURDIR)/$(BIN)/lint-imports $(CURDIR)/pyproject.toml --no-cache

bench: venv
	$(PY) -m bench

clean:
	rm -rf $(VENV) $(LEROBOT_VENV) build *.egg-info
