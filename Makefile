# Two commands do all set-up on a fresh machine: `make run` and `make test`.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
EPISODES ?=

.PHONY: run test bench lab notebooks clean

$(PY):
	@test -n "$(PYTHON)" || { echo "need python3.11 on PATH"; exit 1; }
	$(PYTHON) -m venv $(VENV)

$(STAMP): $(PY) pyproject.toml
	$(PY) -m pip install --upgrade pip setuptools wheel
	$(PY) -m pip install -e ".[notebooks,test]"
	touch $(STAMP)

run: $(STAMP)
	$(PY) -m trainlib main $(if $(EPISODES),--episodes $(EPISODES),)

test: $(STAMP)
	$(PY) -m pytest

bench: $(STAMP)
	$(PY) bench/physics.py

lab: $(STAMP)
	$(VENV)/bin/jupyter lab notebooks/

notebooks: $(STAMP)
	$(PY) -m trainlib notebooks --full

clean:
	rm -rf $(VENV) build *.egg-info
