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

# The socketcan tier (tests/socketcan) runs inside the suite where the host
# has vcan0; otherwise in the project's VM (tools/vmtest: Debian's kernel
# under qemu), skipped with one line where qemu is missing.
test: $(STAMP)
	$(BIN)/python -m pytest -q
	@if [ -e /sys/class/net/vcan0 ]; then echo "socketcan tier: ran above on vcan0"; \
	else $(BIN)/python tools/vmtest/run.py --skip-if-unavailable -- -q -rs -m socketcan tests/socketcan; fi

test-socketcan: $(STAMP)
	$(BIN)/python tools/vmtest/run.py -- -q -rs -m socketcan tests/socketcan

bench: $(STAMP)
	$(BIN)/python benchmarks/diagnosis.py --quick

clean:
	rm -rf $(VENV) .pytest_cache
