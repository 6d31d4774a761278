// deform_sample (multi-scale deformable attention sampling) and its backward on the CPU.
//
// Forward: parallel over the (b, q, h) rows; each row accumulates its D channels in a thread-local
// acc_t buffer over the levels and points, the corner indices and weights coming from
// common/bilinear.h (the helper the CUDA kernels use). Inputs are converted once to the
// accumulation dtype (float32 for half/bfloat16/float32, float64 for float64), which also makes
// them contiguous.
// Backward: parallel over the (b, h) pairs. value[b, :, h, :] is read and grad_value[b, :, h, :]
// written by the pair's queries only, so each thread owns its slice of the scatter and sums into it
// in a fixed order (q, l, p, corner): deterministic by construction, no atomics; grad_loc and
// grad_weight rows (b, q, h) are owned by the pair too.

#include <algorithm>
#include <tuple>
#include <vector>

#include "common/bilinear.h"
#include "common/deform_sample_checks.h"
#include "common/vec.h"

namespace fourdrvo {
namespace {

Tensor deform_sample_cpu(const Tensor& value_in, const Tensor& shapes_in, const Tensor& starts_in,
                             const Tensor& loc_in, const Tensor& weight_in) {
  check_deform_args(value_in, shapes_in, starts_in, loc_in, weight_in);
  const int64_t B = value_in.size(0), S = value_in.size(1), H = value_in.size(2), D = value_in.size(3);
  const int64_t L = shapes_in.size(0), Q = loc_in.size(1), P = loc_in.size(4);
  check_deform_levels_cpu(shapes_in, starts_in, S);
  Tensor out = empty({B, Q, H * D}, options(value_in));
  const int64_t rows = B * Q * H;
  if (rows == 0 || D == 0) return out;
  const Tensor shapes = contig(shapes_in), starts = contig(starts_in);
  const int64_t* shp = shapes.const_data_ptr<int64_t>();
  const int64_t* stp = starts.const_data_ptr<int64_t>();
  FDR_DISPATCH_FLOATING(value_in.scalar_type(), "deform_sample_cpu", [&] {
    using acc_t = acc_type_t<scalar_t>;
    const auto acc = scalar_type_v<acc_t>;
    const Tensor value = to_contiguous(value_in, acc);
    const Tensor loc = to_contiguous(loc_in, acc);
    const Tensor weight = to_contiguous(weight_in, acc);
    const acc_t* vp = value.const_data_ptr<acc_t>();
    const acc_t* lp = loc.const_data_ptr<acc_t>();
    const acc_t* wp = weight.const_data_ptr<acc_t>();
    scalar_t* op = out.mutable_data_ptr<scalar_t>();
    const int64_t grain = std::max<int64_t>(1, 16384 / std::max<int64_t>(1, L * P * 4 * D));
    parallel_for(0, rows, grain, [&](int64_t r0, int64_t r1) {
      std::vector<acc_t> accum(D);
      for (int64_t row = r0; row < r1; ++row) {
        const int64_t b = row / (Q * H), h = row % H;
        std::fill(accum.begin(), accum.end(), acc_t(0));
        acc_t* ac = accum.data();
        for (int64_t l = 0; l < L; ++l) {
          const int64_t Hl = shp[2 * l], Wl = shp[2 * l + 1], start = stp[l];
          for (int64_t p = 0; p < P; ++p) {
            const int64_t i = (row * L + l) * P + p;
            BilinearCorners<acc_t> c;
            if (!bilinear_corners(lp[2 * i], lp[2 * i + 1], Hl, Wl, c)) continue;
            const acc_t a = wp[i];
            for (int k = 0; k < 4; ++k) {
              if (!(c.mask >> k & 1)) continue;
              const acc_t cw = a * c.w[k];
              const acc_t* v = vp + ((b * S + start + c.idx[k]) * H + h) * D;
              for (int64_t ch = 0; ch < D; ++ch) ac[ch] += cw * v[ch];
            }
          }
        }
        scalar_t* o = op + row * D;
        for (int64_t ch = 0; ch < D; ++ch) o[ch] = static_cast<scalar_t>(ac[ch]);
      }
    });
  });
  return out;
}

std::tuple<Tensor, Tensor, Tensor> deform_sample_backward_cpu(
    const Tensor& grad_in, const Tensor& value_in, const Tensor& shapes_in, const Tensor& starts_in,
    const Tensor& loc_in, const Tensor& weight_in, bool /*deterministic: always*/) {
  check_deform_backward_args(grad_in, value_in, shapes_in, starts_in, loc_in, weight_in);
  const int64_t B = value_in.size(0), S = value_in.size(1), H = value_in.size(2), D = value_in.size(3);
  const int64_t L = shapes_in.size(0), Q = loc_in.size(1), P = loc_in.size(4);
  check_deform_levels_cpu(shapes_in, starts_in, S);
  const Tensor shapes = contig(shapes_in), starts = contig(starts_in);
  const int64_t* shp = shapes.const_data_ptr<int64_t>();
  const int64_t* stp = starts.const_data_ptr<int64_t>();
  Tensor grad_value, grad_loc, grad_weight;
  FDR_DISPATCH_FLOATING(value_in.scalar_type(), "deform_sample_backward_cpu",
                                  [&] {
    using acc_t = acc_type_t<scalar_t>;
    const auto acc = scalar_type_v<acc_t>;
    const Tensor value = to_contiguous(value_in, acc);
    const Tensor loc = to_contiguous(loc_in, acc);
    const Tensor weight = to_contiguous(weight_in, acc);
    const Tensor grad = to_contiguous(grad_in, acc);
    Tensor gv = zeros({B, S, H, D}, options(value));
    Tensor gl = zeros({B, Q, H, L, P, 2}, options(value));
    Tensor gw = zeros({B, Q, H, L, P}, options(value));
    const acc_t* vp = value.const_data_ptr<acc_t>();
    const acc_t* lp = loc.const_data_ptr<acc_t>();
    const acc_t* wp = weight.const_data_ptr<acc_t>();
    const acc_t* gp = grad.const_data_ptr<acc_t>();
    acc_t* gvp = gv.mutable_data_ptr<acc_t>();
    acc_t* glp = gl.mutable_data_ptr<acc_t>();
    acc_t* gwp = gw.mutable_data_ptr<acc_t>();
    if (B * H > 0 && Q > 0) {
      parallel_for(0, B * H, 1, [&](int64_t p0, int64_t p1) {
        std::vector<BilinearCorners<acc_t>> corners(L * P);
        std::vector<char> inside(L * P);
        for (int64_t bh = p0; bh < p1; ++bh) {
          const int64_t b = bh / H, h = bh % H;
          for (int64_t q = 0; q < Q; ++q) {
            const int64_t row = (b * Q + q) * H + h;
            const acc_t* g = gp + row * D;
            // The corners of one query's L*P samples are random rows of value and grad_value,
            // almost always cache misses (the two tensors are 66 MB at radar scale): find them all
            // and prefetch them first, so that the misses overlap instead of coming one by one.
            for (int64_t l = 0; l < L; ++l) {
              const int64_t Hl = shp[2 * l], Wl = shp[2 * l + 1], start = stp[l];
              for (int64_t p = 0; p < P; ++p) {
                const int64_t i = (row * L + l) * P + p, j = l * P + p;
                BilinearCorners<acc_t>& c = corners[j];
                inside[j] = bilinear_corners(lp[2 * i], lp[2 * i + 1], Hl, Wl, c);
                if (!inside[j]) continue;
                for (int k = 0; k < 4; ++k) {
                  if (!(c.mask >> k & 1)) continue;
                  const int64_t off = ((b * S + start + c.idx[k]) * H + h) * D;
                  FDR_PREFETCH(vp + off, 0);
                  FDR_PREFETCH(gvp + off, 1);
                }
              }
            }
            for (int64_t l = 0; l < L; ++l) {
              const int64_t Hl = shp[2 * l], Wl = shp[2 * l + 1], start = stp[l];
              for (int64_t p = 0; p < P; ++p) {
                const int64_t i = (row * L + l) * P + p;
                if (!inside[l * P + p]) continue;
                const BilinearCorners<acc_t>& c = corners[l * P + p];
                const acc_t a = wp[i];
                acc_t dot[4] = {acc_t(0), acc_t(0), acc_t(0), acc_t(0)};
                for (int k = 0; k < 4; ++k) {
                  if (!(c.mask >> k & 1)) continue;
                  const int64_t off = ((b * S + start + c.idx[k]) * H + h) * D;
                  const acc_t* v = vp + off;
                  acc_t* gvr = gvp + off;
                  const acc_t cw = a * c.w[k];
                  acc_t d = acc_t(0);
                  for (int64_t ch = 0; ch < D; ++ch) {
                    d += g[ch] * v[ch];
                    gvr[ch] += cw * g[ch];
                  }
                  dot[k] = d;
                }
                acc_t gx, gy;
                bilinear_grad_xy(c, dot, gx, gy);
                gwp[i] = c.w[0] * dot[0] + c.w[1] * dot[1] + c.w[2] * dot[2] + c.w[3] * dot[3];
                glp[2 * i] = a * gx * acc_t(Wl);
                glp[2 * i + 1] = a * gy * acc_t(Hl);
              }
            }
          }
        }
      });
    }
    grad_value = to_dtype(gv, value_in.scalar_type());
    grad_loc = to_dtype(gl, loc_in.scalar_type());
    grad_weight = to_dtype(gw, weight_in.scalar_type());
  });
  return {grad_value, grad_loc, grad_weight};
}

}  // namespace

STABLE_TORCH_LIBRARY_IMPL(fourdrvo, CPU, m) {
  m.impl("deform_sample", TORCH_BOX(&deform_sample_cpu));
  m.impl("_deform_sample_backward", TORCH_BOX(&deform_sample_backward_cpu));
}

}  // namespace fourdrvo
