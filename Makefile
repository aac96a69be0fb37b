# One command each: every target creates .venv and installs what it needs on a fresh machine.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
INSTALLED := $(VENV)/.installed-dev
# The CPU torch wheel on this machine's disk: an unpinned torch pulls a multi-GB CUDA build.
CONSTRAINTS := -c constraints.txt

.PHONY: setup test test-quick emu-aarch64 demo bench lint clean soak

setup: $(INSTALLED)

$(INSTALLED): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q $(CONSTRAINTS) -e '.[dev,cluster]'
	# MAVProxy (a real ground station, for interoperability tests): its declared dependencies
	# pull opencv-python (clashes with the headless build) and vtk; headless it needs only
	# pymavlink, pyserial and numpy, which the dev extra has.
	$(PIP) install -q --no-deps 'MAVProxy==1.8.75'
	touch $(INSTALLED)

# Two workers (pytest-xdist), a test file to a worker (its module fixtures stay together): the
# SITL tests wait on real time more than they compute, so two at once halve the wall time.
test: $(INSTALLED)
	$(PY) -m pytest -q -n 2 --dist loadfile

# The quick subset: everything but the tests marked slow (SITL missions, subprocess SITL runs,
# the aarch64 emulation). `make test` runs them all.
test-quick: $(INSTALLED)
	$(PY) -m pytest -q -n 2 --dist loadfile -m "not slow"

# qemu-user + an aarch64 Python with onnxruntime in .emu-aarch64/ (Debian and PyPI packages,
# nothing installed into the system), for tests/export/test_export_aarch64.py, which skips
# without it. Idempotent; prints one line with the time it took.
emu-aarch64: $(INSTALLED)
	$(PY) tests/emulation/aarch64_env.py

lint: $(INSTALLED)
	$(PY) -m ruff check .

bench: $(INSTALLED)
	$(PY) bench/run.py

demo: $(INSTALLED)
	$(VENV)/bin/homing-sitl demo --out demo-out

soak: $(INSTALLED)
	$(VENV)/bin/homing-sitl soak --missions 10 --seed 1 --out soak/

clean:
	rm -rf $(VENV) .emu-aarch64 .pytest_cache .ruff_cache demo-out bench/results.json
