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

.PHONY: venv demo test lint bench clean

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
DEMO ?= demo-out
BIN  := $(VENV)/bin
demo: venv
	$(BIN)/edge-collect --out $(DEMO)/data --frames 20000 --town-seed 0-9 --dart-prob 0.1
	$(BIN)/edge-train $(DEMO)/data --out $(DEMO)/run --backbone edgecnn --threads 2
	$(BIN)/edge-export $(DEMO)/run --out $(DEMO)/bundle --int8 --calib $(DEMO)/data
	$(BIN)/edge-profile $(DEMO)/bundle --profile cpu-2core --out $(DEMO)/profile
	$(BIN)/edge-run $(DEMO)/bundle --routes 50 --out $(DEMO)/closed-loop
	@$(PY) -m bench.demo_summary $(DEMO)

test: venv lint
	$(PY) -m pytest -q

# Style (ruff) and the layer contract (import-linter, [tool.importlinter] in pyproject.toml). The
# packages are installed as edgebc.* through package-dir, which import-linter cannot follow from an
# editable install, so it reads them through a folder of links laid out as installed.
LAYERS := build/layers
lint: venv
	$(BIN)/ruff check .
	@rm -rf $(LAYERS) && mkdir -p $(LAYERS)/edgebc
	@for p in runtime bc export simharness serve profiles testing; do ln -s $(CURDIR)/$$p $(LAYERS)/edgebc/$$p; done
	@ln -s $(CURDIR)/bench $(LAYERS)/bench
	cd $(LAYERS) && PYTHONPATH=. $(CURDIR)/$(BIN)/lint-imports --config $(CURDIR)/pyproject.toml --no-cache

bench: venv
	$(PY) -m bench

clean:
	rm -rf $(VENV) build *.egg-info
