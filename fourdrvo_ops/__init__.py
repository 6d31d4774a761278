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
from .composites import knn_interpolate, sample_and_group  # noqa: E402
from .cost_volume import (cost_volume_first_layer, cost_volume_linear, cost_volume_preact,  # noqa: E402
                          geometric_code, softmax_aggregate)
from .deform_sample import deform_sample  # noqa: E402
from .fps import furthest_point_sample  # noqa: E402
from .gather import gather, weighted_gather_sum  # noqa: E402
from .knn import knn  # noqa: E402

__all__ = ["build_info", "BuildMismatchError", "furthest_point_sample", "gather", "knn", "knn_interpolate",
           "reference", "sample_and_group", "weighted_gather_sum", "deform_sample", "cost_volume_preact",
           "cost_volume_first_layer", "softmax_aggregate", "geometric_code", "cost_volume_linear"]
