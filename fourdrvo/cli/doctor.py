"""``fourdrvo doctor``: what was built, what loads, which devices have kernels."""
from __future__ import annotations


def add_arguments(parser) -> None:
    pass


def run(args) -> int:
    import torch

    print(f"torch {torch.__version__} (CUDA {torch.version.cuda or 'none'}), "
          f"CUDA device visible: {torch.cuda.is_available()}")
    try:
        import fourdrvo_ops
    except ImportError as exc:
        print(f"[ERROR] fourdrvo_ops failed to load: {exc}")
        return 1
    info = fourdrvo_ops.build_info()
    for k, v in info.items():
        print(f"  {k}: {v}")
    return 0
