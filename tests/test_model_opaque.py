"""An op backend whose ops are all opaque to torch.compile (for tracing the model's own code).

Ops that this build of ``fourdrvo_ops`` exports are used as they are (they are custom ops with
fake kernels); every missing one is wrapped here as a test-local ``torch.library.custom_op``
around ``fourdrvo_ops.reference`` with a fake (shape) kernel, so ``torch.compile(fullgraph=True)``
sees exactly what it will see once the real custom ops are merged. Inference only (no autograd
formulas are registered for the wrappers).
"""
from typing import Optional, Tuple

import torch

import fourdrvo_ops
from fourdrvo_ops import reference as R
from fourdrvo.model.backend import OpBackend

Tensor = torch.Tensor
_LIB = "fourdrvo_test"
_WRAPPED = {}


def _define():
    if _WRAPPED:
        return _WRAPPED

    @torch.library.custom_op(f"{_LIB}::furthest_point_sample", mutates_args=())
    def fps(points: Tensor, k: int) -> Tensor:
        return R.furthest_point_sample(points, k)

    @fps.register_fake
    def _(points, k):
        return points.new_empty((points.shape[0], k), dtype=torch.int64)

    @torch.library.custom_op(f"{_LIB}::knn", mutates_args=())
    def knn(query: Tensor, ref: Tensor, k: int) -> Tuple[Tensor, Tensor]:
        return R.knn(query, ref, k)

    @knn.register_fake
    def _(query, ref, k):
        B, M, _ = query.shape
        return query.new_empty((B, M, k)), query.new_empty((B, M, k), dtype=torch.int64)

    @torch.library.custom_op(f"{_LIB}::gather", mutates_args=())
    def gather(features: Tensor, idx: Tensor) -> Tensor:
        return R.gather(features, idx).clone()

    @gather.register_fake
    def _(features, idx):
        return features.new_empty(tuple(idx.shape) + (features.shape[-1],))

    @torch.library.custom_op(f"{_LIB}::weighted_gather_sum", mutates_args=())
    def wgs(features: Tensor, idx: Tensor, weights: Tensor) -> Tensor:
        return R.weighted_gather_sum(features, idx, weights)

    @wgs.register_fake
    def _(features, idx, weights):
        return features.new_empty((idx.shape[0], idx.shape[1], features.shape[-1]))

    @torch.library.custom_op(f"{_LIB}::deform_sample", mutates_args=())
    def deform(value: Tensor, spatial_shapes: Tensor, level_start_index: Tensor, loc: Tensor, weight: Tensor) -> Tensor:
        # the reference returns a permuted (non-contiguous) view; custom ops must match their fake layout
        return R.deform_sample(value, spatial_shapes, level_start_index, loc, weight).contiguous()

    @deform.register_fake
    def _(value, spatial_shapes, level_start_index, loc, weight):
        B, _, H, D = value.shape
        return value.new_empty((B, loc.shape[1], H * D))

    @torch.library.custom_op(f"{_LIB}::cost_volume_preact", mutates_args=())
    def cvp(feat1: Tensor, feat2: Tensor, xyz1: Tensor, xyz2: Tensor, idx: Tensor, geo_weight: Tensor,
            bias: Tensor) -> Tensor:
        return R.cost_volume_preact(feat1, feat2, xyz1, xyz2, idx, geo_weight, bias)

    @cvp.register_fake
    def _(feat1, feat2, xyz1, xyz2, idx, geo_weight, bias):
        return feat1.new_empty(tuple(idx.shape) + (feat1.shape[-1],))

    @torch.library.custom_op(f"{_LIB}::softmax_aggregate", mutates_args=())
    def sagg(scores: Tensor, values: Tensor, idx: Optional[Tensor]) -> Tensor:
        return R.softmax_aggregate(scores, values, idx)

    @sagg.register_fake
    def _(scores, values, idx):
        B, N, _, C = values.shape
        return values.new_empty((B, N, C))

    @torch.library.custom_op(f"{_LIB}::knn_interpolate", mutates_args=())
    def kint(src_xyz: Tensor, src_features: Tensor, dst_xyz: Tensor, k: int, eps: float) -> Tensor:
        return R.knn_interpolate(src_xyz, src_features, dst_xyz, k, None, eps)

    @kint.register_fake
    def _(src_xyz, src_features, dst_xyz, k, eps):
        return src_features.new_empty((dst_xyz.shape[0], dst_xyz.shape[1], src_features.shape[-1]))

    @torch.library.custom_op(f"{_LIB}::sample_and_group", mutates_args=())
    def sag(xyz: Tensor, features: Tensor, npoint: int, k: int) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        a, b, c, d, e = R.sample_and_group(xyz, features, npoint, k)
        return a, b, c.clone(), d, e

    @sag.register_fake
    def _(xyz, features, npoint, k):
        B = xyz.shape[0]
        return (xyz.new_empty((B, npoint, 3)), xyz.new_empty((B, npoint, k, 3)),
                features.new_empty((B, npoint, k, features.shape[-1])),
                xyz.new_empty((B, npoint), dtype=torch.int64), xyz.new_empty((B, npoint, k), dtype=torch.int64))

    _WRAPPED.update(
        furthest_point_sample=lambda points, k, lengths=None, start_idx=None: fps(points, k),
        knn=lambda q, r, k, ql=None, rl=None: knn(q, r, k),
        gather=gather, weighted_gather_sum=wgs, deform_sample=deform, cost_volume_preact=cvp,
        softmax_aggregate=lambda s, v, idx=None: sagg(s, v, idx),
        knn_interpolate=lambda s, f, d, k=3, sl=None, eps=1e-6: kint(s, f, d, k, eps),
        sample_and_group=lambda xyz, f, npoint, k, lengths=None: sag(xyz, f, npoint, k),
    )
    return _WRAPPED


class _OpaqueBackend(OpBackend):
    def __init__(self):
        super().__init__("custom")
        self.name = "custom+opaque-reference"
        self._wrapped = _define()

    def _op(self, op):
        fn = getattr(fourdrvo_ops, op, None)
        return fn if fn is not None else self._wrapped[op]


def opaque_backend() -> OpBackend:
    return _OpaqueBackend()


def test_opaque_backend_matches_reference_values():
    be, ref = opaque_backend(), OpBackend("reference")
    g = torch.Generator().manual_seed(0)
    f = torch.randn(2, 10, 4, generator=g)
    idx = torch.randint(0, 10, (2, 5, 3), generator=g)
    assert torch.equal(be.gather(f, idx), ref.gather(f, idx))
    xyz = torch.randn(2, 10, 3, generator=g)
    assert torch.equal(be.knn_interpolate(xyz, f, xyz[:, :4], 3), ref.knn_interpolate(xyz, f, xyz[:, :4], 3))
