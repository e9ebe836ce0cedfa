# Fresh clone, only python3 needed: `make demo`, `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test install clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/longdpm demo

test: $(STAMP)
	HOME=$${LONGDPM_TEST_HOME:-$$(mktemp -d)} MPLBACKEND=Agg $(BIN)/python -m pytest

clean:
	rm -rf $(VENV) longdpm-demo
