# radarlabel: `make demo` and `make test` work on a fresh machine; both go through `make install`.
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.install-stamp
DEMO_DIR ?= demo-out

.PHONY: install demo lint test bench clean

install: $(STAMP)

$(STAMP): pyproject.toml scripts/install.sh
	bash scripts/install.sh
	touch $(STAMP)

demo: install
	bash scripts/demo.sh $(DEMO_DIR)

# ruff (E, F, B, BLE, I, ANN for public functions) and mypy, configured in pyproject.toml
lint: install
	$(BIN)/ruff check .
	$(BIN)/mypy

test: lint
	$(BIN)/python -m pytest -q -p no:cacheprovider

bench: install
	$(BIN)/python -m benchmarks.run --out BENCHMARKS.md

clean:
	rm -rf $(VENV) $(DEMO_DIR) build *.egg-info
