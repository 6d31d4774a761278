"""fourdrvo_ops: fast point-cloud and deformable-attention ops for radar / point-cloud networks.

``import fourdrvo_ops`` loads the compiled kernels (CPU, and CUDA where built) registered as torch
custom ops under ``torch.ops.fourdrvo``, with fake kernels (torch.compile / torch.export) and
autograd. ``fourdrvo_ops.reference`` holds a pure-PyTorch implementation of every op with identical
semantics (the test oracle). Conventions for all ops: points ``[B, N, D]``, features channels-last
``[B, N, C]``, indices int64, padded batches with optional ``lengths [B]``; pad index -1, pad
distance +inf, gathered pad rows 0.
"""
from ._loader import BuildMismatchError, build_info, load_extension

load_extension()

from . import reference  # noqa: E402
from .deform import deform_sample  # noqa: E402
from .neighbors import knn  # noqa: E402
from .sampling import furthest_point_sample  # noqa: E402

__all__ = ["build_info", "BuildMismatchError", "deform_sample", "furthest_point_sample", "knn", "reference"]
