// cost_volume_preact, softmax_aggregate and their backward passes on CUDA.
//
// cost_volume_preact forward (cv_forward_kernel): tiles of 256 output rows (b, i, k); per tile the
// index, the two divisions and the 10-wide geometric code are computed once per row and staged in
// shared memory, then groups of threads write whole C-rows with V-wide vector loads / streaming
// stores (V = 4 floats / halves, 2 doubles where C % V == 0 and the pointers are aligned, else 1),
// each thread holding its channels' geo weights and bias in registers for the whole kernel. Memory
// traffic is the output write, one feat1 / feat2 vector read per output vector and idx / xyz per
// row (the B*N*K*(2C+10) concatenation of the unfused layer never exists). One launch.
//
// Backward (cv_backward_kernel): one warp per point (b, i), neighbour rows staged 16 at a time (see
// the kernel's comment); grad_feat1 (a sum over k) stays in registers; the 10 values of
// d(loss)/d(geo) of a row enter the chain rule only through 7 combinations (geo_weight_fold in
// common/cost_volume_checks.h), reduced across lanes with a reduce-scatter (8-9 shuffles a row);
// grad_feat2 / grad_xyz2 are scatters: vector atomicAdd (flagged with alertNotDeterministic), or
// under deterministic mode the per-row destinations and xyz contributions are written out and
// reduced by cuda/deterministic_scatter (grad_out itself is the per-row feat2 contribution).
// grad_geo_weight / grad_bias are always deterministic: per-lane register partials over a fixed
// assignment of rows, combined in a fixed order in the block and then across blocks by a second
// small kernel. More channels than one slice (64 / 128 / 256) run as several slices; the xyz
// gradients are linear in d(loss)/d(geo), so later slices add into the first slice's xyz buffers.
//
// softmax_aggregate: a thread per (b, n, c), online max-subtracted softmax over the K neighbours in
// the accumulation dtype (one read of scores and values); the backward recomputes the statistics
// and writes both gradients in one more pass. No atomics, one launch each.

#include <algorithm>
#include <cstdint>
#include <type_traits>
#include <limits>
#include <tuple>

#include "common/cost_volume_checks.h"
#include "common/cost_volume_kernels.h"
#include "common/vec.h"
#include "cuda/deterministic_scatter.h"
#include "cuda/utils.cuh"

