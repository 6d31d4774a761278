"""Helpers for the op and model tests."""
import pytest
import torch


def skip_without_cuda():
    """Skip the calling test where no CUDA device is visible (for tests whose parameters are
    built before a skipif mark could apply)."""
    if not torch.cuda.is_available():
        pytest.skip("needs a CUDA device")


def random_points(B, N, D=3, device="cpu", dtype=torch.float32, seed=0, scale=10.0):
    """Continuous random points (drawn in float64, then cast): for float32/float64 no two distances tie
    in practice; for float16/bfloat16 ties can occur and must be broken by the smallest-index rule."""
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B, N, D, generator=g, dtype=torch.float64) * scale).to(dtype).to(device)


def non_contiguous(t):
    """Same values, a non-contiguous layout (a strided view)."""
    big = torch.empty(t.shape[:-1] + (t.shape[-1] * 2,), dtype=t.dtype, device=t.device)
    big[..., ::2] = t
    v = big[..., ::2]
    assert not v.is_contiguous()
    return v


def expected_error(impl):
    """What an argument check raises: ValueError eagerly. Under torch.compile(fullgraph=True) the same
    message arrives wrapped by dynamo: TorchRuntimeError from a fake kernel, Unsupported from a
    Python check in traced code (both TorchDynamoException)."""
    if impl == "compile":
        import torch._dynamo.exc

        return torch._dynamo.exc.TorchDynamoException
    return ValueError
