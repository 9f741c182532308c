# genie4d: `make run` and `make test` set up everything they need (see tools/setup.sh), then run.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.genie4d-setup-done
# rclpy needs HOME (or ROS_LOG_DIR) to find its log folder; CI may run without one.
export HOME ?= $(CURDIR)/.home
PYTEST_ARGS ?=

SETUP_INPUTS := tools/setup.sh setup.py setup.cfg package.xml $(wildcard requirements/*.txt) \
                $(shell find msg_defs msg_compat -type f 2>/dev/null)

.PHONY: setup run test lint slow doctor clean distclean

setup: $(STAMP)

$(STAMP): $(SETUP_INPUTS)
	PYTHON=$(PYTHON) VENV=$(CURDIR)/$(VENV) bash tools/setup.sh
	@touch $@

run: setup
	$(VENV)/bin/genie4d doctor

doctor: run

lint: setup
	$(VENV)/bin/ruff check .

test: setup lint
	$(PY) -m pytest $(PYTEST_ARGS)

slow: setup
	$(PY) -m pytest -m slow $(PYTEST_ARGS)

clean:
	rm -rf build log install .pytest_cache .ruff_cache *.egg-info

distclean: clean
	rm -rf $(VENV) .home
