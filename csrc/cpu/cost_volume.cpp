// cost_volume_preact, softmax_aggregate and their backward passes on the CPU.
//
// cost_volume_preact: parallel over points (b, i); every neighbour row is formed straight into the
// output: (feat1[i] + feat2[j]) + geo(p_i, q_j) @ geo_weight^T + bias, with geo_weight transposed
// once to [10, C] so each of the 10 terms is a contiguous, vectorisable pass over the channels.
// Its backward is parallel over the batch: every gradient row of a cloud (feat1, feat2, xyz1, xyz2)
// and the cloud's partial sums of grad_geo_weight / grad_bias belong to one thread, and the
// partials are added over the batch in index order, so the result is deterministic by construction.
//
// softmax_aggregate: parallel over (b, n); per channel a max pass and an exp/sum pass over the K
// neighbours (padded neighbours skipped), all in the accumulation dtype; the backward recomputes
// the softmax the same way and needs no scatter (everything is per (b, n, c)). In float the
// channel loops vectorise (a polynomial exp_f32 instead of libm's scalar expf; AVX-512 / AVX2
// clones picked at load time).
// This file is compiled without -ftrapping-math (the pragma must precede the includes to take
// effect): under it GCC does not if-convert the clamps / selects of the softmax's exp and leaves
// those loops scalar. Only the guarantee about FP exception flags goes; results are the same IEEE
// operations in the same order (no reassociation; -ffp-contract=off still holds).
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("no-trapping-math")
#endif

#include <bit>
#include <cstring>
#include <cmath>
#include <cstdint>
#include <limits>
#include <tuple>
#include <type_traits>
#include <vector>

#include "common/cost_volume_checks.h"
#include "common/cost_volume_kernels.h"
#include "common/vec.h"


