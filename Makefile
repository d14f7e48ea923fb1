# negdamp — the two commands a fresh machine needs are `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: install demo test lint format typecheck pytest bench bench-deps screenshot screenshot-deps lock clean

install: $(STAMP)

# The venv is rebuilt from the lock file whenever the lock or pyproject changes.
$(STAMP): requirements.lock pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check --upgrade "pip>=24"
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -r requirements.lock
	$(BIN)/python -m pip install --quiet --disable-pip-version-check --no-deps -e .
	touch $(STAMP)

demo: install
	$(BIN)/negdamp demo

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: install
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

typecheck: install
	$(BIN)/mypy

# One process by default: the timing assertions of the demo, lab and CAN tests hold on this
# 2-core machine when nothing else runs beside them, and two workers made them flaky (2 of 5
# fresh-clone runs). For a quicker local run: make test PYTEST_ARGS="-n 2 --dist loadscope"
# (each module whole on one worker, its shared demo or session once; slow modules first).
# The 20 slowest tests are listed at the end of each run: where make test's minutes go (the goal
# is under 10).
PYTEST_ARGS ?=
pytest: install
	$(BIN)/pytest -q --durations=20 $(PYTEST_ARGS)

test: lint typecheck pytest

# cyclictest (Debian's rt-tests) measures the machine's own timer latency: the floor the device
# loop is compared against. Installed when missing (root, apt); the bench runs without it too.
bench-deps:
	@command -v cyclictest >/dev/null 2>&1 || (apt-get update -qq && apt-get install -y -qq rt-tests) \
		|| echo "warning: could not install rt-tests (cyclictest); the bench will say so"

bench: install bench-deps
	$(BIN)/negdamp bench

# Headless Chromium renders the Rerun web viewer for `negdamp screenshot` (Debian's package).
screenshot-deps:
	@command -v chromium >/dev/null 2>&1 || (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium)

# docs/img/rerun_demo.png: a demo session in the viewer's default blueprint, 66 s in (during
# the stair descent), replayed from the demo's MCAP recording into Rerun.
screenshot: install screenshot-deps
	$(BIN)/negdamp demo --out runs/screenshot
	$(BIN)/negdamp replay runs/screenshot/ground/recording.mcap --to rerun --end 66 \
		--rerun save runs/screenshot/at66s.rrd
	$(BIN)/negdamp screenshot runs/screenshot/at66s.rrd -o docs/img/rerun_demo.png --wait 30

# Regenerate the pinned lock file from pyproject.toml (needs network access to the package index).
lock: install
	$(BIN)/python -m pip install --quiet uv==0.13.8
	$(BIN)/uv pip compile pyproject.toml --extra ground --extra dev --python-version 3.11 -o requirements.lock

clean:
	rm -rf $(VENV) .mypy_cache .pytest_cache .ruff_cache
