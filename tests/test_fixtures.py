"""The shared fixtures themselves: the CUDA-only ones leave no trace where they skip."""
import subprocess
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def test_cuda_precision_fixture_sets_up_and_tears_down_cleanly():
    # Regression: monkeypatching torch.backends.*.allow_tf32 made pytest >= 9.2 error at teardown
    # of every test that used it, skipped or not. Run those tests in a child pytest and require
    # a clean result whatever the device.
    before = (torch.backends.cuda.matmul.fp32_precision, torch.backends.cudnn.conv.fp32_precision)
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-k", "cuda",
         "tests/test_graphed.py", "tests/test_fold.py", "tests/test_model.py"],
        cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    assert " error" not in proc.stdout.splitlines()[-1]
    assert (torch.backends.cuda.matmul.fp32_precision, torch.backends.cudnn.conv.fp32_precision) == before