namespace fourdrvo {
namespace {

[[noreturn]] void bad_index(int64_t j, int64_t M) {
  FDR_CHECK_INDEX(false, "idx: values must lie in [-1, ", M, ") (M = feat2.shape[1]; -1 marks padding), got ", j);
}

}  // namespace

// The device entries of cost_volume_preact (common/cost_volume_kernels.h): cost_volume_first_layer calls them too.
Tensor cost_volume_preact_cpu(const Tensor& feat1_in, const Tensor& feat2_in, const Tensor& xyz1_in,
                                  const Tensor& xyz2_in, const Tensor& idx_in, const Tensor& w_in,
                                  const Tensor& bias_in) {
  check_cost_volume_args(feat1_in, feat2_in, xyz1_in, xyz2_in, idx_in, w_in, &bias_in);
  const int64_t B = feat1_in.size(0), N = feat1_in.size(1), C = feat1_in.size(2), M = feat2_in.size(1);
  const int64_t K = idx_in.size(2);
  Tensor out = empty({B, N, K, C}, options(feat1_in));
  if (out.numel() == 0) return out;
  FDR_DISPATCH_FLOATING(feat1_in.scalar_type(), "cost_volume_preact_cpu", [&] {
    using acc_t = acc_type_t<scalar_t>;
    const auto at_acc = scalar_type_v<acc_t>;
    // One conversion pass each (also makes strided inputs contiguous); these are per-point
    // tensors, small next to the [B, N, K, C] output.
    const Tensor f1 = to_contiguous(feat1_in, at_acc), f2 = to_contiguous(feat2_in, at_acc);
    const Tensor x1 = to_contiguous(xyz1_in, at_acc), x2 = to_contiguous(xyz2_in, at_acc);
    const Tensor wt = contig(torch::stable::transpose(to_dtype(w_in, at_acc), 0, 1));  // [10, C]
    const Tensor bs = to_contiguous(bias_in, at_acc);
    const Tensor idx = contig(idx_in);
    const acc_t *f1p = f1.const_data_ptr<acc_t>(), *f2p = f2.const_data_ptr<acc_t>(), *x1p = x1.const_data_ptr<acc_t>(),
                *x2p = x2.const_data_ptr<acc_t>(), *wp = wt.const_data_ptr<acc_t>(),
                    *bp = bs.const_data_ptr<acc_t>();
    const int64_t* ip = idx.const_data_ptr<int64_t>();
    scalar_t* op = out.mutable_data_ptr<scalar_t>();
    const int64_t grain = std::max<int64_t>(1, 16384 / std::max<int64_t>(1, K * C));
    parallel_for(0, B * N, grain, [&](int64_t p0, int64_t p1) {
      std::vector<acc_t> tmp(C);
      for (int64_t bn = p0; bn < p1; ++bn) {
        const int64_t b = bn / N;
        const acc_t* p = x1p + bn * 3;
        const acc_t* f1r = f1p + bn * C;
        for (int64_t k = 0; k < K; ++k) {
          const int64_t r = bn * K + k;
          const int64_t j = ip[r];
          scalar_t* orow = op + r * C;
          if (j < 0 || j >= M) {
            if (j != -1) bad_index(j, M);
            for (int64_t c = 0; c < C; ++c) orow[c] = scalar_t(0);
            continue;
          }
          const GeoCode<acc_t> g = geo_code(p, x2p + (b * M + j) * 3);
          const acc_t* f2r = f2p + (b * M + j) * C;
          for (int64_t c = 0; c < C; ++c) tmp[c] = g.g[0] * wp[c];
          for (int m = 1; m < 10; ++m) {
            const acc_t gm = g.g[m];
            const acc_t* wm = wp + m * C;
            for (int64_t c = 0; c < C; ++c) tmp[c] += gm * wm[c];
          }
          for (int64_t c = 0; c < C; ++c) orow[c] = static_cast<scalar_t>(((f1r[c] + f2r[c]) + tmp[c]) + bp[c]);
        }
      }
    });
  });
  return out;
}

CostVolumeGrads cost_volume_preact_backward_cpu(
    const Tensor& grad_in, const Tensor& feat1_in, const Tensor& feat2_in, const Tensor& xyz1_in,
    const Tensor& xyz2_in, const Tensor& idx_in, const Tensor& w_in, bool /*deterministic: always*/) {
  check_cost_volume_backward_args(grad_in, feat1_in, feat2_in, xyz1_in, xyz2_in, idx_in, w_in);
  const int64_t B = feat1_in.size(0), N = feat1_in.size(1), C = feat1_in.size(2), M = feat2_in.size(1);
  const int64_t K = idx_in.size(2);
  CostVolumeGrads out;
  FDR_DISPATCH_FLOATING(feat1_in.scalar_type(), "cost_volume_backward_cpu", [&] {
    using acc_t = acc_type_t<scalar_t>;
    const auto at_acc = scalar_type_v<acc_t>;
    const auto opts = options(feat1_in).dtype(at_acc);
    const Tensor g = to_contiguous(grad_in, at_acc);
    const Tensor x1 = to_contiguous(xyz1_in, at_acc), x2 = to_contiguous(xyz2_in, at_acc);
    // [C, 7]: the geo weight folded to the 7 combinations the chain rule needs (geo_weight_fold)
    const Tensor w10 = to_contiguous(w_in, at_acc);
    Tensor wr = empty({C, 7}, opts);
    for (int64_t c = 0; c < C; ++c) geo_weight_fold(w10.mutable_data_ptr<acc_t>() + c * 10,
        wr.mutable_data_ptr<acc_t>() + c * 7);
    const Tensor idx = contig(idx_in);
    Tensor gf1 = zeros({B, N, C}, opts), gf2 = zeros({B, M, C}, opts);
    Tensor gx1 = zeros({B, N, 3}, opts), gx2 = zeros({B, M, 3}, opts);
    Tensor part = zeros({B, 11, C}, opts);  // per cloud: rows 0..9 grad_geo_weight^T, row 10 grad_bias
    const acc_t *gp = g.const_data_ptr<acc_t>(), *x1p = x1.const_data_ptr<acc_t>(), *x2p = x2.const_data_ptr<acc_t>(),
                *wrp = wr.const_data_ptr<acc_t>();
    const int64_t* ip = idx.const_data_ptr<int64_t>();
    acc_t *gf1p = gf1.mutable_data_ptr<acc_t>(), *gf2p = gf2.mutable_data_ptr<acc_t>(),
        *gx1p = gx1.mutable_data_ptr<acc_t>(),
          *gx2p = gx2.mutable_data_ptr<acc_t>(), *pp = part.mutable_data_ptr<acc_t>();
    parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
      for (int64_t b = b0; b < b1; ++b) {
        acc_t* pw = pp + b * 11 * C;
        acc_t* pb = pw + 10 * C;
        for (int64_t i = 0; i < N; ++i) {
          const int64_t bn = b * N + i;
          const acc_t* p = x1p + bn * 3;
          acc_t* gf1r = gf1p + bn * C;
          for (int64_t k = 0; k < K; ++k) {
            const int64_t r = bn * K + k;
            const int64_t j = ip[r];
            if (j < 0 || j >= M) {
              if (j != -1) bad_index(j, M);
              continue;  // padding: no gradient
            }
            const int64_t bj = b * M + j;
            const GeoCode<acc_t> gc = geo_code(p, x2p + bj * 3);
            const acc_t* gr = gp + r * C;
            acc_t* gf2r = gf2p + bj * C;
            for (int64_t c = 0; c < C; ++c) {
              gf1r[c] += gr[c];
              gf2r[c] += gr[c];
              pb[c] += gr[c];
            }
            for (int m = 0; m < 10; ++m) {
              const acc_t gm = gc.g[m];
              acc_t* pwm = pw + m * C;
              for (int64_t c = 0; c < C; ++c) pwm[c] += gm * gr[c];
            }
            // d(loss)/d(geo), folded: grad_row . folded weight, seven independent accumulators.
            acc_t g7[7] = {};
            for (int64_t c = 0; c < C; ++c) {
              const acc_t gv = gr[c];
              const acc_t* wc = wrp + c * 7;
              for (int m = 0; m < 7; ++m) g7[m] += gv * wc[m];
            }
            acc_t dp[3], dq[3];
            geo_code_backward_folded(g7, gc, dp, dq);
            for (int d = 0; d < 3; ++d) {
              gx1p[bn * 3 + d] += dp[d];
              gx2p[bj * 3 + d] += dq[d];
            }
          }
        }
      }
    });
    // Fixed-order sum of the per-cloud partials.
    Tensor gw = empty({C, 10}, opts), gb = empty({C}, opts);
    acc_t *gwp = gw.mutable_data_ptr<acc_t>(), *gbp = gb.mutable_data_ptr<acc_t>();
    for (int64_t c = 0; c < C; ++c) {
      for (int m = 0; m < 11; ++m) {
        acc_t s = acc_t(0);
        for (int64_t b = 0; b < B; ++b) s += pp[(b * 11 + m) * C + c];
        if (m < 10) {
          gwp[c * 10 + m] = s;
        } else {
          gbp[c] = s;
        }
      }
    }
    const auto st = feat1_in.scalar_type();
    out = cost_volume_grads_as(st, gf1, gf2, gx1, gx2, gw, gb);
  });
  return out;
}

