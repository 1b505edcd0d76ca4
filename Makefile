# accelbridge: `make demo` runs the main job, `make test` runs the tests. Both set up .venv.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench fuzz soak lint clean venv mutants

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/accelbridge demo $(DEMO_ARGS)

test: $(STAMP)
	bash tools/ensure_mosquitto.sh
	bash tools/ensure_firmware_toolchain.sh
	bash tools/ensure_gpsd.sh
	$(BIN)/python -m pytest -q --durations=20 $(PYTEST_ARGS)

bench: $(STAMP)
	$(BIN)/python -m benchmarks.run

fuzz: $(STAMP)
	$(BIN)/python tools/fuzz.py --inputs $${FUZZ_INPUTS:-1000000}

soak: $(STAMP)
	$(BIN)/python tools/soak.py --minutes $${SOAK_MINUTES:-10}

# each tools/mutants/*.patch breaks one thing a strengthened test must catch (issue 16)
mutants: $(STAMP)
	bash tools/ensure_mosquitto.sh
	PYTHON=$(BIN)/python bash tools/mutants/run.sh

# mypy: pyproject.toml [tool.mypy] (strict over protocol, bridge, device_sim); ruff format --check and
# ruff check (SLF: private access needs a justified noqa) over everything Python.
lint: $(STAMP)
	$(BIN)/pip install --quiet -e '.[dev]'
	$(BIN)/ruff format --check protocol bridge device_sim tests tools benchmarks firmware/tools setup.py
	$(BIN)/ruff check protocol bridge device_sim tests tools benchmarks firmware/tools setup.py
	$(BIN)/mypy

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info
	$(MAKE) -C firmware clean
