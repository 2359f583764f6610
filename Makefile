# quadlib: two commands on a fresh machine — `make reproduce` and `make test` (both set up .venv themselves).
PYTHON ?= python3.11
# One virtual environment per interpreter: `make test PYTHON=python3.12` builds and uses .venv-python3.12.
VENV ?= $(if $(filter python3.11,$(PYTHON)),.venv,.venv-$(notdir $(PYTHON)))
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# The notebooks' Jupyter kernel, registered inside the venv (its environment selects matplotlib's inline
# backend, so figures display in JupyterLab and in the reports; nothing here exports MPLBACKEND).
KERNEL_SPEC := $(VENV)/share/jupyter/kernels/quadlib/kernel.json
# `make lab ARGS="--no-browser --port 8899"`; as root JupyterLab also needs --allow-root.
ARGS ?=
LAB_ROOT_FLAG := $(if $(filter 0,$(shell id -u)),--allow-root,)
export OMP_NUM_THREADS ?= 1
export OPENBLAS_NUM_THREADS ?= 1

.PHONY: reproduce test smoke lab bench evidence study venv clean-reports

$(STAMP): requirements.txt pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found (quadlib supports Python 3.11-3.13)"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip==26.3
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	@touch $(STAMP)

$(KERNEL_SPEC): $(STAMP)
	$(PY) -m quadlib kernel

venv: $(STAMP) $(KERNEL_SPEC)

reproduce: venv  ## execute every notebook (full mode): figures/, results/, reports/*.html
	$(PY) -m quadlib reproduce

test: venv  ## the whole test suite, notebook smoke tests and the real-browser test included
	$(PY) -m pytest

smoke: venv  ## every notebook in quick mode (outputs under reports/quick/)
	$(PY) -m quadlib reproduce --quick

bench: $(STAMP)  ## NMPC backends and GA speed (results/bench.json)
	$(PY) -m quadlib bench

evidence: $(STAMP)  ## the as_run profile's evidence (results/profile_evidence.json, ~2 CPU minutes; read by notebook 06)
	$(PY) -m quadlib evidence

study: $(STAMP)  ## a named parameter study on Dask: make study STUDY=formation STUDY_ARGS="--quick --scheduler tcp://host:8786"
	$(PY) -m quadlib study $(or $(STUDY),formation) $(STUDY_ARGS)

lab: venv  ## JupyterLab on the notebooks (kernel `quadlib`); extra options in ARGS
	$(VENV)/bin/jupyter lab --notebook-dir=notebooks --KernelManager.transport=ipc $(LAB_ROOT_FLAG) $(ARGS)

clean-reports:
	rm -rf reports