namespace {


// float exp for the softmax loops, written so that GCC vectorises the channel loops it sits in
// (std::exp is a scalar libm call per element). Cephes expf: x = n ln2 + r, |r| <= ln2 / 2, a
// degree-6 polynomial for e^r (about 1 ulp), 2^n built in the exponent bits. n comes from the
// 1.5 * 2^23 rounding trick (no float -> int conversion). Valid for x <= 88; x < -87.3 (results
// below FLT_MIN, and -inf) gives 0. The softmax only evaluates it at x - max <= 0.
inline float exp_f32(float x) {
  const float hi = 88.0f, lo = -87.3f;
  float xc = x > hi ? hi : x;
  xc = xc < lo ? lo : xc;
  const float t = xc * 1.44269504088896341f + 12582912.0f;  // round(x / ln2) in the low mantissa bits
  const float fn = t - 12582912.0f;
  const int32_t n = std::bit_cast<int32_t>(t) - 0x4B400000;  // the integer, -126 <= n <= 127
  const float r = (xc - fn * 0.693359375f) - fn * -2.12194440e-4f;
  float y = 1.9875691500e-4f;
  y = y * r + 1.3981999507e-3f;
  y = y * r + 8.3334519073e-3f;
  y = y * r + 4.1665795894e-2f;
  y = y * r + 1.6666665459e-1f;
  y = y * r + 5.0000001201e-1f;
  y = (y * (r * r) + r) + 1.0f;
  const float e = y * std::bit_cast<float>((n + 127) << 23);
  return x < lo ? 0.0f : e;
}

// Per (b, n): max over the valid neighbours of each channel, then exp-sum and the weighted sum.
// A channel whose neighbours are all padded (or all -inf) gets l = 0 and output 0.
// `keep` (optional, [K, C]) receives the exps so the backward need not recompute them.
// float: blocks of 16 channels in registers over the K neighbours, branch-free; compiled for
// AVX-512, AVX2 and baseline x86-64 and picked at load time (target_clones), since the extension
// is built without -m flags.
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__)
#define FDR_SOFTMAX_CLONES __attribute__((target_clones("avx512f", "avx2", "default")))
#else
#define FDR_SOFTMAX_CLONES
#endif

