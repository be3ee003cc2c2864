# NeuroLoc ROS. `make demo` and `make test` install what they need into .venv first.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup test test-fast coverage lint demo bench lock clean

setup: $(STAMP)

# uv (pinned in the lock, bootstrapped by pip) unpacks the wheels in parallel: 3 s against pip's 48 s
# on a 2-core AVX2 EPYC (2026-12-22, wheels cached); pip installs them if uv cannot. uv reads no
# pip.conf, so pip's find-links (a local wheel folder, as for torch's +cpu build) are handed on.
# compileall byte-compiles on every core (the environment may forbid writing .pyc at import); test
# folders are left out, and torch's one test helper in 3.12 syntax, which 3.11 cannot compile.
FIND_LINKS = $(foreach d,$(sort $(PIP_FIND_LINKS) $(shell $(PYTHON) -m pip config get global.find-links 2>/dev/null)),--find-links $(d))
$(STAMP): requirements.lock setup.py setup.cfg package.xml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	sed -n '/^uv==/,/--hash/p' requirements.lock > $(VENV)/uv.lock
	$(PY) -m pip install --quiet --no-compile --require-hashes --no-deps -r $(VENV)/uv.lock \
		&& $(VENV)/bin/uv pip install --python $(PY) --quiet --require-hashes --no-deps $(FIND_LINKS) \
			--index-strategy unsafe-best-match -r requirements.lock \
		|| { echo "make setup: uv could not install requirements.lock; pip installs it"; \
			$(PY) -m pip install --quiet --no-compile --require-hashes --no-deps -r requirements.lock; }
	$(PY) -m compileall -q -j 0 -x '(py312_intrinsics|/tests/)' $(VENV)/lib > /dev/null & \
		$(PY) -m pip install --quiet --no-deps --no-build-isolation -e . && wait $$!
	touch $(STAMP)

# pytest-xdist workers; a test module runs whole on one worker (its module fixtures: nodes, maps),
# the longest first (test/conftest.py's LONGEST_FIRST, not xdist's order by test count). Three
# workers on 2 cores measured 6 min 53 s and 8 min 26 s of pytest against two's 7 min 23 s and
# 7 min 42 s at nearly the same commits (2-core AVX2 EPYC, 2026-12-22): no steady gain, so two.
JOBS ?= 2
PYTEST := $(PY) -m pytest -q -n $(JOBS) --dist loadfile --no-loadscope-reorder

# mypy (20 s on one core) runs beside pytest, whose workers wait on nodes and processes part of the
# time; its report follows pytest's, and either failing fails the target.
MYPY_BESIDE = mkdir -p build; { $(PY) -m mypy > build/mypy.txt 2>&1; echo $$? > build/mypy.rc; } &
MYPY_RESULT = tests=$$?; wait; cat build/mypy.txt; [ $$tests -eq 0 ] && [ "$$(cat build/mypy.rc)" -eq 0 ]

test: setup
	$(PY) -m ruff check .
	$(MYPY_BESIDE) $(PYTEST) test; $(MYPY_RESULT)

# The fast tier: no DDS, no training, no structure from motion, ONNX export or map build (markers
# `ros`, `train`, `slow`); make test runs them all.
test-fast: setup
	$(PY) -m ruff check .
	$(MYPY_BESIDE) $(PYTEST) -m "not ros and not train and not slow" test; $(MYPY_RESULT)

# The whole suite under coverage.py, the processes it starts included (pyproject.toml): build/coverage/.
coverage: setup
	rm -rf build/coverage && mkdir -p build/coverage
	$(PYTEST) --cov --cov-report=term:skip-covered --cov-report=json:build/coverage/coverage.json test

lint: setup
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m mypy

demo: setup
	$(VENV)/bin/neuroloc demo

bench: setup
	$(VENV)/bin/neuroloc bench model
	$(VENV)/bin/neuroloc bench synth
	$(VENV)/bin/neuroloc bench train
	$(VENV)/bin/neuroloc bench node
	$(VENV)/bin/neuroloc bench bag
	$(VENV)/bin/neuroloc bench soak --minutes 10

# Re-resolve requirements.in and pin every wheel with its sha256.
lock: setup
	rm -rf build/wheels
	$(PY) -m pip download --quiet -r requirements.in -d build/wheels
	$(PY) tools/lock.py build/wheels requirements.lock

clean:
	rm -rf $(VENV) build out *.egg-info
