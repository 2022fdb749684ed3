# The two commands of the README: `make sim` (the main job) and `make test` (the whole suite).
# Each bootstraps its own virtual environment in .venv on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp

.PHONY: sim sitl test bench lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[test]'
	touch $(STAMP)

sim: $(STAMP)
	$(BIN)/companion sim

# companion sitl against a PX4 SITL build you have: make sitl PX4_DIR=~/PX4-Autopilot/build/px4_sitl_default
# (a PX4-Autopilot checkout works too; without PX4_DIR, $$COMPANION_PX4_BUILD).
sitl: $(STAMP)
	$(BIN)/companion sitl $(if $(PX4_DIR),--px4 $(PX4_DIR))

lint: $(STAMP)
	$(BIN)/ruff check companion tests bench
	$(BIN)/ruff format --check companion tests bench
	$(BIN)/mypy

test: lint
	$(BIN)/python -m pytest -n 2 --dist loadgroup

bench: $(STAMP)
	$(BIN)/python -m bench

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