#if defined(__GNUC__) && !defined(__clang__)
// 16 channels as one GCC vector (one zmm under AVX-512, two ymm under AVX2, four xmm baseline): the
// channel block's max / sum / weighted sum stay in registers over the K neighbours.
// (-Wpsabi: GCC notes that a 64-byte vector passed by value has an ISA-dependent ABI; these are
// only ever inlined, see below.)
#pragma GCC diagnostic ignored "-Wpsabi"
typedef float v16f __attribute__((vector_size(64)));
typedef int32_t v16i __attribute__((vector_size(64)));

__attribute__((always_inline)) inline v16f load16(const float* p) {
  v16f x;
  std::memcpy(&x, p, sizeof x);
  return x;
}
__attribute__((always_inline)) inline void store16(float* p, v16f x) { std::memcpy(p, &x, sizeof x); }
__attribute__((always_inline)) inline v16f splat16(float f) { return v16f{} + f; }

// exp_f32 on 16 lanes, the same operations. These helpers take and return vectors by value: they
// must be inlined into the target_clones callers (an out-of-line call would cross ISAs' vector
// ABIs), hence always_inline.
__attribute__((always_inline)) inline v16f exp16(v16f x) {
  const v16f hi = splat16(88.0f), lo = splat16(-87.3f), zero = splat16(0.0f);
  v16f xc = x > hi ? hi : x;
  xc = xc < lo ? lo : xc;
  const v16f t = xc * 1.44269504088896341f + 12582912.0f;
  const v16f fn = t - 12582912.0f;
  const v16i n = (v16i)t - 0x4B400000;
  const v16f r = (xc - fn * 0.693359375f) - fn * -2.12194440e-4f;
  v16f y = splat16(1.9875691500e-4f);
  y = y * r + 1.3981999507e-3f;
  y = y * r + 8.3334519073e-3f;
  y = y * r + 4.1665795894e-2f;
  y = y * r + 1.6666665459e-1f;
  y = y * r + 5.0000001201e-1f;
  y = (y * (r * r) + r) + 1.0f;
  const v16f e = y * (v16f)((n + 127) << 23);
  return x < lo ? zero : e;
}

