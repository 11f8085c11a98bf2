# Quick start:  make demo   (environment in .venv + register the bundled sample pair)
#               make test   (environment in .venv + the test suite)
PYTHON ?= python3
# A CPU wheel on this project's machines; elsewhere e.g. make demo TORCH="torch --index-url https://download.pytorch.org/whl/cpu"
TORCH ?= torch==2.13.0
VENV := .venv
BIN := $(VENV)/bin

$(BIN)/hybridpoint: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch pinned here (a CPU wheel on this machine); the package itself accepts torch>=2.1.
	$(BIN)/pip install -q $(TORCH)
	$(BIN)/pip install -q -e '.[dev]'
	touch $@

env: $(BIN)/hybridpoint

demo: env
	mkdir -p outputs
	$(BIN)/hybridpoint register samples/street_src.ply samples/street_ref.ply -o outputs/T_ref_src.txt --picture outputs/aligned.png

test: env
	$(BIN)/python -m pytest -q

.PHONY: env demo test
