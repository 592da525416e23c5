# railsight: `make demo` and `make test` do all the set-up on a fresh machine.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO_DIR ?= demo

.PHONY: install demo lint test bench clean chromium

install: $(STAMP)

# The pinned set in requirements.lock, then railsight itself without re-resolving.
$(STAMP): requirements.lock pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -r requirements.lock
	$(BIN)/python -m pip install --quiet --disable-pip-version-check --no-deps -e .
	touch $(STAMP)

demo: install
	$(BIN)/railsight demo $(DEMO_DIR) --overwrite

# Style and types first (settings in pyproject.toml): a lint or type error fails the tests before they run.
lint: install
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/mypy src

test: install lint chromium
	$(BIN)/python -m pytest -n 2 --dist loadgroup --durations=15 tests

# Headless Chromium for the report's render test: Debian's package, installed when
# missing and we may (root with apt); otherwise that one test is skipped, saying why.
chromium:
	@command -v chromium >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    apt-get install -y --no-install-recommends chromium >/dev/null 2>&1 \
	    || { apt-get update >/dev/null 2>&1 && apt-get install -y --no-install-recommends chromium >/dev/null 2>&1; } \
	    || echo "chromium could not be installed: the report's browser test will be skipped"; \
	  else echo "chromium not found (install Debian's chromium as root): the report's browser test will be skipped"; fi; }

bench: install
	for b in benchmarks/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) $(DEMO_DIR) .pytest_cache .hypothesis
