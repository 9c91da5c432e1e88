# The two commands a new machine needs: `make quickstart` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# Debian libraries for headless MuJoCo rendering (OSMesa fallback, Mesa EGL on GPU machines), and
# PostgreSQL, whose server the sweep tests start on a free localhost port (multi-machine storages).
DEB_PACKAGES := libosmesa6 libegl1 libegl-mesa0 libgl1 libglfw3 postgresql
QUICKSTART_DIR ?= runs/quickstart
# The fast suite runs in worker processes (pytest-xdist), one per core up to 4, each with one torch
# thread: a single pytest process keeps one of two cores busy, and one thread a worker keeps the tests'
# numerics the same on any machine. `make test TEST_WORKERS=1` runs it in one process.
TEST_WORKERS ?= $(shell n=$$(nproc 2>/dev/null || echo 1); echo $$(( n < 4 ? n : 4 )))

.PHONY: install test test-all quickstart bench clean

install: $(STAMP)

$(STAMP): pyproject.toml
	@missing=""; for p in $(DEB_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
		echo "installing Debian packages:$$missing"; \
		SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
		$$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends $$missing; \
	fi
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

test: install
	OMP_NUM_THREADS=1 $(BIN)/python -m pytest -m "not slow" -q -n $(TEST_WORKERS)

# The slow tests one at a time: they time kills, start DDP pairs, pools and PostgreSQL of their own.
test-all: test
	$(BIN)/python -m pytest -m slow -q

quickstart: install
	QUICKSTART_DIR=$(QUICKSTART_DIR) bash scripts/quickstart.sh

bench: install
	for b in benchmarks/*.py; do $(BIN)/python $$b; done

clean:
	rm -rf $(VENV) .pytest_cache