// One 16-channel block [c0, c0 + 16) of one (b, n): max over the valid neighbours (0 when there
// are none, so every exp is 0), exp-sum sl and weighted sum sa; the exps go to `keep` if given.
// Shared by the forward and the fused backward.
__attribute__((always_inline)) inline void stats_block16(const float* __restrict s, const float* __restrict v,
                                                         const int64_t* ip, int64_t K, int64_t C, int64_t c0,
                                                         float* __restrict keep, v16f& m, v16f& sl, v16f& sa) {
  const v16f vninf = splat16(-std::numeric_limits<float>::infinity()), vzero = splat16(0.0f);
  m = vninf;
  for (int64_t k = 0; k < K; ++k) {
    if (ip && ip[k] < 0) continue;
    const v16f x = load16(s + k * C + c0);
    m = x > m ? x : m;
  }
  m = m == vninf ? vzero : m;
  sl = vzero;
  sa = vzero;
  for (int64_t k = 0; k < K; ++k) {
    if (ip && ip[k] < 0) continue;
    const v16f e = exp16(load16(s + k * C + c0) - m);
    if (keep) store16(keep + k * C + c0, e);
    sl += e;
    sa += e * load16(v + k * C + c0);
  }
}
#define FDR_SOFTMAX_V16 1
#endif

// The same for the single channel c (the channels past the last 16-block).
inline void stats_channel(const float* __restrict s, const float* __restrict v, const int64_t* ip, int64_t K,
                          int64_t C, int64_t c, float* __restrict keep, float& m, float& sl, float& sa) {
  const float ninf = -std::numeric_limits<float>::infinity();
  m = ninf;
  for (int64_t k = 0; k < K; ++k) {
    if (ip && ip[k] < 0) continue;
    m = s[k * C + c] > m ? s[k * C + c] : m;
  }
  m = m == ninf ? 0.0f : m;
  sl = 0.0f;
  sa = 0.0f;
  for (int64_t k = 0; k < K; ++k) {
    if (ip && ip[k] < 0) continue;
    const float e = exp_f32(s[k * C + c] - m);
    if (keep) keep[k * C + c] = e;
    sl += e;
    sa += e * v[k * C + c];
  }
}

FDR_SOFTMAX_CLONES
void softmax_stats_f32(const float* __restrict s, const float* __restrict v, const int64_t* ip, int64_t K, int64_t C,
                       float* __restrict mx, float* __restrict l, float* __restrict acc, float* __restrict keep) {
  int64_t c0 = 0;
#if defined(FDR_SOFTMAX_V16)
  for (; c0 + 16 <= C; c0 += 16) {
    v16f m, sl, sa;
    stats_block16(s, v, ip, K, C, c0, keep, m, sl, sa);
    store16(mx + c0, m);
    store16(l + c0, sl);
    store16(acc + c0, sa);
  }
#endif
  // the remaining channels (all of them without GCC vectors), one at a time
  for (int64_t c = c0; c < C; ++c) stats_channel(s, v, ip, K, C, c, keep, mx[c], l[c], acc[c]);
}

// The whole backward of one (b, n) in float, block by block: the block's stats (its exps kept in
// ex, [K, C] scratch), then gv = w g and gs = w g (v - out), w = e / l, while the block is in L1.
// gs / gv are [K, C] rows; padded neighbours get zeros.
FDR_SOFTMAX_CLONES
void softmax_backward_f32(const float* __restrict s, const float* __restrict v, const int64_t* ip,
                          const float* __restrict go, int64_t K, int64_t C, float* __restrict ex,
                          float* __restrict gs, float* __restrict gv) {
  int64_t c0 = 0;
#if defined(FDR_SOFTMAX_V16)
  for (; c0 + 16 <= C; c0 += 16) {
    const v16f vzero = splat16(0.0f), vone = splat16(1.0f);
    v16f m, sl, sa;
    stats_block16(s, v, ip, K, C, c0, ex, m, sl, sa);
    const v16f inv = sl > vzero ? vone / sl : vzero;
    const v16f out = sa * inv;
    const v16f g = load16(go + c0);
    for (int64_t k = 0; k < K; ++k) {
      if (ip && ip[k] < 0) {
        store16(gs + k * C + c0, vzero);
        store16(gv + k * C + c0, vzero);
        continue;
      }
      const v16f wg = (load16(ex + k * C + c0) * inv) * g;
      store16(gv + k * C + c0, wg);
      store16(gs + k * C + c0, wg * (load16(v + k * C + c0) - out));
    }
  }
#endif
  for (int64_t c = c0; c < C; ++c) {
    float m, sl, sa;
    stats_channel(s, v, ip, K, C, c, ex, m, sl, sa);
    const float inv = sl > 0.0f ? 1.0f / sl : 0.0f;
    const float out = sa * inv;
    for (int64_t k = 0; k < K; ++k) {
      if (ip && ip[k] < 0) {
        gs[k * C + c] = gv[k * C + c] = 0.0f;
        continue;
      }
      const float wg = (ex[k * C + c] * inv) * go[c];
      gv[k * C + c] = wg;
      gs[k * C + c] = wg * (v[k * C + c] - out);
    }
  }
}

