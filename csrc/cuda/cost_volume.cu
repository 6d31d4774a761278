// cost_volume_preact, softmax_aggregate and their backward passes on CUDA.
//
// cost_volume_preact forward: a group of tpr threads (tpr = the power of two >= C, at most 256) per
// output row (b, i, k), one thread per channel; a thread keeps its channel's 10 geometric weights and
// bias in registers and walks the rows grid-stride, so the only memory traffic is the output write,
// two coalesced feature reads and broadcast reads of idx / xyz (the B*N*K*(2C+10) concatenation of
// the unfused layer never exists). One launch.
//
// Backward: one warp per point (b, i), looping over its K neighbours; lane l owns channels
// l + 32 t (t < CPT), so grad_feat1 (a sum over k) stays in registers, and the 10 values of
// d(loss)/d(geo) of a row are a warp all-reduce of grad_out . geo_weight. The point's grad_xyz1 is
// private to the warp; grad_feat2 / grad_xyz2 are scatters: atomicAdd (flagged with
// alertNotDeterministic), or under deterministic mode the per-row destinations and xyz
// contributions are written out and reduced by cuda/deterministic_scatter (grad_out itself is the
// per-row feat2 contribution). grad_geo_weight / grad_bias are always deterministic: every lane
// accumulates its channels' partial sums in registers over the points its warp visits (a fixed
// assignment), the warps of a block are combined in warp order in shared memory, and a second
// small kernel adds the per-block partials in block order. More than 256 channels are processed in
// slices of 32*CPT channels; the xyz gradients are linear in d(loss)/d(geo), so later slices add
// into the first slice's xyz buffers (stream order keeps that deterministic).
//
// softmax_aggregate: a thread per (b, n, c), online max-subtracted softmax over the K neighbours in
// the accumulation dtype (one read of scores and values); the backward recomputes the statistics
// and writes both gradients in one more pass. No atomics, one launch each.
#include <ATen/Context.h>
#include <ATen/Dispatch.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include <algorithm>
#include <limits>
#include <tuple>

#include "common/cost_volume_checks.h"
#include "cuda/deterministic_scatter.h"
#include "cuda/utils.cuh"

