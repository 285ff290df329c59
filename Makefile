# Each target sets up .venv on first use; a second `make setup` does nothing.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.matlens-installed

.PHONY: setup demo test bench clean
setup: $(STAMP)

$(STAMP): pyproject.toml
	@bash .ci/setup-venv "$(PYTHON)" "$(VENV)"
	@touch $(STAMP)

demo: setup
	$(BIN)/matlens demo recordings/demo

test: setup
	$(BIN)/python -m pytest

bench: setup
	for b in log_io simulate runner detect material view ingest map slam record transport; do $(BIN)/python bench/$$b.py || exit 1; done

clean:
	rm -rf $(VENV) build *.egg-info