namespace fourdrvo {
namespace cuda {
namespace {

constexpr int kThreads = 256;
constexpr int kWarps = kThreads / 32;
constexpr unsigned kFull = 0xffffffffu;

template <typename acc_t, typename scalar_t>
__device__ __forceinline__ acc_t ld(const scalar_t* p) {
  return static_cast<acc_t>(*p);
}

// load_vec / store_vec (common/vec.h) need alignment to sizeof(scalar_t) * V: the host checks the
// base pointers and C % V == 0.

// Streaming (evict-first) store for the [B, N, K, C] output: it is written once and must not push
// feat2 / idx (re-read K times) out of L2.
template <int V, typename scalar_t, typename acc_t>
__device__ __forceinline__ void store_vec_stream(scalar_t* p, const acc_t (&in)[V]) {
  if constexpr (std::is_same<scalar_t, float>::value && V == 4) {
    __stcs(reinterpret_cast<float4*>(p), make_float4(in[0], in[1], in[2], in[3]));
  } else if constexpr (std::is_same<scalar_t, double>::value && V == 2) {
    __stcs(reinterpret_cast<double2*>(p), make_double2(in[0], in[1]));
  } else {
    store_vec<V>(p, in);
  }
}

// PTX ISA 8.1 (CUDA 12.1) added vector f32 reductions for sm_90: one red.global.add.v4.f32 per 4
// channels. p is 16-byte aligned wherever V == 4 (C % 4 == 0, 16-byte aligned buffer).
#if defined(__CUDACC_VER_MAJOR__) && (__CUDACC_VER_MAJOR__ > 12 || (__CUDACC_VER_MAJOR__ == 12 && __CUDACC_VER_MINOR__ >= 1))
#define FDR_CV_HAVE_VEC_ATOMIC 1
#endif

template <int V>
__device__ __forceinline__ void atomic_add_vec(float* p, const float (&v)[V]) {
#if defined(FDR_CV_HAVE_VEC_ATOMIC) && defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  constexpr bool kVec4 = V == 4;
#else
  constexpr bool kVec4 = false;
#endif
  if constexpr (kVec4) {
#if defined(FDR_CV_HAVE_VEC_ATOMIC) && defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
    atomicAdd(reinterpret_cast<float4*>(p), make_float4(v[0], v[1], v[2], v[3]));
#endif
  } else {
#pragma unroll
    for (int e = 0; e < V; ++e) atomicAdd(p + e, v[e]);
  }
}

template <int V>
__device__ __forceinline__ void atomic_add_vec(double* p, const double (&v)[V]) {
#pragma unroll
  for (int e = 0; e < V; ++e) atomicAdd(p + e, v[e]);
}

// ------------------------------------------------------------------------------ forward
//
// A block walks tiles of kTile consecutive output rows (b, i, k). Phase 1: one thread per row reads
// idx / xyz, does the two divisions and the geometric code once and stages them in shared memory.
// Phase 2: groups of tpr threads (tpr = power of two >= C / V) form the rows, one V-vector of
// channels per thread: 2 vector loads (feat1, feat2), 10 * V FMAs with the thread's geo weights
// held in registers for the whole kernel, 1 vector streaming store; the tpr threads of a group
// write a row's C contiguous values and consecutive groups consecutive rows, so each warp store
// covers 32 * V contiguous elements. Two barriers per tile; every thread runs the same tile loop.
constexpr int kTile = kThreads;

template <typename scalar_t, typename acc_t, int V>
__global__ void __launch_bounds__(kThreads) cv_forward_kernel(
    const scalar_t* __restrict__ f1, const scalar_t* __restrict__ f2, const scalar_t* __restrict__ x1,
    const scalar_t* __restrict__ x2, const int64_t* __restrict__ idx, const scalar_t* __restrict__ w,
    const scalar_t* __restrict__ bias, scalar_t* __restrict__ out, int64_t rows, int N, int M, int K, int C,
    int log2_tpr, int64_t w_s0, int64_t w_s1) {
  __shared__ __align__(16) acc_t s_geo[kTile][12];  // 10 used; 12 keeps each row 16-byte aligned
  __shared__ int64_t s_f1[kTile];                   // feat1 row offset bn * C
  __shared__ int64_t s_f2[kTile];                   // feat2 row offset bj * C, -1: padding
  const int tpr = 1 << log2_tpr;
  const int G = C / V;  // the host guarantees C % V == 0
  const int tc = threadIdx.x & (tpr - 1);
  const int rg = threadIdx.x >> log2_tpr;
  const int groups = kThreads >> log2_tpr;
  const int64_t ntiles = (rows + kTile - 1) / kTile;
  acc_t wr[V][10], br[V];
#pragma unroll
  for (int e = 0; e < V; ++e) {
    br[e] = acc_t(0);
#pragma unroll
    for (int m = 0; m < 10; ++m) wr[e][m] = acc_t(0);
  }
  int loaded = -1;  // channel group whose weights are in wr (loaded once when G <= tpr)
  for (int64_t tile = blockIdx.x; tile < ntiles; tile += gridDim.x) {
    const int64_t r0 = tile * kTile;
    const int nrows = int(rows - r0 < kTile ? rows - r0 : kTile);
    if (int(threadIdx.x) < nrows) {
      const int64_t r = r0 + threadIdx.x;
      const int64_t bn = r / K;
      const int64_t j = idx[r];
      int64_t off2 = -1;
      if (j >= 0 && j < M) {  // an out-of-range index is padding (no host check on CUDA)
        const int64_t bj = (bn / N) * M + j;
        acc_t p[3], q[3];
#pragma unroll
        for (int d = 0; d < 3; ++d) {
          p[d] = ld<acc_t>(x1 + bn * 3 + d);
          q[d] = ld<acc_t>(x2 + bj * 3 + d);
        }
        const GeoCode<acc_t> g = geo_code(p, q);
#pragma unroll
        for (int m = 0; m < 10; ++m) s_geo[threadIdx.x][m] = g.g[m];
        off2 = bj * C;
      }
      s_f1[threadIdx.x] = bn * C;
      s_f2[threadIdx.x] = off2;
    }
    __syncthreads();
    for (int cg = tc; cg < G; cg += tpr) {
      const int c = cg * V;
      if (cg != loaded) {
#pragma unroll
        for (int e = 0; e < V; ++e) {
          br[e] = ld<acc_t>(bias + c + e);
#pragma unroll
          for (int m = 0; m < 10; ++m) wr[e][m] = ld<acc_t>(w + int64_t(c + e) * w_s0 + m * w_s1);
        }
        loaded = cg;
      }
#pragma unroll 2
      for (int lr = rg; lr < nrows; lr += groups) {
        const int64_t off2 = s_f2[lr];
        acc_t res[V];
        if (off2 < 0) {
#pragma unroll
          for (int e = 0; e < V; ++e) res[e] = acc_t(0);
        } else {
          acc_t a[V], bq[V], g[10];
          load_vec<V>(f1 + s_f1[lr] + c, a);
          load_vec<V>(f2 + off2 + c, bq);
#pragma unroll
          for (int m = 0; m < 10; ++m) g[m] = s_geo[lr][m];
#pragma unroll
          for (int e = 0; e < V; ++e) {
            acc_t gw = g[0] * wr[e][0];
#pragma unroll
            for (int m = 1; m < 10; ++m) gw += g[m] * wr[e][m];
            res[e] = ((a[e] + bq[e]) + gw) + br[e];
          }
        }
        store_vec_stream<V>(out + (r0 + lr) * C + c, res);
      }
    }
    __syncthreads();  // phase 1 of the next tile overwrites the staged rows
  }
}

// ------------------------------------------------------------------------------ backward
//
// One warp per point (b, i), grid-stride; its K neighbour rows are staged kChunk at a time:
// phase A: lane k < kChunk reads idx / xyz of row k, forms the geometric code and stages it (and
// 1/|q-p|) in the warp's shared memory. Phase B: RPW = 32 / TPR rows at a time, TPR lanes per row;
// lane l of a row owns the channel vectors (l + TPR t) * V, t < CPT, of the slice [c0, c0 + cn).
// Per row a lane loads its grad_out vector (prefetched one row ahead), adds it to grad_feat1 and
// grad_bias, adds grad * geo to its grad_geo_weight partials, scatters it to grad_feat2 (vector
// atomics) and forms its share of the 7 folded sums (geo_weight_fold) that the chain rule needs.
// Those 7 (+1 pad) values are reduced across the TPR lanes by a reduce-scatter: 3 halving
// exchange steps (4 + 2 + 1 shuffles) leave one value per lane, then log2(TPR/8) plain steps: 8 or
// 9 shuffles per row instead of 10 full all-reduces (50). Phase C: lane k finishes row k
// (geo_code_backward_folded): dq is scattered to grad_xyz2 (atomics or, deterministic, written
// per row with its destination for cuda/deterministic_scatter), dp accumulates for grad_xyz1.
// grad_geo_weight / grad_bias: per-lane register partials over a fixed set of rows, combined in a
// fixed order (lane halves, warps, then blocks by cv_reduce_partials_kernel): deterministic.
// Control flow is warp-uniform around every shuffle (padded rows contribute zeros).
constexpr int kChunk = 16;

// Reduce-scatter of 8 values over TPR (16 or 32) lanes. On return v[0] of lane l holds the sum over
// the TPR lanes of value index 4*b(TPR/2) + 2*b(TPR/4) + b(TPR/8), b(o) = (l & o) != 0.
template <int TPR, typename acc_t>
__device__ __forceinline__ void reduce_scatter8(acc_t (&v)[8], int lane) {
  static_assert(TPR == 16 || TPR == 32, "TPR");
  {
    constexpr int o = TPR / 2;
    const bool up = lane & o;
#pragma unroll
    for (int i = 0; i < 4; ++i) {
      const acc_t send = up ? v[i] : v[i + 4];
      const acc_t keep = up ? v[i + 4] : v[i];
      v[i] = keep + __shfl_xor_sync(kFull, send, o);
    }
  }
  {
    constexpr int o = TPR / 4;
    const bool up = lane & o;
#pragma unroll
    for (int i = 0; i < 2; ++i) {
      const acc_t send = up ? v[i] : v[i + 2];
      const acc_t keep = up ? v[i + 2] : v[i];
      v[i] = keep + __shfl_xor_sync(kFull, send, o);
    }
  }
  {
    constexpr int o = TPR / 8;
    const bool up = lane & o;
    const acc_t send = up ? v[0] : v[1];
    const acc_t keep = up ? v[1] : v[0];
    v[0] = keep + __shfl_xor_sync(kFull, send, o);
  }
#pragma unroll
  for (int o = TPR / 16; o > 0; o >>= 1) v[0] += __shfl_xor_sync(kFull, v[0], o);
}

template <typename T>
__device__ __forceinline__ T warp_allreduce(T v) {
#pragma unroll
  for (int off = 16; off > 0; off >>= 1) v += __shfl_xor_sync(kFull, v, off);
  return v;
}

// One slice of channels [c0, c0 + cn), cn <= TPR * CPT * V. `accumulate`: a later slice, which adds
// its xyz contributions to what the first slice wrote (stream order keeps that deterministic).
template <typename scalar_t, typename acc_t, int V, int TPR, int CPT>
__global__ void __launch_bounds__(kThreads) cv_backward_kernel(
    const scalar_t* __restrict__ grad, const scalar_t* __restrict__ x1, const scalar_t* __restrict__ x2,
    const int64_t* __restrict__ idx, const scalar_t* __restrict__ w, acc_t* __restrict__ gf1,
    acc_t* __restrict__ gf2_atomic, acc_t* __restrict__ gx1, acc_t* __restrict__ gx2_atomic,
    acc_t* __restrict__ gx2_contrib, int64_t* __restrict__ dest, acc_t* __restrict__ partial, int64_t BN, int N,
    int M, int K, int ld_c, int c0, int cn, bool accumulate, int64_t w_s0, int64_t w_s1) {
  constexpr int RPW = 32 / TPR;
  constexpr int CH = TPR * CPT * V;
  __shared__ __align__(16) acc_t ws[7][CH];                // folded geo weight of the slice, [m][channel]
  __shared__ __align__(16) acc_t s_geo[kWarps][kChunk][12];  // geo code (10) and 1/|q-p| of staged rows
  __shared__ __align__(16) acc_t s_gg[kWarps][kChunk][8];    // folded d(loss)/d(geo) sums of staged rows
  __shared__ int64_t s_bj[kWarps][kChunk];                  // b * M + j, -1: padding
  __shared__ acc_t red[11][CH];                             // block combination of the weight partials
  for (int e = threadIdx.x; e < CH; e += kThreads) {
    acc_t f[7] = {acc_t(0), acc_t(0), acc_t(0), acc_t(0), acc_t(0), acc_t(0), acc_t(0)};
    if (e < cn) {
      acc_t w10[10];
#pragma unroll
      for (int m = 0; m < 10; ++m) w10[m] = ld<acc_t>(w + int64_t(c0 + e) * w_s0 + m * w_s1);
      geo_weight_fold(w10, f);
    }
#pragma unroll
    for (int m = 0; m < 7; ++m) ws[m][e] = f[m];
  }
  __syncthreads();
  const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5;
  const int lr = lane & (TPR - 1);  // lane within its row group
  const int slot = lane / TPR;      // which of the warp's RPW concurrent rows
  acc_t pw[CPT][V][10], pb[CPT][V];
#pragma unroll
  for (int t = 0; t < CPT; ++t)
#pragma unroll
    for (int e = 0; e < V; ++e) {
      pb[t][e] = acc_t(0);
#pragma unroll
      for (int m = 0; m < 10; ++m) pw[t][e][m] = acc_t(0);
    }
  for (int64_t pt = int64_t(blockIdx.x) * kWarps + warp; pt < BN; pt += int64_t(gridDim.x) * kWarps) {
    const int64_t b = pt / N;
    acc_t p[3], gp[3] = {acc_t(0), acc_t(0), acc_t(0)}, f1acc[CPT][V];
#pragma unroll
    for (int d = 0; d < 3; ++d) p[d] = ld<acc_t>(x1 + pt * 3 + d);
#pragma unroll
    for (int t = 0; t < CPT; ++t)
#pragma unroll
      for (int e = 0; e < V; ++e) f1acc[t][e] = acc_t(0);
    for (int k0 = 0; k0 < K; k0 += kChunk) {
      const int nk = K - k0 < kChunk ? K - k0 : kChunk;
      // grad_out rows of padded neighbours exist too (they are simply not used), so the first two
      // row loads of the chunk are issued before phase A and overlap its idx -> xyz2 latency.
      auto load_row = [&](int kk, acc_t (&g)[CPT][V]) {
        const scalar_t* grow = grad + (pt * K + k0 + kk) * int64_t(ld_c) + c0;
#pragma unroll
        for (int t = 0; t < CPT; ++t) {
          const int cl = (lr + TPR * t) * V;
          if (kk < nk && cl < cn) {
            load_vec<V>(grow + cl, g[t]);
          } else {
#pragma unroll
            for (int e = 0; e < V; ++e) g[t][e] = acc_t(0);
          }
        }
      };
      acc_t gq0[CPT][V], gq1[CPT][V];  // rows kk and kk + RPW: two rows in flight per lane
      load_row(slot, gq0);
      load_row(slot + RPW, gq1);
      // phase A
      if (lane < nk) {
        const int64_t r = pt * K + k0 + lane;
        const int64_t j = idx[r];
        int64_t bj = -1;
        if (j >= 0 && j < M) {
          bj = b * M + j;
          acc_t q[3];
#pragma unroll
          for (int d = 0; d < 3; ++d) q[d] = ld<acc_t>(x2 + bj * 3 + d);
          const GeoCode<acc_t> gc = geo_code(p, q);
#pragma unroll
          for (int m = 0; m < 10; ++m) s_geo[warp][lane][m] = gc.g[m];
          s_geo[warp][lane][10] = gc.inv_dist;
        } else if (dest) {
          dest[r] = -1;
        }
        s_bj[warp][lane] = bj;
      }
      __syncwarp();
      // phase B: every lane runs the same ceil(nk / RPW) iterations (the shuffles need all 32)
      for (int kb = 0; kb < nk; kb += RPW) {
        const int kk = kb + slot;
        acc_t g[CPT][V];
#pragma unroll
        for (int t = 0; t < CPT; ++t)
#pragma unroll
          for (int e = 0; e < V; ++e) {
            g[t][e] = gq0[t][e];
            gq0[t][e] = gq1[t][e];
          }
        if (kb + 2 * RPW < nk) load_row(kk + 2 * RPW, gq1);
        acc_t v8[8];
#pragma unroll
        for (int m = 0; m < 8; ++m) v8[m] = acc_t(0);
        const int64_t bj = kk < nk ? s_bj[warp][kk] : int64_t(-1);
        if (bj >= 0) {
          acc_t geo[10];
#pragma unroll
          for (int m = 0; m < 10; ++m) geo[m] = s_geo[warp][kk][m];
#pragma unroll
          for (int t = 0; t < CPT; ++t) {
            const int cl = (lr + TPR * t) * V;
            if (cl < cn) {
#pragma unroll
              for (int e = 0; e < V; ++e) {
                const acc_t gv = g[t][e];
                f1acc[t][e] += gv;
                pb[t][e] += gv;
#pragma unroll
                for (int m = 0; m < 10; ++m) pw[t][e][m] += gv * geo[m];
#pragma unroll
                for (int m = 0; m < 7; ++m) v8[m] += gv * ws[m][cl + e];
              }
              if (gf2_atomic) atomic_add_vec<V>(gf2_atomic + bj * ld_c + c0 + cl, g[t]);
            }
          }
        }
        reduce_scatter8<TPR>(v8, lr);
        const int vi = ((lr & (TPR / 2)) ? 4 : 0) + ((lr & (TPR / 4)) ? 2 : 0) + ((lr & (TPR / 8)) ? 1 : 0);
        if ((lr & (TPR / 8 - 1)) == 0 && vi < 7 && kk < nk) s_gg[warp][kk][vi] = v8[0];
      }
      __syncwarp();
      // phase C
      if (lane < nk) {
        const int64_t bj = s_bj[warp][lane];
        if (bj >= 0) {
          const int64_t r = pt * K + k0 + lane;
          GeoCode<acc_t> gc;
#pragma unroll
          for (int m = 0; m < 10; ++m) gc.g[m] = s_geo[warp][lane][m];
          gc.inv_dist = s_geo[warp][lane][10];
          acc_t g7[7], dp[3], dq[3];
#pragma unroll
          for (int m = 0; m < 7; ++m) g7[m] = s_gg[warp][lane][m];
          geo_code_backward_folded(g7, gc, dp, dq);
#pragma unroll
          for (int d = 0; d < 3; ++d) gp[d] += dp[d];
          if (gx2_contrib) {
            dest[r] = bj;
#pragma unroll
            for (int d = 0; d < 3; ++d)
              gx2_contrib[r * 3 + d] = accumulate ? gx2_contrib[r * 3 + d] + dq[d] : dq[d];
          } else {
#pragma unroll
            for (int d = 0; d < 3; ++d) atomicAdd(gx2_atomic + bj * 3 + d, dq[d]);
          }
        }
      }
      __syncwarp();  // the next chunk's phase A overwrites what phase C read
    }
#pragma unroll
    for (int t = 0; t < CPT; ++t)
#pragma unroll
      for (int e = 0; e < V; ++e) {
        if constexpr (RPW == 2) f1acc[t][e] += __shfl_xor_sync(kFull, f1acc[t][e], 16);
      }
    if (slot == 0) {
#pragma unroll
      for (int t = 0; t < CPT; ++t) {
        const int cl = (lr + TPR * t) * V;
        if (cl < cn) {
#pragma unroll
          for (int e = 0; e < V; ++e) gf1[pt * ld_c + c0 + cl + e] = f1acc[t][e];
        }
      }
    }
#pragma unroll
    for (int d = 0; d < 3; ++d) gp[d] = warp_allreduce(gp[d]);
    if (lane == 0) {
#pragma unroll
      for (int d = 0; d < 3; ++d) gx1[pt * 3 + d] = accumulate ? gx1[pt * 3 + d] + gp[d] : gp[d];
    }
  }
  // Combine the partials in a fixed order: the two row slots of a warp, then the warps in order.
  if constexpr (RPW == 2) {
#pragma unroll
    for (int t = 0; t < CPT; ++t)
#pragma unroll
      for (int e = 0; e < V; ++e) {
        pb[t][e] += __shfl_xor_sync(kFull, pb[t][e], 16);
#pragma unroll
        for (int m = 0; m < 10; ++m) pw[t][e][m] += __shfl_xor_sync(kFull, pw[t][e][m], 16);
      }
  }
  for (int wv = 0; wv < kWarps; ++wv) {
    if (warp == wv && slot == 0) {
#pragma unroll
      for (int t = 0; t < CPT; ++t)
#pragma unroll
        for (int e = 0; e < V; ++e) {
          const int cl = (lr + TPR * t) * V + e;
#pragma unroll
          for (int m = 0; m < 10; ++m) red[m][cl] = (wv == 0 ? acc_t(0) : red[m][cl]) + pw[t][e][m];
          red[10][cl] = (wv == 0 ? acc_t(0) : red[10][cl]) + pb[t][e];
        }
    }
    __syncthreads();
  }
  for (int e = threadIdx.x; e < 11 * cn; e += kThreads) {
    const int m = e / cn, cl = e % cn;
    partial[(int64_t(blockIdx.x) * 11 + m) * cn + cl] = red[m][cl];
  }
}

// Sum of the per-block partials in block order; one warp per output value, lanes over blocks in a
// fixed strided assignment followed by a fixed shuffle tree (deterministic, and not nblocks long).
template <typename acc_t>
__global__ void cv_reduce_partials_kernel(const acc_t* __restrict__ partial, int nblocks, int c0, int cn,
                                          acc_t* __restrict__ gw, acc_t* __restrict__ gb) {
  const int t = int((int64_t(blockIdx.x) * blockDim.x + threadIdx.x) >> 5);
  const int lane = threadIdx.x & 31;
  if (t >= 11 * cn) return;  // warp-uniform
  const int m = t / cn, cl = t % cn;
  acc_t s = acc_t(0);
  for (int blk = lane; blk < nblocks; blk += 32) s += partial[(int64_t(blk) * 11 + m) * cn + cl];
  s = warp_allreduce(s);
  if (lane == 0) {
    if (m < 10) {
      gw[int64_t(c0 + cl) * 10 + m] = s;
    } else {
      gb[c0 + cl] = s;
    }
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

// Resident blocks per SM of a kernel at kThreads (cached per kernel; a query, no stream work, so
// CUDA-graph capture is unaffected). Grid-stride kernels launched with exactly the resident count
// run in one wave: no tail of late blocks.
template <auto Kernel>
int resident_blocks() {
  static int cached = 0;
  if (cached == 0) {
    int n = 0;
    FDR_CUDA_CHECK(cudaOccupancyMaxActiveBlocksPerMultiprocessor(&n, Kernel, kThreads, 0));
    cached = std::max(1, n);
  }
  return cached;
}

bool aligned_to(const void* p, size_t bytes) { return reinterpret_cast<uintptr_t>(p) % bytes == 0; }

int log2_int(int x) {
  int l = 0;
  while ((1 << l) < x) ++l;
  return l;
}

}  // namespace

// The device entries of cost_volume_preact (common/cost_volume_kernels.h): cost_volume_first_layer calls them too.
Tensor cost_volume_preact_cuda(const Tensor& feat1_in, const Tensor& feat2_in, const Tensor& xyz1_in,
                                   const Tensor& xyz2_in, const Tensor& idx_in, const Tensor& w_in,
                                   const Tensor& bias_in) {
  check_cost_volume_args(feat1_in, feat2_in, xyz1_in, xyz2_in, idx_in, w_in, &bias_in);
  DeviceGuard guard(feat1_in);
  const int64_t B = feat1_in.size(0), N = feat1_in.size(1), C = feat1_in.size(2), M = feat2_in.size(1);
  const int64_t K = idx_in.size(2);
  check_fits_int32(N, "feat1: N");
  check_fits_int32(K, "idx: K");
  check_fits_int32(C, "feat1: C");
  Tensor out = empty({B, N, K, C}, options(feat1_in));
  if (out.numel() == 0) return out;
  const Tensor f1 = contig(feat1_in), f2 = contig(feat2_in), x1 = contig(xyz1_in),
                   x2 = contig(xyz2_in), idx = contig(idx_in), bias = contig(bias_in);
  // geo_weight is read with its strides: cost_volume_linear passes a column slice of the Linear
  // weight, and a copy would be one more launch per call (the kernel reads it once per thread).
  const Tensor& w = w_in;
  const int64_t rows = B * N * K;
  const int dev = f1.get_device();
  const cudaStream_t stream = current_stream(feat1_in);
  FDR_DISPATCH_FLOATING(f1.scalar_type(), "cost_volume_preact_cuda", [&] {
    using acc_t = acc_type_t<scalar_t>;
    constexpr int kVec = sizeof(scalar_t) == 8 ? 2 : 4;  // 16 bytes (float, double) or 8 (half, bf16)
    constexpr size_t kVecBytes = kVec * sizeof(scalar_t);
    const bool vec = C % kVec == 0 && aligned_to(f1.data_ptr(), kVecBytes) && aligned_to(f2.data_ptr(), kVecBytes) &&
                     aligned_to(out.data_ptr(), kVecBytes);
    const int V = vec ? kVec : 1;
    const int log2_tpr = log2_int(pow2_at_least(C / V, 1, kThreads));
    const int64_t ntiles = ceil_div<int64_t>(rows, kTile);
    auto launch = [&](auto kernel, int resident) {
      const int64_t cap = int64_t(sm_count(dev)) * resident;
      const unsigned blocks = unsigned(std::max<int64_t>(1, std::min(ntiles, cap)));
      kernel<<<blocks, kThreads, 0, stream>>>(f1.mutable_data_ptr<scalar_t>(), f2.mutable_data_ptr<scalar_t>(),
          x1.mutable_data_ptr<scalar_t>(),
                                              x2.mutable_data_ptr<scalar_t>(), idx.mutable_data_ptr<int64_t>(),
                                                  w.mutable_data_ptr<scalar_t>(),
                                              bias.mutable_data_ptr<scalar_t>(), out.mutable_data_ptr<scalar_t>(),
                                                  rows, int(N),
                                              int(M), int(K), int(C), log2_tpr, w.stride(0), w.stride(1));
      FDR_CUDA_KERNEL_LAUNCH_CHECK();
    };
    if (vec) {
      launch(cv_forward_kernel<scalar_t, acc_t, kVec>, resident_blocks<cv_forward_kernel<scalar_t, acc_t, kVec>>());
    } else {
      launch(cv_forward_kernel<scalar_t, acc_t, 1>, resident_blocks<cv_forward_kernel<scalar_t, acc_t, 1>>());
    }
  });
  return out;
}

// Runs the backward over channel slices of CH = TPR * CPT * V channels (one slice unless C > CH).
template <typename scalar_t, typename acc_t, int V, int TPR, int CPT>
void launch_backward(int dev, cudaStream_t stream, const scalar_t* g, const scalar_t* x1, const scalar_t* x2,
                     const int64_t* idx, const scalar_t* w, acc_t* gf1, acc_t* gf2a, acc_t* gx1, acc_t* gx2a,
                     acc_t* contrib, int64_t* dest, const TensorOptions& opts, acc_t* gw, acc_t* gb, int64_t BN,
                     int N, int M, int K, int C, int64_t w_s0, int64_t w_s1) {
  constexpr int CH = TPR * CPT * V;
  constexpr auto kernel = cv_backward_kernel<scalar_t, acc_t, V, TPR, CPT>;
  const int64_t cap = int64_t(sm_count(dev)) * resident_blocks<kernel>();
  const unsigned blocks = unsigned(std::max<int64_t>(1, std::min(ceil_div<int64_t>(BN, kWarps), cap)));
  Tensor partial = empty({int64_t(blocks), 11, std::min(CH, C)}, opts);
  for (int c0 = 0; c0 < C; c0 += CH) {
    const int cn = std::min(CH, C - c0);
    kernel<<<blocks, kThreads, 0, stream>>>(g, x1, x2, idx, w, gf1, gf2a, gx1, gx2a, contrib, dest,
                                            partial.mutable_data_ptr<acc_t>(), BN, N, M, K, C, c0, cn, c0 > 0, w_s0,
                                                w_s1);
    FDR_CUDA_KERNEL_LAUNCH_CHECK();
    cv_reduce_partials_kernel<acc_t><<<unsigned(ceil_div(11 * cn * 32, 256)), 256, 0, stream>>>(
        partial.mutable_data_ptr<acc_t>(), int(blocks), c0, cn, gw, gb);
    FDR_CUDA_KERNEL_LAUNCH_CHECK();
  }
}

// float4 paths (grad loads, feat2 vector atomics) for float where C % 4 == 0 and grad is 16-byte
// aligned; scalar channels otherwise and for the other dtypes (not the fast path). Slices: 64 / 128
// / 256 channels (float4), 32 / 64 / 128 (scalar), several launches beyond.
template <typename scalar_t, typename acc_t>
void dispatch_backward(int dev, cudaStream_t stream, const scalar_t* g, const scalar_t* x1, const scalar_t* x2,
                       const int64_t* idx, const scalar_t* w, acc_t* gf1, acc_t* gf2a, acc_t* gx1, acc_t* gx2a,
                       acc_t* contrib, int64_t* dest, const TensorOptions& opts, acc_t* gw, acc_t* gb, int64_t BN,
                       int N, int M, int K, int C, int64_t w_s0, int64_t w_s1) {
#define FDR_CV_BWD(V, TPR, CPT)                                                                                \
  launch_backward<scalar_t, acc_t, V, TPR, CPT>(dev, stream, g, x1, x2, idx, w, gf1, gf2a, gx1, gx2a, contrib, \
                                                dest, opts, gw, gb, BN, N, M, K, C, w_s0, w_s1)
  if constexpr (std::is_same<scalar_t, float>::value) {
    if (C > 32 && C % 4 == 0 && aligned_to(g, 16)) {
      if (C <= 64) {
        FDR_CV_BWD(4, 16, 1);
      } else if (C <= 128) {
        FDR_CV_BWD(4, 32, 1);
      } else {
        FDR_CV_BWD(4, 32, 2);
      }
      return;
    }
  }
  if (C <= 32) {
    FDR_CV_BWD(1, 32, 1);
  } else if (C <= 64) {
    FDR_CV_BWD(1, 32, 2);
  } else {
    FDR_CV_BWD(1, 32, 4);
  }
#undef FDR_CV_BWD
}

CostVolumeGrads cost_volume_preact_backward_cuda(
    const Tensor& grad_in, const Tensor& feat1_in, const Tensor& feat2_in, const Tensor& xyz1_in,
    const Tensor& xyz2_in, const Tensor& idx_in, const Tensor& w_in, bool deterministic) {
  check_cost_volume_backward_args(grad_in, feat1_in, feat2_in, xyz1_in, xyz2_in, idx_in, w_in);
  DeviceGuard guard(feat1_in);
  const int64_t B = feat1_in.size(0), N = feat1_in.size(1), C = feat1_in.size(2), M = feat2_in.size(1);
  const int64_t K = idx_in.size(2);
  check_fits_int32(N, "feat1: N");
  check_fits_int32(K, "idx: K");
  check_fits_int32(C, "feat1: C");
  // (No alertNotDeterministic: the stable ABI has none. The autograd backward passes
  // deterministic = torch.are_deterministic_algorithms_enabled(), so under that mode this path never runs.)
  const Tensor grad = contig(grad_in), x1 = contig(xyz1_in), x2 = contig(xyz2_in),
                   idx = contig(idx_in);
  const Tensor& w = w_in;  // read with its strides (see the forward)
  const int64_t BN = B * N, R = B * N * K;
  const auto st = feat1_in.scalar_type();
  CostVolumeGrads out;
  const cudaStream_t stream = current_stream(feat1_in);
  FDR_DISPATCH_FLOATING(st, "cost_volume_backward_cuda", [&] {
    using acc_t = acc_type_t<scalar_t>;
    const auto opts = options(grad).dtype(scalar_type_v<acc_t>);
    Tensor gf1 = empty({B, N, C}, opts), gx1 = empty({B, N, 3}, opts);
    // every entry of gw / gb is written by cv_reduce_partials_kernel when BN > 0 and C > 0
    Tensor gw = BN > 0 ? empty({C, 10}, opts) : zeros({C, 10}, opts);
    Tensor gb = BN > 0 ? empty({C}, opts) : zeros({C}, opts);
    Tensor gf2, gx2, contrib, dest;
    if (deterministic) {
      contrib = empty({R, 3}, opts);
      dest = empty({R}, options(grad).dtype(kLong));
    } else {
      gf2 = zeros({B, M, C}, opts);
      gx2 = zeros({B, M, 3}, opts);
    }
    if (BN > 0 && C > 0) {
      const int dev = grad.get_device();
      const scalar_t *gp = grad.const_data_ptr<scalar_t>(), *x1p = x1.const_data_ptr<scalar_t>(),
          *x2p = x2.const_data_ptr<scalar_t>(),
                     *wp = w.const_data_ptr<scalar_t>();
      const int64_t* ip = idx.const_data_ptr<int64_t>();
      acc_t* gf2a = deterministic ? nullptr : gf2.mutable_data_ptr<acc_t>();
      acc_t* gx2a = deterministic ? nullptr : gx2.mutable_data_ptr<acc_t>();
      acc_t* cp = deterministic ? contrib.mutable_data_ptr<acc_t>() : nullptr;
      int64_t* dp = deterministic ? dest.mutable_data_ptr<int64_t>() : nullptr;
      acc_t *gf1p = gf1.mutable_data_ptr<acc_t>(), *gx1p = gx1.mutable_data_ptr<acc_t>(),
          *gwp = gw.mutable_data_ptr<acc_t>(),
            *gbp = gb.mutable_data_ptr<acc_t>();
      dispatch_backward<scalar_t, acc_t>(dev, stream, gp, x1p, x2p, ip, wp, gf1p, gf2a, gx1p, gx2a, cp, dp, opts,
                                         gwp, gbp, BN, int(N), int(M), int(K), int(C), w.stride(0), w.stride(1));
    } else if (BN > 0) {
      fill_zero(gx1);
    }
    if (deterministic) {
      // grad_out rows are the feat2 contributions; dest (-1 for padding) was written by the kernel.
      const Tensor src = to_dtype(torch::stable::view(grad, {R, C}), opts.dtype());
      if (BN > 0 && C > 0) {
        gf2 = torch::stable::view(deterministic_scatter_add(dest, src, B * M), {B, M, C});
        gx2 = torch::stable::view(deterministic_scatter_add(dest, contrib, B * M), {B, M, 3});
      } else {
        gf2 = zeros({B, M, C}, opts);
        gx2 = zeros({B, M, 3}, opts);
      }
    }
    out = cost_volume_grads_as(st, gf1, gf2, gx1, gx2, gw, gb);
  });
  return out;
}

namespace {

Tensor softmax_aggregate_cuda(const Tensor& scores_in, const Tensor& values_in,
                                  const std::optional<Tensor>& idx_in) {
  check_softmax_aggregate_args(scores_in, values_in, idx_in);
  DeviceGuard guard(scores_in);
  const int64_t B = scores_in.size(0), N = scores_in.size(1), K = scores_in.size(2), C = scores_in.size(3);
  check_fits_int32(K, "scores: K");
  check_fits_int32(C, "scores: C");
  Tensor out = empty({B, N, C}, options(scores_in));
  if (out.numel() == 0) return out;
  const Tensor s = contig(scores_in), v = contig(values_in);
  const Tensor idx = idx_in.has_value() ? contig(*idx_in) : Tensor();
  const int64_t total = B * N * C;
  const unsigned blocks = grid_for(total, kThreads, s.get_device(), 32);
  const cudaStream_t stream = current_stream(scores_in);
  FDR_DISPATCH_FLOATING(s.scalar_type(), "softmax_aggregate_cuda", [&] {
    using acc_t = acc_type_t<scalar_t>;
    softmax_aggregate_kernel<scalar_t, acc_t><<<blocks, kThreads, 0, stream>>>(
        s.mutable_data_ptr<scalar_t>(), v.mutable_data_ptr<scalar_t>(),
            idx.defined() ? idx.mutable_data_ptr<int64_t>() : nullptr,
        out.mutable_data_ptr<scalar_t>(), total, int(K), int(C));
    FDR_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return out;
}

std::tuple<Tensor, Tensor> softmax_aggregate_backward_cuda(const Tensor& grad_in,
                                                                   const Tensor& scores_in,
                                                                   const Tensor& values_in,
                                                                   const std::optional<Tensor>& idx_in) {
  check_softmax_aggregate_args(scores_in, values_in, idx_in);
  DeviceGuard guard(scores_in);
  const int64_t B = scores_in.size(0), N = scores_in.size(1), K = scores_in.size(2), C = scores_in.size(3);
  check_float(grad_in, "grad_out");
  check_same_device(scores_in, "scores", grad_in, "grad_out");
  check_same_dtype(scores_in, "scores", grad_in, "grad_out");
  FDR_CHECK_VALUE(grad_in.dim() == 3 && grad_in.size(0) == B && grad_in.size(1) == N && grad_in.size(2) == C,
                    "grad_out: expected shape [", B, ", ", N, ", ", C, "], got ", describe(grad_in));
  check_fits_int32(K, "scores: K");
  check_fits_int32(C, "scores: C");
  Tensor gs = empty({B, N, K, C}, options(scores_in));
  Tensor gv = empty({B, N, K, C}, options(scores_in));
  if (gs.numel() == 0) return {gs, gv};
  const Tensor s = contig(scores_in), v = contig(values_in), g = contig(grad_in);
  const Tensor idx = idx_in.has_value() ? contig(*idx_in) : Tensor();
  const int64_t total = B * N * C;
  const unsigned blocks = grid_for(total, kThreads, s.get_device(), 32);
  const cudaStream_t stream = current_stream(scores_in);
  FDR_DISPATCH_FLOATING(s.scalar_type(), "softmax_aggregate_bwd_cuda", [&] {
    using acc_t = acc_type_t<scalar_t>;
    softmax_aggregate_backward_kernel<scalar_t, acc_t><<<blocks, kThreads, 0, stream>>>(
        g.mutable_data_ptr<scalar_t>(), s.mutable_data_ptr<scalar_t>(), v.mutable_data_ptr<scalar_t>(),
        idx.defined() ? idx.mutable_data_ptr<int64_t>() : nullptr, gs.mutable_data_ptr<scalar_t>(),
            gv.mutable_data_ptr<scalar_t>(), total,
        int(K), int(C));
    FDR_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {gs, gv};
}

}  // namespace
}  // namespace cuda

STABLE_TORCH_LIBRARY_IMPL(fourdrvo, CUDA, m) {
  m.impl("cost_volume_preact", TORCH_BOX(&cuda::cost_volume_preact_cuda));
  m.impl("_cost_volume_preact_backward", TORCH_BOX(&cuda::cost_volume_preact_backward_cuda));
  m.impl("softmax_aggregate", TORCH_BOX(&cuda::softmax_aggregate_cuda));
  m.impl("_softmax_aggregate_backward", TORCH_BOX(&cuda::softmax_aggregate_backward_cuda));
}

}  // namespace fourdrvo
