# One-command set-up: every target creates .venv when it is missing.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
EXTRAS := sim,policies,secure,dev
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml requirements.lock | sha256sum | cut -c1-16)
export HF_HUB_OFFLINE := 1

.PHONY: setup test bench bench-full lint lock clean

setup: $(STAMP)

# uv installs the wheels in parallel and compiles their bytecode on every core (pip: one at a time);
# requirements.lock pins every version, so each machine gets the same environment.
$(STAMP): pyproject.toml requirements.lock
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet uv==0.13.15
	$(BIN)/uv pip install --quiet --python $(BIN)/python --compile-bytecode \
		--constraint requirements.lock -e ".[$(EXTRAS)]"
	@rm -f $(VENV)/.installed-*
	@touch $@

# Re-resolve requirements.lock with pip from pyproject.toml alone, in a throw-away venv.
lock:
	rm -rf build/lock && $(PYTHON) -m venv build/lock
	build/lock/bin/python -m pip install --quiet --upgrade pip
	build/lock/bin/python -m pip install --quiet -e ".[$(EXTRAS)]"
	{ sed -n '/^#/p' requirements.lock; build/lock/bin/python -m pip freeze --exclude-editable; } > build/requirements.lock
	mv build/requirements.lock requirements.lock && rm -rf build/lock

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
