"""The op backend of the model: ``fourdrvo_ops`` (custom C++/CUDA kernels) or its pure-PyTorch reference.

Every point-cloud / sampling op the model uses goes through an ``OpBackend`` returned by
``get_backend``; the model never touches ``torch.ops`` itself. Both backends expose the same
functions with identical signatures and semantics (see ``fourdrvo_ops.reference``), so the same
weights give the same outputs and gradients on either (tested).

The op is looked up on the module *at call time* (not bound at construction), so a backend object
created before an op is registered, or a module reloaded in a test, still dispatches correctly.
``fallback="reference"`` lets the custom backend run while some custom ops are not yet exported:
each missing op resolves to the reference implementation (reported by ``missing_ops()``).
"""
from __future__ import annotations

import importlib
from typing import Optional, Tuple

OP_NAMES: Tuple[str, ...] = (
    "furthest_point_sample", "knn", "gather", "weighted_gather_sum", "deform_sample",
    "cost_volume_preact", "cost_volume_first_layer", "softmax_aggregate", "knn_interpolate", "sample_and_group",
)
BACKENDS = ("custom", "reference")


def _module(name: str):
    if name == "custom":
        return importlib.import_module("fourdrvo_ops")
    if name == "reference":
        return importlib.import_module("fourdrvo_ops.reference")
    raise ValueError(f"backend: expected one of {BACKENDS}, got {name!r}")


class OpBackend:
    """Namespace of the fourdrvo ops on one backend (``.name`` is "custom" or "reference")."""

    def __init__(self, name: str, fallback: Optional[str] = None) -> None:
        self.name = name
        self.fallback = fallback
        self._mod = _module(name)
        self._fb = _module(fallback) if fallback is not None else None

    def _op(self, op: str):
        fn = getattr(self._mod, op, None)
        if fn is None:
            if self._fb is None:
                raise AttributeError(
                    f"backend {self.name!r}: fourdrvo_ops has no op {op!r} in this build; use "
                    f"backend='reference' or get_backend('custom', fallback='reference')")
            fn = getattr(self._fb, op)
        return fn

    def missing_ops(self) -> Tuple[str, ...]:
        """Ops this backend's module does not export (served by the fallback, if any)."""
        return tuple(op for op in OP_NAMES if not hasattr(self._mod, op))

    def __repr__(self) -> str:
        fb = f", fallback={self.fallback!r}" if self.fallback else ""
        return f"OpBackend({self.name!r}{fb})"

    # Explicit methods (not __getattr__) keep the call sites traceable by torch.compile.
    def furthest_point_sample(self, points, k, lengths=None, start_idx=None):
        return self._op("furthest_point_sample")(points, k, lengths, start_idx)

    def knn(self, query, ref, k, query_lengths=None, ref_lengths=None):
        return self._op("knn")(query, ref, k, query_lengths, ref_lengths)

    def gather(self, features, idx):
        return self._op("gather")(features, idx)

    def weighted_gather_sum(self, features, idx, weights):
        return self._op("weighted_gather_sum")(features, idx, weights)

    def deform_sample(self, value, spatial_shapes, level_start_index, loc, weight):
        return self._op("deform_sample")(value, spatial_shapes, level_start_index, loc, weight)

    def cost_volume_preact(self, feat1, feat2, xyz1, xyz2, idx, geo_weight, bias):
        return self._op("cost_volume_preact")(feat1, feat2, xyz1, xyz2, idx, geo_weight, bias)

    def cost_volume_first_layer(self, feat1, feat2, xyz1, xyz2, idx, weight1, weight2, geo_weight, bias):
        return self._op("cost_volume_first_layer")(feat1, feat2, xyz1, xyz2, idx, weight1, weight2, geo_weight, bias)

    def softmax_aggregate(self, scores, values, idx=None):
        return self._op("softmax_aggregate")(scores, values, idx)

    def knn_interpolate(self, src_xyz, src_features, dst_xyz, k=3, src_lengths=None, eps=1e-6):
        return self._op("knn_interpolate")(src_xyz, src_features, dst_xyz, k, src_lengths, eps)

    def sample_and_group(self, xyz, features, npoint, k, lengths=None):
        return self._op("sample_and_group")(xyz, features, npoint, k, lengths)


def get_backend(name: str = "custom", fallback: Optional[str] = None) -> OpBackend:
    """``OpBackend`` for "custom" (``fourdrvo_ops``) or "reference" (``fourdrvo_ops.reference``)."""
    return OpBackend(name, fallback)


__all__ = ["OpBackend", "get_backend", "OP_NAMES", "BACKENDS"]
