# Two set-up commands, each self-contained on a fresh clone:
#   make demo   -> creates .venv if missing, installs, runs the main job on the embedded synthetic default
#   make test   -> creates .venv if missing, installs with test extras, checks the import contracts, runs the whole test suite
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

# torch first, from the pinned CPU wheel, then the rest with torch held at that version;
# torchvision is never installed (its wheel does not import beside this torch).
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test]' torch==2.13.0
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/occvla demo --out runs/demo --overwrite

test: $(STAMP)
	$(BIN)/lint-imports
	$(BIN)/python -m pytest -n 2 --dist loadgroup -q

lint: $(STAMP)
	$(BIN)/python -m ruff check src tests benchmarks

.PHONY: install demo test lint