// Double: the same passes with std::exp.
void softmax_stats_f64(const double* s, const double* v, const int64_t* ip, int64_t K, int64_t C, double* mx,
                       double* l, double* acc, double* keep) {
  const double ninf = -std::numeric_limits<double>::infinity();
  for (int64_t c = 0; c < C; ++c) {
    mx[c] = ninf;
    l[c] = 0.0;
    acc[c] = 0.0;
  }
  for (int64_t k = 0; k < K; ++k) {
    if (ip && ip[k] < 0) continue;
    const double* sk = s + k * C;
    for (int64_t c = 0; c < C; ++c) mx[c] = sk[c] > mx[c] ? sk[c] : mx[c];
  }
  for (int64_t c = 0; c < C; ++c) mx[c] = mx[c] == ninf ? 0.0 : mx[c];
  for (int64_t k = 0; k < K; ++k) {
    if (ip && ip[k] < 0) continue;
    const double* sk = s + k * C;
    const double* vk = v + k * C;
    for (int64_t c = 0; c < C; ++c) {
      const double e = std::exp(sk[c] - mx[c]);
      if (keep) keep[k * C + c] = e;
      l[c] += e;
      acc[c] += e * vk[c];
    }
  }
}

inline void softmax_stats(const float* s, const float* v, const int64_t* ip, int64_t K, int64_t C, float* mx,
                          float* l, float* acc, float* keep = nullptr) {
  softmax_stats_f32(s, v, ip, K, C, mx, l, acc, keep);
}
inline void softmax_stats(const double* s, const double* v, const int64_t* ip, int64_t K, int64_t C, double* mx,
                          double* l, double* acc, double* keep = nullptr) {
  softmax_stats_f64(s, v, ip, K, C, mx, l, acc, keep);
}

// Rows of scalar_t as acc_t: the input itself when they agree, else converted into `tmp`.
template <typename scalar_t, typename acc_t>
const acc_t* as_acc(const scalar_t* p, int64_t n, acc_t* tmp) {
  if constexpr (std::is_same<scalar_t, acc_t>::value) {
    (void)n;
    (void)tmp;
    return p;
  } else {
    for (int64_t i = 0; i < n; ++i) tmp[i] = static_cast<acc_t>(p[i]);
    return tmp;
  }
}

// One neighbour row of the backward (double): gv = w g, gs = w g (v - out), w = e * inv.
template <typename scalar_t, typename acc_t>
void softmax_grads_row(const acc_t* v, const acc_t* ex, const acc_t* inv, const acc_t* out, const acc_t* go,
                       int64_t C, scalar_t* gs, scalar_t* gv) {
  for (int64_t c = 0; c < C; ++c) {
    const acc_t wg = (ex[c] * inv[c]) * go[c];
    gv[c] = static_cast<scalar_t>(wg);
    gs[c] = static_cast<scalar_t>(wg * (v[c] - out[c]));
  }
}

