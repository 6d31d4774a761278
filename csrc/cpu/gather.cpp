// gather and weighted_gather_sum (and their backward ops) on the CPU.
//
// gather copies whole rows (memcpy of C elements, dtype-agnostic), parallel over the output rows.
// weighted_gather_sum accumulates each output row in a per-thread float32 (float64) buffer that is
// reused for all the rows of the thread. The backward scatters (grad_features) run in parallel over
// (batch, channel slab) tasks: every task owns a disjoint block of the gradient and visits its
// sources in ascending order, so the result is deterministic by construction. grad_weights is a
// per-(b, m, k) dot product over the channels, parallel over the output rows.
//
// Index values are checked here (IndexError naming idx for values outside [-1, N)); on CUDA they
// cannot be checked without a device sync and out-of-range indices are treated as padding.

#include <algorithm>
#include <cstring>
#include <tuple>
#include <type_traits>
#include <vector>

#include "common/gather_checks.h"
#include "common/vec.h"

namespace fourdrvo {
namespace {

// Channel slab of the scatter tasks: enough tasks to keep every thread busy even for B = 1, but
// slabs of at least 16 channels so each inner loop still vectorises.
int64_t scatter_slab(int64_t B, int64_t C) {
  const int64_t want = std::max<int64_t>(1,
      (2 * int64_t(torch::stable::get_num_threads()) + B - 1) / std::max<int64_t>(1, B));
  return std::max<int64_t>(16, (C + want - 1) / want);
}

// dst[(b, idx[b, l]), c0:c1] += src[(b, l), c0:c1] for one batch element, sources in ascending l.
template <typename acc_t>
void scatter_rows(acc_t* dst, const acc_t* src, const int64_t* ip, int64_t b, int64_t L, int64_t n, int64_t C,
                  int64_t c0, int64_t c1) {
  for (int64_t l = 0; l < L; ++l) {
    const int64_t r = b * L + l;
    const int64_t j = ip[r];
    if (j < 0) continue;
    acc_t* d = dst + (b * n + j) * C;
    const acc_t* s = src + r * C;
    for (int64_t c = c0; c < c1; ++c) d[c] += s[c];
  }
}

Tensor gather_cpu(const Tensor& features_in, const Tensor& idx_in) {
  check_gather_args(features_in, idx_in);
  const Tensor features = contig(features_in);
  const Tensor idx = contig(idx_in);
  const int64_t B = features.size(0), N = features.size(1), C = features.size(2);
  std::vector<int64_t> shape(idx.sizes().begin(), idx.sizes().end());
  shape.push_back(C);
  Tensor out = empty(shape, options(features));
  const int64_t* ip = idx.const_data_ptr<int64_t>();
  check_index_range(ip, idx.numel(), N);
  if (out.numel() == 0) return out;
  const int64_t L = idx.numel() / B;
  const int64_t row_bytes = C * int64_t(features.element_size());
  const char* fp = static_cast<const char*>(features.data_ptr());
  char* op = static_cast<char*>(out.data_ptr());
  parallel_for(0, B * L, std::max<int64_t>(1, 65536 / row_bytes), [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      const int64_t j = ip[r];
      char* dst = op + r * row_bytes;
      if (j < 0) {
        std::memset(dst, 0, size_t(row_bytes));
      } else {
        std::memcpy(dst, fp + ((r / L) * N + j) * row_bytes, size_t(row_bytes));
      }
    }
  });
  return out;
}

Tensor gather_backward_cpu(const Tensor& grad_in, const Tensor& idx_in, int64_t n,
                               bool /*deterministic: always*/) {
  check_gather_backward_args(grad_in, idx_in, n);
  const Tensor idx = contig(idx_in);
  const int64_t B = idx.size(0), C = grad_in.size(-1);
  const int64_t* ip = idx.const_data_ptr<int64_t>();
  check_index_range(ip, idx.numel(), n);
  Tensor result;
  FDR_DISPATCH_FLOATING(grad_in.scalar_type(), "gather_backward_cpu", [&] {
    using acc_t = acc_type_t<scalar_t>;
    const Tensor g = to_contiguous(grad_in, scalar_type_v<acc_t>);
    Tensor out = zeros({B, n, C}, options(g));
    if (B > 0 && n > 0 && C > 0 && idx.numel() > 0) {
      const int64_t L = idx.numel() / B;
      const int64_t slab = scatter_slab(B, C);
      const int64_t slabs = (C + slab - 1) / slab;
      const acc_t* gp = g.const_data_ptr<acc_t>();
      acc_t* op = out.mutable_data_ptr<acc_t>();
      parallel_for(0, B * slabs, 1, [&](int64_t t0, int64_t t1) {
        for (int64_t t = t0; t < t1; ++t) {
          const int64_t b = t / slabs, c0 = (t % slabs) * slab;
          scatter_rows<acc_t>(op, gp, ip, b, L, n, C, c0, std::min(C, c0 + slab));
        }
      });
    }
    result = to_dtype(out, grad_in.scalar_type());
  });
  return result;
}

Tensor weighted_gather_sum_cpu(const Tensor& features_in, const Tensor& idx_in,
                                   const Tensor& weights_in) {
  check_wgs_args(features_in, idx_in, weights_in);
  const Tensor idx = contig(idx_in);
  const int64_t B = features_in.size(0), N = features_in.size(1), C = features_in.size(2);
  const int64_t M = idx.size(1), K = idx.size(2);
  const bool per_channel = weights_in.dim() == 4;
  const int64_t* ip = idx.const_data_ptr<int64_t>();
  check_index_range(ip, idx.numel(), N);
  Tensor out = empty({B, M, C}, options(features_in));
  if (out.numel() == 0) return out;
  FDR_DISPATCH_FLOATING(features_in.scalar_type(), "weighted_gather_sum_cpu", [&] {
    using acc_t = acc_type_t<scalar_t>;
    const auto acc_st = scalar_type_v<acc_t>;
    const Tensor f = to_contiguous(features_in, acc_st);
    const Tensor w = to_contiguous(weights_in, acc_st);
    const acc_t* fp = f.const_data_ptr<acc_t>();
    const acc_t* wp = w.const_data_ptr<acc_t>();
    scalar_t* op = out.mutable_data_ptr<scalar_t>();
    parallel_for(0, B * M, std::max<int64_t>(1, 4096 / std::max<int64_t>(1, K * C)), [&](int64_t r0, int64_t r1) {
      std::vector<acc_t> acc(static_cast<size_t>(C));
      for (int64_t row = r0; row < r1; ++row) {
        const int64_t b = row / M;
        std::fill(acc.begin(), acc.end(), acc_t(0));
        acc_t* a = acc.data();
        for (int64_t k = 0; k < K; ++k) {
          const int64_t s = row * K + k;
          const int64_t j = ip[s];
          if (j < 0) continue;  // padding contributes nothing, whatever its weight
          const acc_t* fr = fp + (b * N + j) * C;
          if (per_channel) {
            const acc_t* wr = wp + s * C;
            for (int64_t c = 0; c < C; ++c) a[c] += wr[c] * fr[c];
          } else {
            const acc_t wv = wp[s];
            for (int64_t c = 0; c < C; ++c) a[c] += wv * fr[c];
          }
        }
        scalar_t* o = op + row * C;
        for (int64_t c = 0; c < C; ++c) o[c] = static_cast<scalar_t>(a[c]);
      }
    });
  });
  return out;
}

std::tuple<Tensor, Tensor> weighted_gather_sum_backward_cpu(const Tensor& grad_in,
                                                                    const Tensor& features_in,
                                                                    const Tensor& idx_in,
                                                                    const Tensor& weights_in,
                                                                    bool /*deterministic: always*/) {
  check_wgs_backward_args(grad_in, features_in, idx_in, weights_in);
  const Tensor idx = contig(idx_in);
  const int64_t B = features_in.size(0), N = features_in.size(1), C = features_in.size(2);
  const int64_t M = idx.size(1), K = idx.size(2);
  const bool per_channel = weights_in.dim() == 4;
  const int64_t* ip = idx.const_data_ptr<int64_t>();
  check_index_range(ip, idx.numel(), N);
  Tensor grad_f, grad_w;
  FDR_DISPATCH_FLOATING(features_in.scalar_type(), "wgs_backward_cpu", [&] {
    using acc_t = acc_type_t<scalar_t>;
    const auto acc_st = scalar_type_v<acc_t>;
    const Tensor g = to_contiguous(grad_in, acc_st);
    const Tensor f = to_contiguous(features_in, acc_st);
    const Tensor w = to_contiguous(weights_in, acc_st);
    Tensor gf = zeros({B, N, C}, options(f));
    Tensor gw = empty(w.sizes(), options(w));
    const acc_t* gp = g.const_data_ptr<acc_t>();
    const acc_t* fp = f.const_data_ptr<acc_t>();
    const acc_t* wp = w.const_data_ptr<acc_t>();
    acc_t* gwp = gw.mutable_data_ptr<acc_t>();
    acc_t* gfp = gf.mutable_data_ptr<acc_t>();
    // grad_weights: a dot over C per slot (or an elementwise product for per-channel weights).
    parallel_for(0, B * M, std::max<int64_t>(1, 4096 / std::max<int64_t>(1, K * C)), [&](int64_t r0, int64_t r1) {
      for (int64_t row = r0; row < r1; ++row) {
        const int64_t b = row / M;
        const acc_t* go = gp + row * C;
        for (int64_t k = 0; k < K; ++k) {
          const int64_t s = row * K + k;
          const int64_t j = ip[s];
          if (per_channel) {
            acc_t* o = gwp + s * C;
            if (j < 0) {
              std::fill(o, o + C, acc_t(0));
            } else {
              const acc_t* fr = fp + (b * N + j) * C;
              for (int64_t c = 0; c < C; ++c) o[c] = go[c] * fr[c];
            }
          } else {
            acc_t dot = 0;
            if (j >= 0) {
              const acc_t* fr = fp + (b * N + j) * C;
              for (int64_t c = 0; c < C; ++c) dot += go[c] * fr[c];
            }
            gwp[s] = dot;
          }
        }
      }
    });
    // grad_features: scatter of w * grad_out; each (batch, slab) task owns its block of gf. The K
    // slots of output row m are source rows m*K .. m*K+K-1, all reading grad_out row m.
    if (B > 0 && N > 0 && C > 0 && M * K > 0) {
      const int64_t slab = scatter_slab(B, C);
      const int64_t slabs = (C + slab - 1) / slab;
      parallel_for(0, B * slabs, 1, [&](int64_t t0, int64_t t1) {
        for (int64_t t = t0; t < t1; ++t) {
          const int64_t b = t / slabs, c0 = (t % slabs) * slab, c1 = std::min(C, c0 + slab);
          for (int64_t m = 0; m < M; ++m) {
            const int64_t row = b * M + m;
            const acc_t* go = gp + row * C;
            for (int64_t k = 0; k < K; ++k) {
              const int64_t s = row * K + k;
              const int64_t j = ip[s];
              if (j < 0) continue;
              acc_t* d = gfp + (b * N + j) * C;
              if (per_channel) {
                const acc_t* wr = wp + s * C;
                for (int64_t c = c0; c < c1; ++c) d[c] += wr[c] * go[c];
              } else {
                const acc_t wv = wp[s];
                for (int64_t c = c0; c < c1; ++c) d[c] += wv * go[c];
              }
            }
          }
        }
      });
    }
    grad_f = to_dtype(gf, features_in.scalar_type());
    grad_w = to_dtype(gw, weights_in.scalar_type());
  });
  return {grad_f, grad_w};
}

}  // namespace

STABLE_TORCH_LIBRARY_IMPL(fourdrvo, CPU, m) {
  m.impl("gather", TORCH_BOX(&gather_cpu));
  m.impl("_gather_backward", TORCH_BOX(&gather_backward_cpu));
  m.impl("weighted_gather_sum", TORCH_BOX(&weighted_gather_sum_cpu));
  m.impl("_weighted_gather_sum_backward", TORCH_BOX(&weighted_gather_sum_backward_cpu));
}

}  // namespace fourdrvo
