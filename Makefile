# The two commands of the README:
#   make demo   - generate a synthetic clip, run the bundled model and the baselines: table, plots, trajectories
#   make test   - set up everything (torch, requirements, the compiled ops) and run the test suite
PYTHON ?= python
TORCH_VERSION ?= 2.13.0
PYTEST_ARGS ?= -q

.PHONY: setup build test lint test-cuda cuda-check bench demo wheel clean

# torch first (the CPU wheel on a CPU machine; an existing CUDA torch is kept), then the requirements,
# then the package built against that torch (no build isolation: torch is not a build requirement).
setup:
	@$(PYTHON) -c "import torch" 2>/dev/null || $(PYTHON) -m pip install "torch==$(TORCH_VERSION)"
	$(PYTHON) -m pip install -r requirements.txt
	$(MAKE) build

build:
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

wheel:
	$(PYTHON) -m pip wheel --no-build-isolation --no-deps -w dist .

clean:
	rm -rf build dist *.egg-info fourdrvo_ops/_C*.so