// The float backward of one (b, n) (softmax_backward_f32), writing scalar_t rows: directly for
// float, through the [K, C] float rows tgs / tgv for half / bfloat16. go_acc: C floats of scratch.
// Returns false (and does nothing) for double, which takes the generic path.
template <typename scalar_t, typename acc_t>
bool softmax_backward_row(const acc_t* s, const acc_t* v, const int64_t* ik, const scalar_t* grad_row, int64_t K,
                          int64_t C, acc_t* go_acc, acc_t* ex, acc_t* tgs, acc_t* tgv, scalar_t* gs, scalar_t* gv) {
  if constexpr (!std::is_same<acc_t, float>::value) {
    return false;
  } else {
    const float* go = as_acc(grad_row, C, go_acc);
    if constexpr (std::is_same<scalar_t, float>::value) {
      softmax_backward_f32(s, v, ik, go, K, C, ex, gs, gv);
    } else {
      softmax_backward_f32(s, v, ik, go, K, C, ex, tgs, tgv);
      for (int64_t i = 0; i < K * C; ++i) {
        gs[i] = static_cast<scalar_t>(tgs[i]);
        gv[i] = static_cast<scalar_t>(tgv[i]);
      }
    }
    return true;
  }
}

Tensor softmax_aggregate_cpu(const Tensor& scores_in, const Tensor& values_in,
                                 const std::optional<Tensor>& idx_in) {
  check_softmax_aggregate_args(scores_in, values_in, idx_in);
  const int64_t B = scores_in.size(0), N = scores_in.size(1), K = scores_in.size(2), C = scores_in.size(3);
  Tensor out = empty({B, N, C}, options(scores_in));
  if (out.numel() == 0) return out;
  const Tensor scores = contig(scores_in), values = contig(values_in);
  const Tensor idx = idx_in.has_value() ? contig(*idx_in) : Tensor();
  FDR_DISPATCH_FLOATING(scores.scalar_type(), "softmax_aggregate_cpu", [&] {
    using acc_t = acc_type_t<scalar_t>;
    const scalar_t *sp = scores.const_data_ptr<scalar_t>(), *vp = values.const_data_ptr<scalar_t>();
    const int64_t* ip = idx.defined() ? idx.const_data_ptr<int64_t>() : nullptr;
    scalar_t* op = out.mutable_data_ptr<scalar_t>();
    const int64_t grain = std::max<int64_t>(1, 16384 / std::max<int64_t>(1, K * C));
    constexpr bool convert = !std::is_same<scalar_t, acc_t>::value;
    parallel_for(0, B * N, grain, [&](int64_t r0, int64_t r1) {
      std::vector<acc_t> buf(3 * C + (convert ? 2 * K * C : 0));
      acc_t *mx = buf.data(), *l = mx + C, *acc = l + C, *ts = acc + C, *tv = ts + K * C;
      for (int64_t bn = r0; bn < r1; ++bn) {
        const acc_t* s = as_acc(sp + bn * K * C, K * C, ts);
        const acc_t* v = as_acc(vp + bn * K * C, K * C, tv);
        softmax_stats(s, v, ip ? ip + bn * K : nullptr, K, C, mx, l, acc);
        scalar_t* o = op + bn * C;
        for (int64_t c = 0; c < C; ++c) o[c] = static_cast<scalar_t>(l[c] > acc_t(0) ? acc[c] / l[c] : acc_t(0));
      }
    });
  });
  return out;
}

