PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test lint demo bench figures container-test clean

# The editable install leaves the package without bytecode; where PYTHONDONTWRITEBYTECODE is set
# nothing would ever write it and each start would compile every module from source (the MAVLink
# dialect alone: ~0.29 s against ~0.02 s from its .pyc).  compileall skips what is up to date.
install: $(STAMP)
	@$(BIN)/python -m compileall -q companion

# setup.py builds the compiled window loop (companion/estimator/_kernels.c), the counter's
# compiled core (companion/timing/_clockfast.c), the grid's usual case (companion/ingest/_gridfast.c)
# and the compiled receive (companion/mavlink/_fastrx.c) in place.
$(STAMP): pyproject.toml setup.py companion/estimator/_kernels.c companion/timing/_clockfast.c \
		companion/ingest/_gridfast.c companion/mavlink/_fastrx.c
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check companion tests tools
	$(BIN)/mypy companion tools

# The modules that only compute on two workers (at most one per core), a module each so its
# fixtures run once; then the real-time ones (processes, sockets, clocks) one after another, with
# the cores to themselves (tests/conftest.py tells them apart).
test: install lint
	$(BIN)/pytest -q -n auto --maxprocesses 2 --dist loadfile -m "not realtime"
	$(BIN)/pytest -q -m realtime

# The image built with podman and run against the simulator (tests/test_container.py).  Installs
# podman, runc and mmdebstrap from Debian's packages when they are missing (needs root); the
# test's base image and layers are kept, so a second run takes about 40 s.
CONTAINER_PACKAGES := podman runc mmdebstrap uidmap
container-test: $(STAMP)
	@command -v podman >/dev/null && command -v runc >/dev/null && command -v mmdebstrap >/dev/null || \
		{ apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $(CONTAINER_PACKAGES); }
	COMPANION_REQUIRE_PODMAN=1 CONTAINERS_CONF=$${CONTAINERS_CONF:-$(CURDIR)/tools/podman/containers.conf} \
		$(BIN)/pytest -q -rA tests/test_container.py

demo: install
	$(BIN)/python tools/demo.py

bench: install
	$(BIN)/companion bench

figures: $(STAMP)
	$(BIN)/python tools/reproduce_paper.py

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
