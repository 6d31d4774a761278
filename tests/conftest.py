"""Shared test fixtures: the device list (CUDA cases are skipped where no GPU is visible)."""
import pytest
import torch

CUDA = torch.cuda.is_available()
DEVICES = ["cpu", pytest.param("cuda", marks=[pytest.mark.cuda, pytest.mark.skipif(not CUDA, reason="needs a CUDA device")])]
FLOAT_DTYPES = [torch.float32, torch.float64, torch.float16, torch.bfloat16]


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield


def pytest_collection_modifyitems(config, items):
    """Every test that touches CUDA carries the ``cuda`` marker, so ``pytest -m cuda`` (and the
    sanitizer runs of tools/gpu_check.sh) select the CUDA-only tests too, not just the ``[cuda]``
    parametrisations."""
    for item in items:
        if "cuda" in item.name.lower():
            item.add_marker(pytest.mark.cuda)


@pytest.fixture(scope="module")
def one_thread():
    """torch on one thread for a module: model tests run many tiny ops, where a second OpenMP
    thread only spins against the first on a shared 2-core box."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
