# Two set-up commands for a fresh machine (README): `make demo`, `make test`.
# Each creates its own virtual environment in .venv.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test test-socketcan venv bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test,bench,demo]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/candiag demo

# Every tier (tools/run-tests): first what the tests need from Debian, installed
# where missing (as root, apt-get, once); then the pytest tier; then the
# socketcan tier (tests/socketcan), inside the suite where the host has vcan0,
# otherwise in the project's VM (tools/vmtest: Debian's kernel under qemu).
# What could not be installed is said on one line, and skipped.
test: $(STAMP)
	@tools/run-tests $(BIN)/python

test-socketcan: $(STAMP)
	$(BIN)/python tools/vmtest/run.py -- -q -rs -m socketcan tests/socketcan

bench: $(STAMP)
	$(BIN)/python benchmarks/diagnosis.py --quick

clean:
	rm -rf $(VENV) .pytest_cache
