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


@pytest.fixture
def full_fp32():
    """Full float32 for CUDA matmuls and convolutions (Hopper runs cuDNN convolutions in TF32 by
    default, about 1e-3 relative per op), restored afterwards through torch's precision API.

    Skips before touching anything where no CUDA device is visible, so skipped tests have no side
    effects. (Monkeypatching the legacy ``allow_tf32`` attributes breaks under pytest >= 9.2, which
    cannot undo attributes that ``torch.backends`` serves through ``__getattr__``.)"""
    if not CUDA:
        pytest.skip("needs a CUDA device")
    matmul, conv = torch.backends.cuda.matmul, torch.backends.cudnn.conv
    saved = (matmul.fp32_precision, conv.fp32_precision)
    matmul.fp32_precision = conv.fp32_precision = "ieee"
    try:
        yield
    finally:
        matmul.fp32_precision, conv.fp32_precision = saved