namespace fourdrvo {
namespace cuda {
namespace {

template <typename T>
using acc_type_t = std::conditional_t<std::is_same<T, double>::value, double, float>;

constexpr int kThreads = 256;
constexpr int kWarps = kThreads / 32;

template <typename acc_t, typename scalar_t>
__device__ __forceinline__ acc_t ld(const scalar_t* p) {
  return static_cast<acc_t>(*p);
}

template <typename scalar_t, typename acc_t>
__global__ void __launch_bounds__(kThreads) cv_forward_kernel(
    const scalar_t* __restrict__ f1, const scalar_t* __restrict__ f2, const scalar_t* __restrict__ x1,
    const scalar_t* __restrict__ x2, const int64_t* __restrict__ idx, const scalar_t* __restrict__ w,
    const scalar_t* __restrict__ bias, scalar_t* __restrict__ out, int64_t rows, int N, int M, int K, int C,
    int tpr) {
  const int tc = threadIdx.x % tpr;
  const int rpb = kThreads / tpr;
  const int64_t r_first = int64_t(blockIdx.x) * rpb + threadIdx.x / tpr;
  const int64_t r_step = int64_t(gridDim.x) * rpb;
  for (int c = tc; c < C; c += tpr) {
    acc_t wr[10];
#pragma unroll
    for (int m = 0; m < 10; ++m) wr[m] = ld<acc_t>(w + c * 10 + m);
    const acc_t bc = ld<acc_t>(bias + c);
    for (int64_t r = r_first; r < rows; r += r_step) {
      const int64_t bn = r / K;
      const int64_t j = idx[r];
      scalar_t* o = out + r * C + c;
      if (j < 0 || j >= M) {  // padding (an out-of-range index is treated as padding: no host check on CUDA)
        *o = scalar_t(0);
        continue;
      }
      const int64_t bj = (bn / N) * M + j;
      acc_t p[3], q[3];
#pragma unroll
      for (int d = 0; d < 3; ++d) {
        p[d] = ld<acc_t>(x1 + bn * 3 + d);
        q[d] = ld<acc_t>(x2 + bj * 3 + d);
      }
      const GeoCode<acc_t> g = geo_code(p, q);
      acc_t gw = g.g[0] * wr[0];
#pragma unroll
      for (int m = 1; m < 10; ++m) gw += g.g[m] * wr[m];
      const acc_t v = ld<acc_t>(f1 + bn * C + c) + ld<acc_t>(f2 + bj * C + c);
      *o = static_cast<scalar_t>((v + gw) + bc);
    }
  }
}

template <typename T>
__device__ __forceinline__ T warp_allreduce(T v) {
#pragma unroll
  for (int off = 16; off > 0; off >>= 1) v += __shfl_xor_sync(0xffffffffu, v, off);
  return v;
}

// One slice of channels [c0, c0 + cn), cn <= 32 * CPT. `accumulate`: a later slice, which adds its
// xyz contributions to the buffers the first slice wrote.
template <typename scalar_t, typename acc_t, int CPT>
__global__ void __launch_bounds__(kThreads) cv_backward_kernel(
    const scalar_t* __restrict__ grad, const scalar_t* __restrict__ x1, const scalar_t* __restrict__ x2,
    const int64_t* __restrict__ idx, const scalar_t* __restrict__ w, acc_t* __restrict__ gf1,
    acc_t* __restrict__ gf2_atomic, acc_t* __restrict__ gx1, acc_t* __restrict__ gx2_atomic,
    acc_t* __restrict__ gx2_contrib, int64_t* __restrict__ dest, acc_t* __restrict__ partial, int64_t BN, int N,
    int M, int K, int ld_c, int c0, int cn, bool accumulate) {
  constexpr int CH = 32 * CPT;
  __shared__ acc_t ws[10][CH];   // the slice of geo_weight, transposed: lane-consecutive reads
  __shared__ acc_t red[11][CH];  // block combination of the grad_geo_weight / grad_bias partials
  for (int e = threadIdx.x; e < 10 * CH; e += kThreads) {
    const int m = e / CH, cl = e % CH;
    ws[m][cl] = cl < cn ? ld<acc_t>(w + int64_t(c0 + cl) * 10 + m) : acc_t(0);
  }
  __syncthreads();
  const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5;
  acc_t pw[CPT][10], pb[CPT];
#pragma unroll
  for (int t = 0; t < CPT; ++t) {
    pb[t] = acc_t(0);
#pragma unroll
    for (int m = 0; m < 10; ++m) pw[t][m] = acc_t(0);
  }
  for (int64_t pt = int64_t(blockIdx.x) * kWarps + warp; pt < BN; pt += int64_t(gridDim.x) * kWarps) {
    const int64_t b = pt / N;
    acc_t p[3], gp[3] = {acc_t(0), acc_t(0), acc_t(0)}, f1acc[CPT];
#pragma unroll
    for (int d = 0; d < 3; ++d) p[d] = ld<acc_t>(x1 + pt * 3 + d);
#pragma unroll
    for (int t = 0; t < CPT; ++t) f1acc[t] = acc_t(0);
    for (int k = 0; k < K; ++k) {
      const int64_t r = pt * K + k;
      const int64_t j = idx[r];  // warp-uniform
      if (j < 0 || j >= M) {
        if (dest && lane == 0) dest[r] = -1;
        continue;
      }
      const int64_t bj = b * M + j;
      acc_t q[3];
#pragma unroll
      for (int d = 0; d < 3; ++d) q[d] = ld<acc_t>(x2 + bj * 3 + d);
      const GeoCode<acc_t> gc = geo_code(p, q);
      acc_t gg[10];
#pragma unroll
      for (int m = 0; m < 10; ++m) gg[m] = acc_t(0);
#pragma unroll
      for (int t = 0; t < CPT; ++t) {
        const int cl = lane + 32 * t;
        if (cl < cn) {
          const int64_t c = c0 + cl;
          const acc_t g = ld<acc_t>(grad + r * ld_c + c);
          f1acc[t] += g;
          pb[t] += g;
#pragma unroll
          for (int m = 0; m < 10; ++m) {
            pw[t][m] += g * gc.g[m];
            gg[m] += g * ws[m][cl];
          }
          if (gf2_atomic) atomicAdd(gf2_atomic + bj * ld_c + c, g);
        }
      }
#pragma unroll
      for (int m = 0; m < 10; ++m) gg[m] = warp_allreduce(gg[m]);
      acc_t dp[3], dq[3];
      geo_code_backward(gg, gc, dp, dq);
#pragma unroll
      for (int d = 0; d < 3; ++d) gp[d] += dp[d];
      if (lane == 0) {
        if (gx2_contrib) {
          dest[r] = bj;
#pragma unroll
          for (int d = 0; d < 3; ++d) gx2_contrib[r * 3 + d] = accumulate ? gx2_contrib[r * 3 + d] + dq[d] : dq[d];
        } else {
#pragma unroll
          for (int d = 0; d < 3; ++d) atomicAdd(gx2_atomic + bj * 3 + d, dq[d]);
        }
      }
    }
#pragma unroll
    for (int t = 0; t < CPT; ++t) {
      const int cl = lane + 32 * t;
      if (cl < cn) gf1[pt * ld_c + c0 + cl] = f1acc[t];
    }
    if (lane == 0) {
#pragma unroll
      for (int d = 0; d < 3; ++d) gx1[pt * 3 + d] = accumulate ? gx1[pt * 3 + d] + gp[d] : gp[d];
    }
  }
  // Combine the warps' partials in warp order (deterministic), then one row of partials per block.
  for (int wv = 0; wv < kWarps; ++wv) {
    if (warp == wv) {
#pragma unroll
      for (int t = 0; t < CPT; ++t) {
        const int cl = lane + 32 * t;
#pragma unroll
        for (int m = 0; m < 10; ++m) red[m][cl] = (wv == 0 ? acc_t(0) : red[m][cl]) + pw[t][m];
        red[10][cl] = (wv == 0 ? acc_t(0) : red[10][cl]) + pb[t];
      }
    }
    __syncthreads();
  }
  for (int e = threadIdx.x; e < 11 * cn; e += kThreads) {
    const int m = e / cn, cl = e % cn;
    partial[(int64_t(blockIdx.x) * 11 + m) * cn + cl] = red[m][cl];
  }
}

template <typename acc_t>
__global__ void cv_reduce_partials_kernel(const acc_t* __restrict__ partial, int nblocks, int c0, int cn,
                                          acc_t* __restrict__ gw, acc_t* __restrict__ gb) {
  const int t = blockIdx.x * blockDim.x + threadIdx.x;
  if (t >= 11 * cn) return;
  const int m = t / cn, cl = t % cn;
  acc_t s = acc_t(0);
  for (int blk = 0; blk < nblocks; ++blk) s += partial[(int64_t(blk) * 11 + m) * cn + cl];
  if (m < 10) {
    gw[int64_t(c0 + cl) * 10 + m] = s;
  } else {
    gb[c0 + cl] = s;
  }
}

// Online softmax statistics of one (b, n, c) column: running max, sum of exp and weighted sum.
// Padded and -inf neighbours are skipped (weight 0); a column with none left has l = 0.
template <typename scalar_t, typename acc_t>
__device__ __forceinline__ void softmax_column(const scalar_t* __restrict__ s, const scalar_t* __restrict__ v,
                                               const int64_t* __restrict__ ik, int K, int C, acc_t& mx, acc_t& l,
                                               acc_t& acc) {
  const acc_t ninf = -std::numeric_limits<acc_t>::infinity();
  mx = ninf;
  l = acc_t(0);
  acc = acc_t(0);
  for (int k = 0; k < K; ++k) {
    if (ik && ik[k] < 0) continue;
    const acc_t x = ld<acc_t>(s + int64_t(k) * C);
    if (x == ninf) continue;
    if (x > mx) {
      const acc_t scale = exp(mx - x);  // exp(-inf) = 0 on the first valid neighbour
      l *= scale;
      acc *= scale;
      mx = x;
    }
    const acc_t e = exp(x - mx);
    l += e;
    acc += e * ld<acc_t>(v + int64_t(k) * C);
  }
}

template <typename scalar_t, typename acc_t>
__global__ void __launch_bounds__(kThreads) softmax_aggregate_kernel(const scalar_t* __restrict__ scores,
                                                                     const scalar_t* __restrict__ values,
                                                                     const int64_t* __restrict__ idx,
                                                                     scalar_t* __restrict__ out, int64_t total, int K,
                                                                     int C) {
  for (int64_t t = int64_t(blockIdx.x) * kThreads + threadIdx.x; t < total; t += int64_t(gridDim.x) * kThreads) {
    const int64_t bn = t / C;
    const int c = int(t - bn * C);
    const int64_t base = bn * K * C + c;
    acc_t mx, l, acc;
    softmax_column<scalar_t, acc_t>(scores + base, values + base, idx ? idx + bn * K : nullptr, K, C, mx, l, acc);
    out[t] = static_cast<scalar_t>(l > acc_t(0) ? acc / l : acc_t(0));
  }
}

template <typename scalar_t, typename acc_t>
__global__ void __launch_bounds__(kThreads) softmax_aggregate_backward_kernel(
    const scalar_t* __restrict__ grad, const scalar_t* __restrict__ scores, const scalar_t* __restrict__ values,
    const int64_t* __restrict__ idx, scalar_t* __restrict__ gs, scalar_t* __restrict__ gv, int64_t total, int K,
    int C) {
  for (int64_t t = int64_t(blockIdx.x) * kThreads + threadIdx.x; t < total; t += int64_t(gridDim.x) * kThreads) {
    const int64_t bn = t / C;
    const int c = int(t - bn * C);
    const int64_t base = bn * K * C + c;
    const int64_t* ik = idx ? idx + bn * K : nullptr;
    acc_t mx, l, acc;
    softmax_column<scalar_t, acc_t>(scores + base, values + base, ik, K, C, mx, l, acc);
    const bool any = l > acc_t(0);
    const acc_t inv = any ? acc_t(1) / l : acc_t(0);
    const acc_t o = acc * inv;
    const acc_t g = ld<acc_t>(grad + t);
    for (int k = 0; k < K; ++k) {
      const int64_t e = base + int64_t(k) * C;
      if (!any || (ik && ik[k] < 0)) {
        gs[e] = scalar_t(0);
        gv[e] = scalar_t(0);
        continue;
      }
      const acc_t wg = exp(ld<acc_t>(scores + e) - mx) * inv * g;  // a -inf score gives weight 0
      gv[e] = static_cast<scalar_t>(wg);
      gs[e] = static_cast<scalar_t>(wg * (ld<acc_t>(values + e) - o));
    }
  }
}

unsigned grid_for(int64_t work_items, int per_block, int device, int waves) {
  const int64_t need = ceil_div<int64_t>(work_items, per_block);
  const int64_t cap = int64_t(sm_count(device)) * waves;
  return unsigned(std::max<int64_t>(1, std::min(need, cap)));
}

at::Tensor cost_volume_preact_cuda(const at::Tensor& feat1_in, const at::Tensor& feat2_in, const at::Tensor& xyz1_in,
                                   const at::Tensor& xyz2_in, const at::Tensor& idx_in, const at::Tensor& w_in,
                                   const at::Tensor& bias_in) {
  check_cost_volume_args(feat1_in, feat2_in, xyz1_in, xyz2_in, idx_in, w_in, &bias_in);
  c10::cuda::CUDAGuard guard(feat1_in.device());
  const int64_t B = feat1_in.size(0), N = feat1_in.size(1), C = feat1_in.size(2), M = feat2_in.size(1);
  const int64_t K = idx_in.size(2);
  check_fits_int32(N, "feat1: N");
  check_fits_int32(K, "idx: K");
  check_fits_int32(C, "feat1: C");
  at::Tensor out = at::empty({B, N, K, C}, feat1_in.options());
  if (out.numel() == 0) return out;
  const at::Tensor f1 = feat1_in.contiguous(), f2 = feat2_in.contiguous(), x1 = xyz1_in.contiguous(),
                   x2 = xyz2_in.contiguous(), idx = idx_in.contiguous(), w = w_in.contiguous(),
                   bias = bias_in.contiguous();
  const int64_t rows = B * N * K;
  const int tpr = pow2_at_least(C, 1, kThreads);
  const unsigned blocks = grid_for(rows, kThreads / tpr, f1.get_device(), 16);
  auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, f1.scalar_type(), "cost_volume_preact_cuda", [&] {
    using acc_t = acc_type_t<scalar_t>;
    cv_forward_kernel<scalar_t, acc_t><<<blocks, kThreads, 0, stream>>>(
        f1.data_ptr<scalar_t>(), f2.data_ptr<scalar_t>(), x1.data_ptr<scalar_t>(), x2.data_ptr<scalar_t>(),
        idx.data_ptr<int64_t>(), w.data_ptr<scalar_t>(), bias.data_ptr<scalar_t>(), out.data_ptr<scalar_t>(), rows,
        int(N), int(M), int(K), int(C), tpr);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return out;
}

template <typename scalar_t, typename acc_t, int CPT>
void launch_backward(unsigned blocks, cudaStream_t stream, const scalar_t* g, const scalar_t* x1, const scalar_t* x2,
                     const int64_t* idx, const scalar_t* w, acc_t* gf1, acc_t* gf2a, acc_t* gx1, acc_t* gx2a,
                     acc_t* contrib, int64_t* dest, acc_t* partial, acc_t* gw, acc_t* gb, int64_t BN, int N, int M,
                     int K, int C) {
  constexpr int CH = 32 * CPT;
  for (int c0 = 0; c0 < C; c0 += CH) {
    const int cn = std::min(CH, C - c0);
    cv_backward_kernel<scalar_t, acc_t, CPT><<<blocks, kThreads, 0, stream>>>(
        g, x1, x2, idx, w, gf1, gf2a, gx1, gx2a, contrib, dest, partial, BN, N, M, K, C, c0, cn, c0 > 0);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    cv_reduce_partials_kernel<acc_t><<<unsigned(ceil_div(11 * cn, 256)), 256, 0, stream>>>(partial, int(blocks), c0,
                                                                                          cn, gw, gb);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
}

template <typename scalar_t, typename acc_t>
void launch_backward_any(int cpt, unsigned blocks, cudaStream_t stream, const scalar_t* g, const scalar_t* x1,
                         const scalar_t* x2, const int64_t* idx, const scalar_t* w, acc_t* gf1, acc_t* gf2a,
                         acc_t* gx1, acc_t* gx2a, acc_t* contrib, int64_t* dest, acc_t* partial, acc_t* gw,
                         acc_t* gb, int64_t BN, int N, int M, int K, int C) {
  switch (cpt) {
    case 1:
      launch_backward<scalar_t, acc_t, 1>(blocks, stream, g, x1, x2, idx, w, gf1, gf2a, gx1, gx2a, contrib, dest,
                                          partial, gw, gb, BN, N, M, K, C);
      break;
    case 2:
      launch_backward<scalar_t, acc_t, 2>(blocks, stream, g, x1, x2, idx, w, gf1, gf2a, gx1, gx2a, contrib, dest,
                                          partial, gw, gb, BN, N, M, K, C);
      break;
    case 4:
      launch_backward<scalar_t, acc_t, 4>(blocks, stream, g, x1, x2, idx, w, gf1, gf2a, gx1, gx2a, contrib, dest,
                                          partial, gw, gb, BN, N, M, K, C);
      break;
    default:
      launch_backward<scalar_t, acc_t, 8>(blocks, stream, g, x1, x2, idx, w, gf1, gf2a, gx1, gx2a, contrib, dest,
                                          partial, gw, gb, BN, N, M, K, C);
      break;
  }
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> cost_volume_preact_backward_cuda(
    const at::Tensor& grad_in, const at::Tensor& feat1_in, const at::Tensor& feat2_in, const at::Tensor& xyz1_in,
    const at::Tensor& xyz2_in, const at::Tensor& idx_in, const at::Tensor& w_in, bool deterministic) {
  check_cost_volume_backward_args(grad_in, feat1_in, feat2_in, xyz1_in, xyz2_in, idx_in, w_in);
  c10::cuda::CUDAGuard guard(feat1_in.device());
  const int64_t B = feat1_in.size(0), N = feat1_in.size(1), C = feat1_in.size(2), M = feat2_in.size(1);
  const int64_t K = idx_in.size(2);
  check_fits_int32(N, "feat1: N");
  check_fits_int32(K, "idx: K");
  check_fits_int32(C, "feat1: C");
  if (!deterministic) {
    at::globalContext().alertNotDeterministic("fourdrvo::_cost_volume_preact_backward (CUDA atomicAdd)");
  }
  const at::Tensor grad = grad_in.contiguous(), x1 = xyz1_in.contiguous(), x2 = xyz2_in.contiguous(),
                   idx = idx_in.contiguous(), w = w_in.contiguous();
  const int64_t BN = B * N, R = B * N * K;
  const auto st = feat1_in.scalar_type();
  at::Tensor r_f1, r_f2, r_x1, r_x2, r_w, r_b;
  auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, st, "cost_volume_backward_cuda", [&] {
    using acc_t = acc_type_t<scalar_t>;
    const auto opts = grad.options().dtype(c10::CppTypeToScalarType<acc_t>::value);
    at::Tensor gf1 = at::empty({B, N, C}, opts), gx1 = at::empty({B, N, 3}, opts);
    at::Tensor gw = at::zeros({C, 10}, opts), gb = at::zeros({C}, opts);
    at::Tensor gf2, gx2, contrib, dest;
    if (deterministic) {
      contrib = at::empty({R, 3}, opts);
      dest = at::empty({R}, grad.options().dtype(at::kLong));
    } else {
      gf2 = at::zeros({B, M, C}, opts);
      gx2 = at::zeros({B, M, 3}, opts);
    }
    if (BN > 0 && C > 0) {
      const int dev = grad.get_device();
      const unsigned blocks = grid_for(BN, kWarps, dev, 8);
      const int cpt = C <= 32 ? 1 : C <= 64 ? 2 : C <= 128 ? 4 : 8;
      at::Tensor partial = at::empty({int64_t(blocks), 11, std::min<int64_t>(C, 32 * cpt)}, opts);
      const scalar_t *gp = grad.data_ptr<scalar_t>(), *x1p = x1.data_ptr<scalar_t>(), *x2p = x2.data_ptr<scalar_t>(),
                     *wp = w.data_ptr<scalar_t>();
      const int64_t* ip = idx.data_ptr<int64_t>();
      acc_t* gf2a = deterministic ? nullptr : gf2.data_ptr<acc_t>();
      acc_t* gx2a = deterministic ? nullptr : gx2.data_ptr<acc_t>();
      acc_t* cp = deterministic ? contrib.data_ptr<acc_t>() : nullptr;
      int64_t* dp = deterministic ? dest.data_ptr<int64_t>() : nullptr;
      launch_backward_any<scalar_t, acc_t>(cpt, blocks, stream, gp, x1p, x2p, ip, wp, gf1.data_ptr<acc_t>(), gf2a,
                                           gx1.data_ptr<acc_t>(), gx2a, cp, dp, partial.data_ptr<acc_t>(),
                                           gw.data_ptr<acc_t>(), gb.data_ptr<acc_t>(), BN, int(N), int(M), int(K),
                                           int(C));
    } else if (BN > 0) {
      gx1.zero_();
    }
    if (deterministic) {
      // grad_out rows are the feat2 contributions; dest (-1 for padding) was written by the kernel.
      const at::Tensor src = grad.view({R, C}).to(opts.dtype());
      if (BN > 0 && C > 0) {
        gf2 = deterministic_scatter_add(dest, src, B * M).view({B, M, C});
        gx2 = deterministic_scatter_add(dest, contrib, B * M).view({B, M, 3});
      } else {
        gf2 = at::zeros({B, M, C}, opts);
        gx2 = at::zeros({B, M, 3}, opts);
      }
    }
    r_f1 = gf1.to(st);
    r_f2 = gf2.to(st);
    r_x1 = gx1.to(st);
    r_x2 = gx2.to(st);
    r_w = gw.to(st);
    r_b = gb.to(st);
  });
  return {r_f1, r_f2, r_x1, r_x2, r_w, r_b};
}

at::Tensor softmax_aggregate_cuda(const at::Tensor& scores_in, const at::Tensor& values_in,
                                  const c10::optional<at::Tensor>& idx_in) {
  check_softmax_aggregate_args(scores_in, values_in, idx_in);
  c10::cuda::CUDAGuard guard(scores_in.device());
  const int64_t B = scores_in.size(0), N = scores_in.size(1), K = scores_in.size(2), C = scores_in.size(3);
  check_fits_int32(K, "scores: K");
  check_fits_int32(C, "scores: C");
  at::Tensor out = at::empty({B, N, C}, scores_in.options());
  if (out.numel() == 0) return out;
  const at::Tensor s = scores_in.contiguous(), v = values_in.contiguous();
  const at::Tensor idx = idx_in.has_value() ? idx_in->contiguous() : at::Tensor();
  const int64_t total = B * N * C;
  const unsigned blocks = grid_for(total, kThreads, s.get_device(), 32);
  auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, s.scalar_type(), "softmax_aggregate_cuda", [&] {
    using acc_t = acc_type_t<scalar_t>;
    softmax_aggregate_kernel<scalar_t, acc_t><<<blocks, kThreads, 0, stream>>>(
        s.data_ptr<scalar_t>(), v.data_ptr<scalar_t>(), idx.defined() ? idx.data_ptr<int64_t>() : nullptr,
        out.data_ptr<scalar_t>(), total, int(K), int(C));
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor> softmax_aggregate_backward_cuda(const at::Tensor& grad_in,
                                                                   const at::Tensor& scores_in,
                                                                   const at::Tensor& values_in,
                                                                   const c10::optional<at::Tensor>& idx_in) {
  check_softmax_aggregate_args(scores_in, values_in, idx_in);
  c10::cuda::CUDAGuard guard(scores_in.device());
  const int64_t B = scores_in.size(0), N = scores_in.size(1), K = scores_in.size(2), C = scores_in.size(3);
  check_float(grad_in, "grad_out");
  check_same_device(scores_in, "scores", grad_in, "grad_out");
  check_same_dtype(scores_in, "scores", grad_in, "grad_out");
  TORCH_CHECK_VALUE(grad_in.dim() == 3 && grad_in.size(0) == B && grad_in.size(1) == N && grad_in.size(2) == C,
                    "grad_out: expected shape [", B, ", ", N, ", ", C, "], got ", describe(grad_in));
  check_fits_int32(K, "scores: K");
  check_fits_int32(C, "scores: C");
  at::Tensor gs = at::empty({B, N, K, C}, scores_in.options());
  at::Tensor gv = at::empty({B, N, K, C}, scores_in.options());
  if (gs.numel() == 0) return {gs, gv};
  const at::Tensor s = scores_in.contiguous(), v = values_in.contiguous(), g = grad_in.contiguous();
  const at::Tensor idx = idx_in.has_value() ? idx_in->contiguous() : at::Tensor();
  const int64_t total = B * N * C;
  const unsigned blocks = grid_for(total, kThreads, s.get_device(), 32);
  auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, s.scalar_type(), "softmax_aggregate_bwd_cuda", [&] {
    using acc_t = acc_type_t<scalar_t>;
    softmax_aggregate_backward_kernel<scalar_t, acc_t><<<blocks, kThreads, 0, stream>>>(
        g.data_ptr<scalar_t>(), s.data_ptr<scalar_t>(), v.data_ptr<scalar_t>(),
        idx.defined() ? idx.data_ptr<int64_t>() : nullptr, gs.data_ptr<scalar_t>(), gv.data_ptr<scalar_t>(), total,
        int(K), int(C));
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {gs, gv};
}

}  // namespace
}  // namespace cuda

TORCH_LIBRARY_IMPL(fourdrvo, CUDA, m) {
  m.impl("cost_volume_preact", &cuda::cost_volume_preact_cuda);
  m.impl("_cost_volume_preact_backward", &cuda::cost_volume_preact_backward_cuda);
  m.impl("softmax_aggregate", &cuda::softmax_aggregate_cuda);
  m.impl("_softmax_aggregate_backward", &cuda::softmax_aggregate_backward_cuda);
}

}  // namespace fourdrvo
