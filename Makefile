# One-command set-up: every target creates .venv when it is missing.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml | sha256sum | cut -c1-16)
export HF_HUB_OFFLINE := 1

.PHONY: setup test bench bench-full lint clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[sim,policies,secure,dev]"
	@rm -f $(VENV)/.installed-*
	@touch $@

test: setup
	$(BIN)/python -m pytest

bench: setup
	$(BIN)/safety-bench run

bench-full: setup
	$(BIN)/safety-bench run --full

lint: setup
	$(BIN)/ruff check filter policies sim tests
	$(BIN)/ruff format --check filter policies sim tests

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info