std::tuple<Tensor, Tensor> softmax_aggregate_backward_cpu(const Tensor& grad_in,
                                                                  const Tensor& scores_in,
                                                                  const Tensor& values_in,
                                                                  const std::optional<Tensor>& idx_in) {
  check_softmax_aggregate_args(scores_in, values_in, idx_in);
  const int64_t B = scores_in.size(0), N = scores_in.size(1), K = scores_in.size(2), C = scores_in.size(3);
  check_float(grad_in, "grad_out");
  check_same_device(scores_in, "scores", grad_in, "grad_out");
  check_same_dtype(scores_in, "scores", grad_in, "grad_out");
  FDR_CHECK_VALUE(grad_in.dim() == 3 && grad_in.size(0) == B && grad_in.size(1) == N && grad_in.size(2) == C,
                    "grad_out: expected shape [", B, ", ", N, ", ", C, "], got ", describe(grad_in));
  Tensor gs = empty(scores_in.sizes(), options(scores_in));
  Tensor gv = empty(values_in.sizes(), options(values_in));
  if (gs.numel() == 0) return {gs, gv};
  const Tensor scores = contig(scores_in), values = contig(values_in), grad = contig(grad_in);
  const Tensor idx = idx_in.has_value() ? contig(*idx_in) : Tensor();
  FDR_DISPATCH_FLOATING(scores.scalar_type(), "softmax_aggregate_bwd_cpu", [&] {
    using acc_t = acc_type_t<scalar_t>;
    const scalar_t *sp = scores.const_data_ptr<scalar_t>(), *vp = values.const_data_ptr<scalar_t>(),
                   *gp = grad.const_data_ptr<scalar_t>();
    const int64_t* ip = idx.defined() ? idx.const_data_ptr<int64_t>() : nullptr;
    scalar_t *gsp = gs.mutable_data_ptr<scalar_t>(), *gvp = gv.mutable_data_ptr<scalar_t>();
    const int64_t grain = std::max<int64_t>(1, 16384 / std::max<int64_t>(1, K * C));
    constexpr bool convert = !std::is_same<scalar_t, acc_t>::value;
    parallel_for(0, B * N, grain, [&](int64_t r0, int64_t r1) {
      std::vector<acc_t> buf((4 + K) * C + (convert ? 4 * K * C : 0));
      acc_t *mx = buf.data(), *l = mx + C, *acc = l + C, *go = acc + C, *ex = go + C;
      acc_t *ts = ex + K * C, *tv = ts + K * C, *tgs = tv + K * C, *tgv = tgs + K * C;
      for (int64_t bn = r0; bn < r1; ++bn) {
        const acc_t* s = as_acc(sp + bn * K * C, K * C, ts);
        const acc_t* v = as_acc(vp + bn * K * C, K * C, tv);
        const int64_t* ik = ip ? ip + bn * K : nullptr;
        if (softmax_backward_row(s, v, ik, gp + bn * C, K, C, go, ex, tgs, tgv, gsp + bn * K * C, gvp + bn * K * C))
          continue;
        softmax_stats(s, v, ik, K, C, mx, l, acc, ex);
        // d out / d v_k = w_k, d out / d s_k = w_k (v_k - out); l[c] becomes 1/l, acc[c] the output.
        for (int64_t c = 0; c < C; ++c) {
          const acc_t inv = l[c] > acc_t(0) ? acc_t(1) / l[c] : acc_t(0);
          acc[c] = acc[c] * inv;
          l[c] = inv;
          go[c] = static_cast<acc_t>(gp[bn * C + c]);
        }
        for (int64_t k = 0; k < K; ++k) {
          scalar_t* gsk = gsp + (bn * K + k) * C;
          scalar_t* gvk = gvp + (bn * K + k) * C;
          if (ik && ik[k] < 0) {
            for (int64_t c = 0; c < C; ++c) gsk[c] = gvk[c] = scalar_t(0);
            continue;
          }
          const acc_t* vk = v + k * C;
          const acc_t* ek = ex + k * C;
          softmax_grads_row(vk, ek, l, acc, go, C, gsk, gvk);
        }
      }
    });
  });
  return {gs, gv};
}

}  // namespace

STABLE_TORCH_LIBRARY_IMPL(fourdrvo, CPU, m) {
  m.impl("cost_volume_preact", TORCH_BOX(&cost_volume_preact_cpu));
  m.impl("_cost_volume_preact_backward", TORCH_BOX(&cost_volume_preact_backward_cpu));
  m.impl("softmax_aggregate", TORCH_BOX(&softmax_aggregate_cpu));
  m.impl("_softmax_aggregate_backward", TORCH_BOX(&softmax_aggregate_backward_cpu));
}

}  // namespace fourdrvo
