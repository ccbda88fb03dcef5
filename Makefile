# The README's two commands: `make demo` runs the system on the bundled recording,
# `make test` runs every test. Both set up what they need on a fresh clone.

VENV   ?= .venv
PY     := $(VENV)/bin/python
PYTHON ?= python3
SUDO   := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

.PHONY: demo test setup system-deps clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "handover needs Python >= 3.11; set PYTHON=python3.11")'
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev,train]'
	@touch $@

# Debian packages the tests use: docker-compose validates compose.yaml (no engine needed).
system-deps:
	@command -v docker-compose >/dev/null || { \
	  echo "installing Debian's docker-compose (validates compose.yaml in the tests)"; \
	  $(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq docker-compose >/dev/null; }

test: setup system-deps
	$(PY) -m pytest

demo: setup
	$(VENV)/bin/handover demo

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis build *.egg-info
