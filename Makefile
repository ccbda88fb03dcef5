# The README's two commands: `make demo` runs the closed loop (simulated persons hand blocks to
# the services over Zenoh), `make test` runs every test. Both set up what they need on a fresh clone.

VENV   ?= .venv
PY     := $(VENV)/bin/python
PYTHON ?= python3
SUDO   := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

.PHONY: demo test setup system-deps pictures clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "handover needs Python >= 3.11; set PYTHON=python3.11")'
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev,train]'
	@touch $@

# Debian packages the tests use: docker-compose validates compose.yaml (no engine needed);
# chromium runs the panel's browser test (Playwright drives it; it downloads no browser).
SYSTEM_TOOLS := docker-compose chromium
system-deps:
	@missing=""; for t in $(SYSTEM_TOOLS); do command -v $$t >/dev/null || missing="$$missing $$t"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  $(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq $$missing >/dev/null; \
	fi

test: setup system-deps
	$(PY) -m pytest

# Whole handovers through the deployed processes: two simulated persons each present a block, the
# robot takes it, the person lets go (about 40 s). `handover demo` alone replays the bundled recording.
demo: setup
	$(VENV)/bin/handover demo --closed-loop

# The README's quick pictures, made anew: the panel in Chromium during the closed-loop demo
# (handover/screenshot.py: saved once the first person's trial is in Table I and the robot is on its
# way to the second block) and one simulated sample per class. The tests never write into docs/.
# The slow ones come from their own commands: docs/bench.png from `handover bench --out`,
# docs/confusion.png from `handover classifier eval --plot`, docs/classifier_curves.png from training.
pictures: setup system-deps
	$(PY) -m handover.screenshot docs/panel.png
	$(VENV)/bin/handover world show --grid --out docs/class_grid.png

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis build *.egg-info
