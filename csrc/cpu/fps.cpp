// furthest_point_sample on the CPU.
//
// Clouds are independent, so the batch is split across threads (at::parallel_for). Each cloud is
// first converted to the accumulation dtype in one contiguous buffer and keeps one running
// min-distance array; nothing is allocated inside the k iterations. The arithmetic (distance order,
// NaN handling, first-maximum tie rule) is the one of common/distance.h and the CUDA kernel, so the
// indices agree bit for bit with cuda/fps.cu and fourdrvo_ops.reference.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <limits>
#include <vector>

#include "common/distance.h"
#include "common/fps_checks.h"

namespace fourdrvo {
namespace {

template <typename scalar_t, typename acc_t>
void fps_cloud(const scalar_t* pts, int64_t n, int64_t D, int64_t k, int64_t start, int64_t* out,
               std::vector<acc_t>& buf, std::vector<acc_t>& mind) {
  buf.resize(n * D);
  mind.resize(n);
  for (int64_t i = 0; i < n * D; ++i) buf[i] = static_cast<acc_t>(pts[i]);
  const acc_t inf = std::numeric_limits<acc_t>::infinity();
  for (int64_t i = 0; i < n; ++i) {
    bool fin = true;
    for (int64_t j = 0; j < D; ++j) fin = fin && is_finite_val(buf[i * D + j]);
    mind[i] = fin ? inf : acc_t(-1);  // -1 marks a non-finite point: never the farthest
  }
  const int64_t kk = std::min(k, n);
  int64_t cur = start;
  for (int64_t it = 0; it < kk; ++it) {
    out[it] = cur;
    if (it + 1 == kk) break;
    const acc_t* sel = &buf[cur * D];
    int64_t best = 0;
    acc_t best_d = -std::numeric_limits<acc_t>::infinity();
    for (int64_t i = 0; i < n; ++i) {
      acc_t m = mind[i];
      if (m >= acc_t(0)) {
        acc_t d = D == 3 ? sqdist<3>(&buf[i * D], sel) : sqdist_dyn(&buf[i * D], 1, sel, 1, int(D));
        if (d != d) d = inf;  // NaN (distance to a non-finite start point) carries no information
        m = d < m ? d : m;
        mind[i] = m;
      }
      if (m > best_d) {  // strict: the first maximum wins ties
        best_d = m;
        best = i;
      }
    }
    cur = best;
  }
  for (int64_t it = kk; it < k; ++it) out[it] = -1;
}

at::Tensor fps_cpu(const at::Tensor& points_in, int64_t k, const c10::optional<at::Tensor>& lengths,
                   const c10::optional<at::Tensor>& start_idx) {
  check_fps_args(points_in, k, lengths, start_idx);
  const at::Tensor points = points_in.contiguous();
  const int64_t B = points.size(0), N = points.size(1), D = points.size(2);
  at::Tensor out = empty_k_output({B, k}, points.options().dtype(at::kLong), k);
  at::Tensor len_c = lengths.has_value() ? lengths->contiguous() : at::Tensor();
  at::Tensor start_c = start_idx.has_value() ? start_idx->contiguous() : at::Tensor();
  const int64_t* lp = len_c.defined() ? len_c.data_ptr<int64_t>() : nullptr;
  const int64_t* sp = start_c.defined() ? start_c.data_ptr<int64_t>() : nullptr;
  for (int64_t b = 0; sp && b < B; ++b) {
    const int64_t n = lp ? lp[b] : N;
    TORCH_CHECK_VALUE(n == 0 || (sp[b] >= 0 && sp[b] < n), "start_idx: entry ", b, " is ", sp[b],
                      ", outside the valid points [0, ", n, ")");
  }
  int64_t* op = out.data_ptr<int64_t>();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, points.scalar_type(), "furthest_point_sample_cpu", [&] {
    using acc_t = std::conditional_t<std::is_same<scalar_t, double>::value, double, float>;
    const scalar_t* pp = points.data_ptr<scalar_t>();
    at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
      std::vector<acc_t> buf, mind;  // per thread, reused across the clouds of this chunk
      for (int64_t b = b0; b < b1; ++b) {
        const int64_t n = lp ? lp[b] : N;
        int64_t* ob = op + b * k;
        if (n == 0) {
          for (int64_t j = 0; j < k; ++j) ob[j] = -1;
          continue;
        }
        fps_cloud<scalar_t, acc_t>(pp + b * N * D, n, D, k, sp ? sp[b] : 0, ob, buf, mind);
      }
    });
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(fourdrvo, CPU, m) {
  m.impl("furthest_point_sample", &fps_cpu);
}

}  // namespace fourdrvo
