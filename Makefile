# Two commands for a fresh machine with python3 and make:
#   make demo   creates .venv, installs hicdev, runs an admittance session on the emulated rig
#   make test   creates .venv, installs hicdev, runs the whole test suite
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-vcan test-soak fuzz bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/hicdev run admittance --rig rigs/linear-axes.toml --duration 10 --lockstep --seed 1 --out demo.mcap --overwrite
	$(VENV)/bin/hicdev inspect demo.mcap

test: $(STAMP)
	$(PY) -m pytest -q -rfE

# the 2-minute soak under load (issue 16; tests/test_faults_soak.py runs 15 s in make test)
test-soak: $(STAMP)
	HICDEV_SOAK_MINUTES=2 HICDEV_SOAK_STRICT=1 $(PY) -m pytest -q -rfE tests/test_faults_soak.py

# the fuzz tests with the long hypothesis profile (tests/conftest.py): new random examples, 50x as many
fuzz: $(STAMP)
	HYPOTHESIS_PROFILE=fuzz $(PY) -m pytest -q -rfE tests/test_fuzz_*.py

test-vcan: $(STAMP)
	bash tools/vcan/test-vcan.sh

clean:
	rm -rf $(VENV) *.mcap
