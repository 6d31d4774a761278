// knn and its backward on the CPU.
//
// Forward: one query at a time, parallel over (batch, query) with at::parallel_for; each thread
// keeps one sorted (distance, index) buffer of size k, reused for all its queries, fed in ascending
// reference index through common/topk.h, so ties go to the smaller index exactly as on CUDA.
// Backward: d(dist2)/dq = 2 (q - r), d(dist2)/dr = -2 (q - r); parallel over the batch so each
// thread owns its clouds' gradient rows: a fixed summation order, deterministic by construction.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include <limits>
#include <tuple>
#include <type_traits>
#include <vector>

#include "common/distance.h"
#include "common/knn_checks.h"
#include "common/topk.h"

namespace fourdrvo {
namespace {

template <typename acc_t>
acc_t point_dist(const acc_t* q, const acc_t* r, int64_t D) {
  return D == 3 ? sqdist<3>(q, r) : sqdist_dyn(q, 1, r, 1, int(D));
}

std::tuple<at::Tensor, at::Tensor> knn_cpu(const at::Tensor& query_in, const at::Tensor& ref_in, int64_t k,
                                           const c10::optional<at::Tensor>& qlen,
                                           const c10::optional<at::Tensor>& rlen) {
  check_knn_args(query_in, ref_in, k, qlen, rlen);
  const int64_t B = query_in.size(0), M = query_in.size(1), N = ref_in.size(1), D = query_in.size(2);
  at::Tensor dist = empty_k_output({B, M, k}, query_in.options(), k);
  at::Tensor idx = empty_k_output({B, M, k}, query_in.options().dtype(at::kLong), k);
  at::Tensor ql = qlen.has_value() ? qlen->contiguous() : at::Tensor();
  at::Tensor rl = rlen.has_value() ? rlen->contiguous() : at::Tensor();
  const int64_t* qlp = ql.defined() ? ql.data_ptr<int64_t>() : nullptr;
  const int64_t* rlp = rl.defined() ? rl.data_ptr<int64_t>() : nullptr;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, query_in.scalar_type(), "knn_cpu", [&] {
    using acc_t = std::conditional_t<std::is_same<scalar_t, double>::value, double, float>;
    // One conversion pass to the accumulation dtype (also makes non-contiguous inputs contiguous).
    const at::Tensor q = query_in.to(c10::CppTypeToScalarType<acc_t>::value).contiguous();
    const at::Tensor r = ref_in.to(c10::CppTypeToScalarType<acc_t>::value).contiguous();
    const acc_t* qp = q.data_ptr<acc_t>();
    const acc_t* rp = r.data_ptr<acc_t>();
    scalar_t* dp = dist.data_ptr<scalar_t>();
    int64_t* ip = idx.data_ptr<int64_t>();
    const acc_t inf = std::numeric_limits<acc_t>::infinity();
    const int64_t grain = std::max<int64_t>(1, 4096 / std::max<int64_t>(1, N));
    auto run = [&](auto kt_tag) {
      constexpr int KT = decltype(kt_tag)::value;
      at::parallel_for(0, B * M, grain, [&](int64_t i0, int64_t i1) {
        // KT > 0: fixed-size sorted buffer (the same insertion as the CUDA register path);
        // KT == 0: any k, buffers sized at run time once per chunk.
        std::vector<acc_t> bdv(KT > 0 ? 0 : k);
        std::vector<int64_t> biv(KT > 0 ? 0 : k);
        for (int64_t bm = i0; bm < i1; ++bm) {
          const int64_t b = bm / M, m = bm % M;
          const int64_t nq = qlp ? qlp[b] : M;
          const int64_t nr = rlp ? rlp[b] : N;
          acc_t bdf[KT > 0 ? KT : 1];
          int64_t bif[KT > 0 ? KT : 1];
          acc_t* bd = KT > 0 ? bdf : bdv.data();
          int64_t* bi = KT > 0 ? bif : biv.data();
          const int64_t kb = KT > 0 ? KT : k;
          for (int64_t s = 0; s < kb; ++s) {
            bd[s] = inf;
            bi[s] = -1;
          }
          const acc_t* qq = qp + (b * M + m) * D;
          bool qfin = m < nq;
          for (int64_t j = 0; j < D && qfin; ++j) qfin = is_finite_val(qq[j]);
          if (qfin) {
            const acc_t* rb = rp + b * N * D;
            // A non-finite reference point gives a non-finite distance, which topk rejects.
            for (int64_t n = 0; n < nr; ++n) {
              const acc_t d = point_dist(qq, rb + n * D, D);
              if constexpr (KT > 0) {
                topk_insert<KT>(bdf, bif, d, n);
              } else {
                topk_insert_dyn(bd, bi, k, d, n);
              }
            }
          }
          scalar_t* dout = dp + bm * k;
          int64_t* iout = ip + bm * k;
          for (int64_t s = 0; s < k; ++s) {
            iout[s] = bi[s];
            dout[s] = static_cast<scalar_t>(bi[s] >= 0 ? bd[s] : inf);
          }
        }
      });
    };
    switch (k) {
      case 1: run(std::integral_constant<int, 1>{}); break;
      case 2: run(std::integral_constant<int, 2>{}); break;
      case 3: run(std::integral_constant<int, 3>{}); break;
      case 4: run(std::integral_constant<int, 4>{}); break;
      case 8: run(std::integral_constant<int, 8>{}); break;
      case 16: run(std::integral_constant<int, 16>{}); break;
      case 32: run(std::integral_constant<int, 32>{}); break;
      default: run(std::integral_constant<int, 0>{}); break;
    }
  });
  return {dist, idx};
}

std::tuple<at::Tensor, at::Tensor> knn_backward_cpu(const at::Tensor& grad_in, const at::Tensor& query_in,
                                                    const at::Tensor& ref_in, const at::Tensor& idx_in,
                                                    bool /*deterministic: always*/) {
  check_knn_backward_args(grad_in, query_in, ref_in, idx_in);
  const int64_t B = query_in.size(0), M = query_in.size(1), N = ref_in.size(1), D = query_in.size(2);
  const int64_t k = idx_in.size(2);
  at::Tensor grad_q, grad_r;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, query_in.scalar_type(), "knn_backward_cpu", [&] {
    using acc_t = std::conditional_t<std::is_same<scalar_t, double>::value, double, float>;
    const auto acc_type = c10::CppTypeToScalarType<acc_t>::value;
    const at::Tensor q = query_in.to(acc_type).contiguous();
    const at::Tensor r = ref_in.to(acc_type).contiguous();
    const at::Tensor g = grad_in.to(acc_type).contiguous();
    const at::Tensor idx = idx_in.contiguous();
    at::Tensor gq = at::zeros({B, M, D}, q.options());
    at::Tensor gr = at::zeros({B, N, D}, q.options());
    const acc_t* qp = q.data_ptr<acc_t>();
    const acc_t* rp = r.data_ptr<acc_t>();
    const acc_t* gp = g.data_ptr<acc_t>();
    const int64_t* ip = idx.data_ptr<int64_t>();
    acc_t* gqp = gq.data_ptr<acc_t>();
    acc_t* grp = gr.data_ptr<acc_t>();
    at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
      for (int64_t b = b0; b < b1; ++b) {
        for (int64_t m = 0; m < M; ++m) {
          const int64_t row = b * M + m;
          for (int64_t s = 0; s < k; ++s) {
            const int64_t n = ip[row * k + s];
            if (n < 0 || n >= N) continue;  // padding (or a stale index): no gradient
            const acc_t c = acc_t(2) * gp[row * k + s];
            if (c == acc_t(0)) continue;  // also skips inf*0 when the slot's distance grad is 0
            for (int64_t j = 0; j < D; ++j) {
              const acc_t diff = qp[row * D + j] - rp[(b * N + n) * D + j];
              gqp[row * D + j] += c * diff;
              grp[(b * N + n) * D + j] -= c * diff;
            }
          }
        }
      }
    });
    grad_q = gq.to(query_in.scalar_type());
    grad_r = gr.to(ref_in.scalar_type());
  });
  return {grad_q, grad_r};
}

}  // namespace

TORCH_LIBRARY_IMPL(fourdrvo, CPU, m) {
  m.impl("knn", &knn_cpu);
  m.impl("_knn_backward", &knn_backward_cpu);
}

}  // namespace fourdrvo
