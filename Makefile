# canloop — the two commands a newcomer needs are `make demo` and `make test`.
# Both create .venv and install the project on first use (only python3 is required).

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# Debian packages the suite uses where they exist: Graphviz's dot (the network picture).
# Installed once as root with apt-get where missing; elsewhere the tests that need them skip
# and say so.
# graphviz: the network picture; user-mode-linux, kmod, iproute2: a guest kernel with CAN
# for the SocketCAN tests where the host kernel has none; can-utils: the real candump,
# cansend, cangen, canplayer and cangw those tests use.
DEBIAN_PACKAGES := graphviz user-mode-linux kmod iproute2 can-utils
DEBIAN_COMMANDS := dot linux.uml insmod ip candump
SYSDEPS := $(VENV)/.debian-packages

.PHONY: demo test lint bench graph clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,dev]'
	touch $(STAMP)

$(SYSDEPS): $(STAMP) Makefile
	@if (for c in $(DEBIAN_COMMANDS); do command -v $$c >/dev/null || exit 1; done); then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
		echo "installing Debian packages: $(DEBIAN_PACKAGES)"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $(DEBIAN_PACKAGES) >/dev/null; \
	else echo "note: $(DEBIAN_PACKAGES) not installed (not root): their tests skip"; fi
	touch $(SYSDEPS)

demo: $(STAMP)
	$(VENV)/bin/canloop demo

# Two workers (pytest-xdist). The real-time tests, and the SocketCAN tests that run in a
# User-mode Linux guest (tests/kernel_can_rig.py), share one of them, one after another
# (tests/conftest.py): no two real-time runs compete, and the other worker's virtual-time
# tests, whose results do not depend on the machine's load, fill the time beside them.
# (The whole bench in real time in the guest, which the other worker's load starved, skips
# in a kernel as slow as User-mode Linux.)
TEST_WORKERS ?= 2

test: $(STAMP) $(SYSDEPS)
	$(PY) -m pytest -n $(TEST_WORKERS) --dist loadgroup --durations=25

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

# docs/network.svg (and its DOT source): the communication matrix drawn from the DBC (README).
graph: $(STAMP) $(SYSDEPS)
	$(VENV)/bin/canloop dbc --graph docs/network.dot --graph docs/network.svg

bench: $(STAMP)
	$(PY) -m bench.perf

clean:
	rm -rf $(VENV) reports .pytest_cache .mypy_cache .ruff_cache
