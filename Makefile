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

# The bundled samples (deterministic: the same command gives byte-identical files). Half resolution keeps them small.
SAMPLE_OPTS := --seed 0 --resolution-scale 0.5 --no-gt-frames --quiet

.PHONY: setup run test lint slow doctor bags clean distclean

setup: $(STAMP)

$(STAMP): $(SETUP_INPUTS)
	PYTHON=$(PYTHON) VENV=$(CURDIR)/$(VENV) bash tools/setup.sh
	@touch $@

run: setup
	$(VENV)/bin/genie4d doctor
	$(VENV)/bin/genie4d run --bag bags/euroc_synth_10s.mcap

doctor: setup
	$(VENV)/bin/genie4d doctor

bags: setup
	rm -rf bags/euroc_synth_10s.mcap bags/euroc_synth_10s bags/tum_dynamic_synth_2s.mcap bags/tum_dynamic_synth_2s
	$(VENV)/bin/genie4d synth --preset euroc --duration 10 --format mcap --out bags/euroc_synth_10s.mcap \
		--sensors imu,cam0 $(SAMPLE_OPTS)
	$(VENV)/bin/genie4d synth --preset tum-dynamic --duration 2 --format mcap --out bags/tum_dynamic_synth_2s.mcap \
		--sensors imu,cam0,depth --depth-encoding 16UC1 $(SAMPLE_OPTS)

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
