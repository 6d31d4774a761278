# The two commands of the README:
#   make demo   - generate a synthetic clip, run the bundled model and the baselines: table, plots, trajectories
#   make test   - set up everything (torch, requirements, the compiled ops) and run the test suite
PYTHON ?= python
PYTEST_ARGS ?= -q
# the exact versions the tests pass with (requirements.txt holds the allowed ranges)
PIP_INSTALL = $(PYTHON) -m pip install -c constraints.txt

.PHONY: setup build rebuild test lint test-cuda cuda-check bench demo wheel test-wheel check-latest clean

# torch first (constraints.txt's version; an existing torch, e.g. a CUDA build, is kept), then the
# requirements at the tested versions, then the package built against that torch (no build
# isolation: torch is not a build requirement).
setup:
	@$(PYTHON) -c "import torch" 2>/dev/null || $(PIP_INSTALL) torch
	$(PIP_INSTALL) -r requirements.txt
	$(MAKE) build

# Compiles only when needed (tools/ext_is_current.py: installed from this checkout, the library newer
# than csrc/ and setup.py, and loading into this torch); `make rebuild` always compiles.
build:
	@$(PYTHON) tools/ext_is_current.py -v || $(MAKE) rebuild

# A per-Python-version library from before the stable-ABI port (_C.cpython-*.so) would shadow the
# new _C.abi3.so (the loader refuses to import then): it goes first.
rebuild:
	rm -f fourdrvo_ops/_C.cpython-*.so
	$(PYTHON) -m pip install --no-build-isolation --no-deps -e .

test: setup
	$(PYTHON) -m pytest $(PYTEST_ARGS)

# The layer contracts of .importlinter (which package may import which).
lint:
	lint-imports

# On a GPU machine: CUDA tests only, plus the sanitizers over the CUDA op tests.
test-cuda: build
	$(PYTHON) -m pytest $(PYTEST_ARGS) -m cuda

cuda-check:
	tools/check_cuda_compiles.sh

# The bundled 4DRVO-Net and GICP / KISS-ICP on a generated (and cached) 150-frame clip.
demo: setup
	$(PYTHON) -m fourdrvo demo

bench:
	$(PYTHON) benchmarks/bench_ops.py

# one abi3 wheel of this kind of build (fourdrvo-0.1.0+cpu-cp310-abi3-...), for torch 2.11 on: see README "Install"
wheel:
	$(PYTHON) -m pip wheel --no-build-isolation --no-deps -w dist .

# the wheel installed with its dependencies in a fresh venv, op tests run there
test-wheel:
	tools/test_wheel.sh

# newest releases within requirements.txt's ranges in a throw-away venv, whole suite (not CI)
check-latest:
	tools/check_latest.sh

clean:
	rm -rf build dist *.egg-info fourdrvo_ops/_C*.so
