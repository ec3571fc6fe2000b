# Two commands do all set-up on a fresh machine: `make run` and `make test`.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
EPISODES ?=

.PHONY: run test bench lab notebooks git-filter clean

$(PY):
	@test -n "$(PYTHON)" || { echo "need python3.11 on PATH"; exit 1; }
	$(PYTHON) -m venv $(VENV)

$(STAMP): $(PY) pyproject.toml
	$(PY) -m pip install --upgrade pip setuptools wheel
	$(PY) -m pip install -e ".[notebooks,test]"
	touch $(STAMP)

run: $(STAMP)
	$(PY) -m trainlib main --resume $(if $(EPISODES),--episodes $(EPISODES),)

# Every core: the notebooks, the browser test and the study workers are long single tests, so
# work-stealing keeps both workers busy to the end. Plain `pytest` (one process) runs the same tests.
# trainlib is installed editable, so pip byte-compiled everything but it: compileall does that once
# (otherwise every process a test run starts, workers, notebook kernels and command-line runs, compiles
# it again where PYTHONDONTWRITEBYTECODE is set, as on this machine).
test: $(STAMP)
	$(PY) -m compileall -q trainlib tools
	$(PY) -m pytest -n auto --dist worksteal

bench: $(STAMP)
	$(PY) bench/physics.py

# JupyterLab refuses to run as root without --allow-root (the usual case in containers).
# Git's nbstripout filter (.gitattributes) strips the outputs a JupyterLab session saves into the
# .ipynb files whenever they are added, so they never reach a commit; after each save the hook
# refreshes git's index entry of a notebook whose only change is outputs, so `git status` stays clean.
NBSTRIP_KEYS := metadata.language_info metadata.papermill cell.metadata.papermill cell.metadata.trusted
git-filter: $(STAMP)
	@if git rev-parse --git-dir >/dev/null 2>&1; then \
	  git config filter.nbstripout.clean '"$(abspath $(PY))" -m nbstripout --extra-keys "$(NBSTRIP_KEYS)"' && \
	  git config filter.nbstripout.smudge cat && \
	  git config diff.ipynb.textconv '"$(abspath $(PY))" -m nbstripout -t --extra-keys "$(NBSTRIP_KEYS)"'; fi

lab: git-filter
	PYTHONPATH="$(CURDIR)" $(VENV)/bin/jupyter lab $(if $(filter 0,$(shell id -u)),--allow-root,) \
	  --FileContentsManager.post_save_hook=tools.notebooks.lab_post_save notebooks/

notebooks: git-filter
	$(PY) tools/notebooks.py --full

clean:
	rm -rf $(VENV) build *.egg-info
