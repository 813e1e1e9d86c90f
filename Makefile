# mocap-gateway: `make run` (the main job) and `make test` do all set-up on a fresh machine.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: install test run lint board-check clean

install: $(STAMP)

# Debian's python3 lacks venv/ensurepip until python3-venv is installed; get it when missing.
$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(sys.version_info < (3, 11))' || \
	  { echo "mocap-gateway needs Python >= 3.11 (found $$($(PYTHON) --version))" >&2; exit 1; }
	@$(PYTHON) -c 'import ensurepip, venv' 2>/dev/null || { \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -q && $$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -q python3-venv python3-dev; }
	@[ -x $(PY) ] || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	@touch $(STAMP)

test: install
	$(PY) -m pytest -q

run: install
	$(PY) -m gateway inspect tests/fixtures/cmu_60_01_short.bvh
	$(PY) -m gateway convert tests/fixtures/cmu_60_01_short.bvh --fps 30 -o $(VENV)/run-30fps.bvh
	$(PY) -m gateway inspect $(VENV)/run-30fps.bvh

lint: install
	$(VENV)/bin/ruff check gateway tests tools

# Every run-time dependency must download for the board as a binary wheel or pure Python.
board-check: install
	$(PY) tools/board_check.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
