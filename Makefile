# Development tasks for the localisation package. CI runs `make test`.
# Everything runs in .venv, installed from requirements/lock.txt.

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip --disable-pip-version-check
REQ    := requirements
LOCK   := $(REQ)/lock.txt
SHARE  := $(VENV)/share
PIP_INSTALL := $(PIP) install --progress-bar off -c $(LOCK)
PYTEST_ARGS ?=

# ament_index_python, and through it rclpy, finds packages only via
# AMENT_PREFIX_PATH; the ROS wheels install their share/ trees under the venv
# prefix, and .stamp-package links this package's share/ files there too.
export AMENT_PREFIX_PATH := $(abspath $(VENV))
# Keep DDS discovery on loopback: by default Fast DDS multicasts to
# 239.255.0.1 on every interface, and tests must not send beyond this machine.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST

.PHONY: test bench demo lock clean

# Run the test suite (installs or refreshes the venv first);
# e.g. make test PYTEST_ARGS='-x -k colcon'.
# The sources are byte-compiled first: with PYTHONDONTWRITEBYTECODE set (as on the CI machines) every Python
# process the tests start (CLI commands, node processes) would otherwise compile the package again (~0.3 s each).
test: $(VENV)/.stamp-package
	$(PY) -m compileall -q lie_estimation nodes scripts bench test
	$(PY) -m pytest $(PYTEST_ARGS)

# The live node on a bundled bag replayed in real time x4, with its accuracy as it runs (make demo SPEED=10).
SPEED ?= 4
demo: $(VENV)/.stamp-package
	$(PY) scripts/demo.py --speed $(SPEED)

# Run the benchmarks against jax/jaxlie/gtsam, on the CPU.
bench: $(VENV)/.stamp-package $(VENV)/.stamp-bench
	JAX_PLATFORMS=cpu $(PY) bench/run.py

# Re-resolve every requirement file into requirements/lock.txt (needs PyPI).
lock:
	$(PYTHON) $(REQ)/make_lock.py

# Remove the venv and every build, test and cache artefact.
clean:
	rm -rf $(VENV) build install log .pytest_cache .hypothesis *.egg-info
	find . -name __pycache__ -type d -prune -exec rm -rf {} +

# Create the venv only if it is missing.
$(PY):
	$(PYTHON) -m venv $(VENV)

# Runtime, test (with the [cluster] extra: the tests run a Dask LocalCluster) and build tools; redone only
# when a requirement file changes.
$(VENV)/.stamp-deps: $(LOCK) $(REQ)/runtime.txt $(REQ)/test.txt $(REQ)/cluster.txt $(REQ)/dev.txt | $(PY)
	$(PIP_INSTALL) -r $(REQ)/runtime.txt -r $(REQ)/test.txt -r $(REQ)/cluster.txt -r $(REQ)/dev.txt
	touch $@

# Benchmark-only references, on top of the test venv.
$(VENV)/.stamp-bench: $(LOCK) $(REQ)/bench.txt $(VENV)/.stamp-deps
	$(PIP_INSTALL) -r $(REQ)/bench.txt
	touch $@

# The package itself, editable. Editable installs skip setup.py's data_files,
# so link them where ament_index looks (as colcon --symlink-install would).
$(VENV)/.stamp-package: $(VENV)/.stamp-deps setup.py setup.cfg Makefile
	$(PIP_INSTALL) --no-deps --no-build-isolation --use-pep517 -e .
	mkdir -p $(SHARE)/ament_index/resource_index/packages $(SHARE)/localisation
	ln -sfn $(CURDIR)/resource/localisation $(SHARE)/ament_index/resource_index/packages/
	ln -sfn $(CURDIR)/package.xml $(CURDIR)/config $(CURDIR)/launch $(SHARE)/localisation/
	mkdir -p $(SHARE)/localisation/maps
	ln -sfn $(CURDIR)/bags/*_map.yaml $(SHARE)/localisation/maps/
	touch $@
