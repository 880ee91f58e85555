# Two commands for a fresh machine with python3 and make:
#   make demo   creates .venv, installs hicdev, runs an admittance session on the emulated rig
#   make test   creates .venv, installs hicdev, runs the whole test suite
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-vcan bench clean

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

test-vcan: $(STAMP)
	bash tools/vcan/test-vcan.sh

clean:
	rm -rf $(VENV) *.mcap
