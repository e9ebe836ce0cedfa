# Fresh clone, only python3 needed: `make demo`, `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test install clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet --no-cache-dir -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/longdpm demo

# A throwaway HOME keeps the user's caches out of the tests; it is removed afterwards.
test: $(STAMP)
	home=$${LONGDPM_TEST_HOME:-$$(mktemp -d)}; trap '[ -n "$$LONGDPM_TEST_HOME" ] || rm -rf "$$home"' EXIT; \
	HOME=$$home MPLBACKEND=Agg $(BIN)/python -m pytest

clean:
	rm -rf $(VENV) longdpm-demo
