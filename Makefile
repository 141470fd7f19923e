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

# One pytest worker per core (at most 4). Each test file runs on one worker, so its module fixtures
# are built once, and the files that drive Chromium share one worker (tests/conftest.py).
# TEST_WORKERS=0 runs everything in this process, in file order.
TEST_WORKERS ?= auto
test: lint
	$(BIN)/python -m pytest -q -p no:cacheprovider -n $(TEST_WORKERS) --maxprocesses 4 --dist loadgroup

bench: install
	$(BIN)/python -m benchmarks.run --out BENCHMARKS.md

clean:
	rm -rf $(VENV) $(DEMO_DIR) build *.egg-info
