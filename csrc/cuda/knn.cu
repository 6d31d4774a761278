// knn and its backward on CUDA.
//
// Forward, two exact searches:
//  * brute force: one thread per query, the queries of a block share each tile of TR reference
//    points that the block stages through shared memory (coalesced loads, every point then read by
//    all threads from shared memory as a broadcast). For k <= 32 the sorted top-k lives in
//    registers (compile-time K, common/topk.h); for larger k a generic kernel keeps it in global
//    memory. Reference points are visited in ascending index with a strict "closer than the k-th"
//    test, so ties keep the smaller index, as on the CPU.
//  * the grid (D = 3, k <= 32, float32/16/bf16, clouds of at least kGridMinRefs references): one
//    block per cloud buckets its finite references into the uniform grid of common/knn_grid.h (the
//    CPU's rules: cell edge from the box, refined from the occupancy, counting sort), then one
//    thread per query (in input order) runs knn_grid_search, the CPU's ring search, keeping the k
//    smallest (distance, index) pairs in registers whatever order the cells come in (so the brute
//    force's result, ties included).
//    Everything stays on the device: the grid's buffers are sized for the largest grid the rules
//    allow (4 N + 8 cells), so no count comes back to the host.
// No host synchronisation: lengths are read on the device.
//
// Backward: a thread per query accumulates its own grad_query row; grad_ref is a scatter. The default
// path uses atomicAdd (flagged with alertNotDeterministic); under torch.use_deterministic_algorithms
// the contributions are reduced in a fixed order by cuda/deterministic_scatter.

#include <limits>
#include <tuple>

#include "common/distance.h"
#include "common/knn_checks.h"
#include "common/knn_grid.h"
#include "common/topk.h"
#include "cuda/deterministic_scatter.h"
#include "cuda/utils.cuh"

namespace fourdrvo {
namespace cuda {
namespace {

constexpr int kTileRef = 256;
constexpr int kQueriesPerBlock = 128;
constexpr int kMaxRegD = 8;

// Squared distance with D fixed (D > 0) or a run-time d <= kMaxRegD held in a fixed-size register
// array (the guard keeps every index a compile-time constant). Same summation order as the CPU.
template <int D, typename T>
__device__ __forceinline__ T dist_reg(const T* q, const T* r, int d) {
  if constexpr (D > 0) {
    return sqdist<D>(q, r);
  } else {
    T d0 = q[0] - r[0];
    T acc = mul_rn(d0, d0);
#pragma unroll
    for (int j = 1; j < kMaxRegD; ++j) {
      if (j < d) {
        T dj = q[j] - r[j];
        acc = add_rn(acc, mul_rn(dj, dj));
      }
    }
    return acc;
  }
}

// Writes one query's register top-k (the first k of KT slots); an empty slot (index -1) gets +inf.
template <int KT, typename scalar_t, typename acc_t>
__device__ __forceinline__ void store_topk(const acc_t (&bd)[KT], const int (&bi)[KT], int k, scalar_t* dp,
                                           int64_t* ip) {
  const acc_t inf = std::numeric_limits<acc_t>::infinity();
#pragma unroll
  for (int s = 0; s < KT; ++s) {
    if (s < k) {
      ip[s] = bi[s];
      dp[s] = static_cast<scalar_t>(bi[s] >= 0 ? bd[s] : inf);
    }
  }
}

template <typename scalar_t, typename acc_t, int D, int KT>
__global__ void __launch_bounds__(kQueriesPerBlock) knn_reg_kernel(
    const scalar_t* __restrict__ query, const scalar_t* __restrict__ ref, const int64_t* __restrict__ qlen,
    const int64_t* __restrict__ rlen, scalar_t* __restrict__ dout, int64_t* __restrict__ iout, int M, int N,
    int d_rt, int k, int blocks_per_batch) {
  constexpr int DM = D > 0 ? D : kMaxRegD;
  __shared__ acc_t tile[kTileRef * DM];
  const int dd = D > 0 ? D : d_rt;
  const int64_t b = blockIdx.x / blocks_per_batch;
  const int m = (blockIdx.x % blocks_per_batch) * kQueriesPerBlock + threadIdx.x;
  const int nq = qlen ? int(min(max(qlen[b], int64_t(0)), int64_t(M))) : M;
  const int nr = rlen ? int(min(max(rlen[b], int64_t(0)), int64_t(N))) : N;
  const acc_t inf = std::numeric_limits<acc_t>::infinity();

  acc_t q[DM];
  bool valid = m < nq;
#pragma unroll
  for (int j = 0; j < DM; ++j) {
    q[j] = (valid && j < dd) ? static_cast<acc_t>(query[(b * M + m) * int64_t(dd) + j]) : acc_t(0);
    if (j < dd) valid = valid && is_finite_val(q[j]);
  }
  acc_t bd[KT];
  int bi[KT];
#pragma unroll
  for (int s = 0; s < KT; ++s) {
    bd[s] = inf;
    bi[s] = -1;
  }
  const scalar_t* R = ref + b * int64_t(N) * dd;
  for (int t0 = 0; t0 < nr; t0 += kTileRef) {
    const int cnt = min(kTileRef, nr - t0);
    __syncthreads();
    for (int e = threadIdx.x; e < cnt * dd; e += kQueriesPerBlock) {
      tile[(e / dd) * DM + (e % dd)] = static_cast<acc_t>(R[int64_t(t0) * dd + e]);
    }
    __syncthreads();
    if (valid) {
      for (int j = 0; j < cnt; ++j) {
        topk_insert<KT>(bd, bi, dist_reg<D>(q, &tile[j * DM], dd), t0 + j);  // non-finite d is rejected
      }
    }
  }
  if (m >= M) return;
  store_topk<KT>(bd, bi, k, dout + (b * M + m) * int64_t(k), iout + (b * M + m) * int64_t(k));
}

// Any k, any D: the sorted list lives in global memory (acc_t scratch for the distances).
template <typename scalar_t, typename acc_t>
__global__ void __launch_bounds__(kQueriesPerBlock) knn_generic_kernel(
    const scalar_t* __restrict__ query, const scalar_t* __restrict__ ref, const int64_t* __restrict__ qlen,
    const int64_t* __restrict__ rlen, acc_t* __restrict__ dacc, int64_t* __restrict__ iout, int M, int N, int D,
    int k, int blocks_per_batch) {
  const int64_t b = blockIdx.x / blocks_per_batch;
  const int m = (blockIdx.x % blocks_per_batch) * kQueriesPerBlock + threadIdx.x;
  if (m >= M) return;
  const int nq = qlen ? int(min(max(qlen[b], int64_t(0)), int64_t(M))) : M;
  const int nr = rlen ? int(min(max(rlen[b], int64_t(0)), int64_t(N))) : N;
  const acc_t inf = std::numeric_limits<acc_t>::infinity();
  acc_t* bd = dacc + (b * M + m) * int64_t(k);
  int64_t* bi = iout + (b * M + m) * int64_t(k);
  for (int s = 0; s < k; ++s) {
    bd[s] = inf;
    bi[s] = -1;
  }
  const scalar_t* qp = query + (b * M + m) * int64_t(D);
  bool valid = m < nq;
  for (int j = 0; j < D && valid; ++j) valid = is_finite_val(static_cast<acc_t>(qp[j]));
  if (!valid) return;
  const scalar_t* R = ref + b * int64_t(N) * D;
  for (int n = 0; n < nr; ++n) {
    const scalar_t* rp = R + int64_t(n) * D;
    acc_t d0 = static_cast<acc_t>(qp[0]) - static_cast<acc_t>(rp[0]);
    acc_t d = mul_rn(d0, d0);
    for (int j = 1; j < D; ++j) {
      acc_t dj = static_cast<acc_t>(qp[j]) - static_cast<acc_t>(rp[j]);
      d = add_rn(d, mul_rn(dj, dj));
    }
    topk_insert_dyn(bd, bi, int64_t(k), d, int64_t(n));
  }
}

template <typename acc_t, typename scalar_t>
__global__ void finish_generic_kernel(const acc_t* __restrict__ dacc, const int64_t* __restrict__ idx,
                                      scalar_t* __restrict__ dout, int64_t total) {
  const int64_t t = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (t >= total) return;
  dout[t] = static_cast<scalar_t>(idx[t] >= 0 ? dacc[t] : std::numeric_limits<acc_t>::infinity());
}

template <typename scalar_t, typename acc_t, int D>
void launch_reg(int kt, unsigned blocks, cudaStream_t stream, const scalar_t* q, const scalar_t* r,
                const int64_t* ql, const int64_t* rl, scalar_t* d, int64_t* i, int M, int N, int Dr, int k,
                int bpb) {
#define FDR_KNN_CASE(KV)                                                                                  \
  case KV:                                                                                               \
    knn_reg_kernel<scalar_t, acc_t, D, KV><<<blocks, kQueriesPerBlock, 0, stream>>>(q, r, ql, rl, d, i, M, N, \
                                                                                     Dr, k, bpb);         \
    break;
  switch (kt) {
    FDR_KNN_CASE(1)
    FDR_KNN_CASE(2)
    FDR_KNN_CASE(3)
    FDR_KNN_CASE(4)
    FDR_KNN_CASE(8)
    FDR_KNN_CASE(16)
    FDR_KNN_CASE(32)
  }
#undef FDR_KNN_CASE
  FDR_CUDA_KERNEL_LAUNCH_CHECK();
}

int register_k(int64_t k) {
  for (int kt : {1, 2, 3, 4, 8, 16, 32})
    if (k <= kt) return kt;
  return 0;
}

// ---- the grid -----------------------------------------------------------------------------------

// References per cloud from which the grid search is taken (and k * 8 <= N, as on the CPU): below
// it the brute force's shared-memory scan is cheaper than building and searching a grid. Set above
// where the two met on Gaussian clouds (the grid's harder case: a dense core, sparse outskirts;
// docs/benchmarks/nvidia-h100.md, "KNN"): the grid's time barely grows with N there, the brute
// force's grows as N^2.
constexpr int64_t kGridMinRefs = 6144;
// ... and up to the cloud size whose grid (4 N + 8 cells) still has int32 cell offsets.
constexpr int64_t kGridMaxRefs = (int64_t(INT32_MAX) - 8) / 4;
constexpr int64_t kGridMaxKShare = 8;
constexpr int kGridBuildThreads = 1024;
// Per-cloud geometry in the geom buffer: lo[3], h, inv_h, slack (doubles), then dims[3] and the
// finite count nf (int32, in the meta buffer).
constexpr int kGeomDoubles = 6;
constexpr int kMetaInts = 4;

template <typename T, typename Op>
__device__ T block_allreduce(T v, Op op, T* slots /* [32] */) {
#pragma unroll
  for (int off = 16; off > 0; off >>= 1) v = op(v, __shfl_xor_sync(0xffffffffu, v, off));
  const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5, nwarps = (blockDim.x + 31) >> 5;
  if (lane == 0) slots[warp] = v;
  __syncthreads();
  T r = slots[0];
  for (int w = 1; w < nwarps; ++w) r = op(r, slots[w]);
  __syncthreads();  // the slots are free again
  return r;
}

// Exclusive prefix sum of a[0, n) in place (one block); returns the total.
__device__ int block_exclusive_scan(int* a, int n, int* slots /* [32] */) {
  const int per = (n + int(blockDim.x) - 1) / int(blockDim.x);
  const int b0 = min(n, int(threadIdx.x) * per), b1 = min(n, b0 + per);
  int local = 0;
  for (int i = b0; i < b1; ++i) local += a[i];
  // inclusive scan of the per-thread sums: within the warp, then over the warp totals
  const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5, nwarps = (blockDim.x + 31) >> 5;
  int incl = local;
#pragma unroll
  for (int off = 1; off < 32; off <<= 1) {
    const int o = __shfl_up_sync(0xffffffffu, incl, off);
    if (lane >= off) incl += o;
  }
  if (lane == 31) slots[warp] = incl;
  __syncthreads();
  int before = 0, total = 0;
  for (int w = 0; w < nwarps; ++w) {
    if (w < warp) before += slots[w];
    total += slots[w];
  }
  int run = before + incl - local;
  for (int i = b0; i < b1; ++i) {
    const int c = a[i];
    a[i] = run;
    run += c;
  }
  __syncthreads();
  return total;
}

// One block per cloud: the grid of its finite references [0, nr). cell_start [B, C + 1], cursor
// [B, C], cid [B, N] (each reference's cell, -1 if not finite), pts [B, N] float4 (x, y, z, index
// bits) sorted by cell.
template <typename scalar_t>
__global__ void __launch_bounds__(kGridBuildThreads) knn_grid_build_kernel(
    const scalar_t* __restrict__ ref, const int64_t* __restrict__ rlen, int N, int C, double* __restrict__ geom,
    int* __restrict__ meta, int* __restrict__ cell_start, int* __restrict__ cursor, int* __restrict__ cid,
    float4* __restrict__ pts) {
  __shared__ float fslots[32];
  __shared__ int islots[32];
  __shared__ unsigned long long uslots[32];
  const int64_t b = blockIdx.x;
  const int nr = rlen ? int(min(max(rlen[b], int64_t(0)), int64_t(N))) : N;
  const scalar_t* R = ref + b * int64_t(N) * 3;
  int* cs = cell_start + b * int64_t(C + 1);
  int* cur = cursor + b * int64_t(C);
  int* ci = cid + b * int64_t(N);
  float4* P = pts + b * int64_t(N);
  const float inf = std::numeric_limits<float>::infinity();

  float lo[3] = {inf, inf, inf}, hi[3] = {-inf, -inf, -inf};
  int count = 0;
  for (int n = threadIdx.x; n < nr; n += blockDim.x) {
    float p[3];
    bool fin = true;
#pragma unroll
    for (int j = 0; j < 3; ++j) {
      p[j] = static_cast<float>(R[int64_t(n) * 3 + j]);
      fin = fin && is_finite_val(p[j]);
    }
    if (!fin) continue;
    ++count;
#pragma unroll
    for (int j = 0; j < 3; ++j) {
      lo[j] = fminf(lo[j], p[j]);
      hi[j] = fmaxf(hi[j], p[j]);
    }
  }
  auto fmin_op = [](float a, float c) { return fminf(a, c); };
  auto fmax_op = [](float a, float c) { return fmaxf(a, c); };
  auto isum = [](int a, int c) { return a + c; };
  for (int j = 0; j < 3; ++j) {
    lo[j] = block_allreduce(lo[j], fmin_op, fslots);
    hi[j] = block_allreduce(hi[j], fmax_op, fslots);
  }
  const int nf = block_allreduce(count, isum, islots);

  // Every thread derives the same geometry from the reduced box (no broadcast needed).
  KnnGridGeom g;
  double ext[3] = {0, 0, 0};
  if (nf > 0) {
    for (int j = 0; j < 3; ++j) {
      g.lo[j] = double(lo[j]);
      ext[j] = double(hi[j]) - double(lo[j]);
    }
    double h = knn_grid_initial_edge(ext, nf);
    for (int pass = 0;; ++pass) {
      g.set_edge(h, ext, nf);
      const int ncell = int(g.cells());
      for (int c = threadIdx.x; c <= ncell; c += blockDim.x) cs[c] = 0;
      __syncthreads();
      for (int n = threadIdx.x; n < nr; n += blockDim.x) {
        double p[3];
        bool fin = true;
#pragma unroll
        for (int j = 0; j < 3; ++j) {
          const float v = static_cast<float>(R[int64_t(n) * 3 + j]);
          fin = fin && is_finite_val(v);
          p[j] = double(v);
        }
        const int c = fin ? int(g.cell_id(p[0], p[1], p[2])) : -1;
        ci[n] = c;
        if (c >= 0) atomicAdd(&cs[c + 1], 1);
      }
      __syncthreads();
      unsigned long long sq = 0;
      for (int c = threadIdx.x; c < ncell; c += blockDim.x) {
        const unsigned long long v = unsigned(cs[c + 1]);
        sq += v * v;
      }
      sq = block_allreduce(sq, [](unsigned long long a, unsigned long long c) { return a + c; }, uslots);
      const double occ = double(sq) / double(nf);
      h = g.h;
      if (knn_grid_refine(pass, occ, ncell, nf, h)) break;
      __syncthreads();
    }
  } else {
    if (threadIdx.x < 2) cs[threadIdx.x] = 0;
  }
  const int ncell = int(g.cells());
  if (nf > 0) {
    block_exclusive_scan(cs + 1, ncell, islots);  // cs[c + 1] = start of cell c ...
    if (threadIdx.x == 0) cs[0] = 0;
    __syncthreads();
    for (int c = threadIdx.x; c < ncell; c += blockDim.x) cur[c] = cs[c + 1];
    __syncthreads();
    for (int n = threadIdx.x; n < nr; n += blockDim.x) {
      const int c = ci[n];
      if (c < 0) continue;
      const int s = atomicAdd(&cur[c], 1);
      P[s] = make_float4(static_cast<float>(R[int64_t(n) * 3]), static_cast<float>(R[int64_t(n) * 3 + 1]),
                         static_cast<float>(R[int64_t(n) * 3 + 2]), __int_as_float(n));
    }
    __syncthreads();
    // ... and after the scatter cur[c] is its end, i.e. the start of cell c + 1: the layout
    // knn_grid_search reads is cs[c] = start, cs[c + 1] = end.
    for (int c = threadIdx.x; c < ncell; c += blockDim.x) cs[c + 1] = cur[c];
  }
  if (threadIdx.x == 0) {
    double* gp = geom + b * kGeomDoubles;
    for (int j = 0; j < 3; ++j) gp[j] = g.lo[j];
    gp[3] = g.h;
    gp[4] = g.inv_h;
    gp[5] = g.slack;
    int* mp = meta + b * kMetaInts;
    for (int j = 0; j < 3; ++j) mp[j] = int(g.dims[j]);
    mp[3] = nf;
  }
}

template <typename scalar_t, int KT>
__global__ void __launch_bounds__(kQueriesPerBlock) knn_grid_query_kernel(
    const scalar_t* __restrict__ query, const int64_t* __restrict__ qlen, const double* __restrict__ geom,
    const int* __restrict__ meta, const int* __restrict__ cell_start, const float4* __restrict__ pts,
    scalar_t* __restrict__ dout, int64_t* __restrict__ iout, int M, int N, int C, int k, int blocks_per_batch) {
  const int64_t b = blockIdx.x / blocks_per_batch;
  const int m = (blockIdx.x % blocks_per_batch) * kQueriesPerBlock + threadIdx.x;
  if (m >= M) return;  // no barrier in this kernel
  const int nq = qlen ? int(min(max(qlen[b], int64_t(0)), int64_t(M))) : M;
  const float inf = std::numeric_limits<float>::infinity();
  float q[3];
  bool valid = m < nq;
#pragma unroll
  for (int j = 0; j < 3; ++j) {
    q[j] = valid ? static_cast<float>(query[(b * M + m) * 3 + j]) : 0.f;
    valid = valid && is_finite_val(q[j]);
  }
  float bd[KT];
  int bi[KT];
#pragma unroll
  for (int s = 0; s < KT; ++s) {
    bd[s] = inf;
    bi[s] = -1;
  }
  const int* mp = meta + b * kMetaInts;
  if (valid && mp[3] > 0) {
    KnnGridGeom g;
    const double* gp = geom + b * kGeomDoubles;
    for (int j = 0; j < 3; ++j) {
      g.lo[j] = gp[j];
      g.dims[j] = mp[j];
    }
    g.h = gp[3];
    g.inv_h = gp[4];
    g.slack = gp[5];
    const float4* P = pts + b * int64_t(N);
    knn_grid_search<float>(g, cell_start + b * int64_t(C + 1), q, [&] { return bd[KT - 1]; },
                           [&](int64_t s0, int64_t s1) {
                             for (int s = int(s0); s < int(s1); ++s) {
                               const float4 p = P[s];
                               const float pp[3] = {p.x, p.y, p.z};
                               const float d = sqdist<3>(q, pp);
                               if (d <= bd[KT - 1]) topk_insert_any_order<KT>(bd, bi, d, __float_as_int(p.w));
                             }
                           });
  }
  store_topk<KT>(bd, bi, k, dout + (b * M + m) * int64_t(k), iout + (b * M + m) * int64_t(k));
}

template <typename scalar_t>
void launch_grid(int kt, int64_t B, int M, int N, int k, cudaStream_t stream, const Tensor& query, const Tensor& ref,
                 const int64_t* qlp, const int64_t* rlp, Tensor& dist, Tensor& idx) {
  const int C = int(knn_grid_max_cells(N));
  Tensor geom = empty({B, kGeomDoubles}, options(query).dtype(kDouble));
  Tensor meta = empty({B, kMetaInts}, options(query).dtype(kInt));
  Tensor cell_start = empty({B, int64_t(C) + 1}, options(query).dtype(kInt));
  Tensor cursor = empty({B, int64_t(C)}, options(query).dtype(kInt));
  Tensor cid = empty({B, int64_t(N)}, options(query).dtype(kInt));
  Tensor pts = empty({B, int64_t(N), 4}, options(query).dtype(kFloat));
  knn_grid_build_kernel<scalar_t><<<unsigned(B), kGridBuildThreads, 0, stream>>>(
      ref.const_data_ptr<scalar_t>(), rlp, N, C, geom.mutable_data_ptr<double>(), meta.mutable_data_ptr<int>(),
      cell_start.mutable_data_ptr<int>(), cursor.mutable_data_ptr<int>(), cid.mutable_data_ptr<int>(),
      reinterpret_cast<float4*>(pts.mutable_data_ptr<float>()));
  FDR_CUDA_KERNEL_LAUNCH_CHECK();
  const int bpb = int(ceil_div<int64_t>(M, kQueriesPerBlock));
  const unsigned blocks = unsigned(B * bpb);
  const scalar_t* qp = query.const_data_ptr<scalar_t>();
  const double* gp = geom.const_data_ptr<double>();
  const int* mp = meta.const_data_ptr<int>();
  const int* cp = cell_start.const_data_ptr<int>();
  const float4* pp = reinterpret_cast<const float4*>(pts.const_data_ptr<float>());
  scalar_t* dp = dist.mutable_data_ptr<scalar_t>();
  int64_t* ip = idx.mutable_data_ptr<int64_t>();
#define FDR_KNN_GRID_CASE(KV)                                                                             \
  case KV:                                                                                               \
    knn_grid_query_kernel<scalar_t, KV><<<blocks, kQueriesPerBlock, 0, stream>>>(qp, qlp, gp, mp, cp, pp, dp, ip, \
                                                                                 M, N, C, k, bpb);        \
    break;
  switch (kt) {
    FDR_KNN_GRID_CASE(1)
    FDR_KNN_GRID_CASE(2)
    FDR_KNN_GRID_CASE(3)
    FDR_KNN_GRID_CASE(4)
    FDR_KNN_GRID_CASE(8)
    FDR_KNN_GRID_CASE(16)
    FDR_KNN_GRID_CASE(32)
  }
#undef FDR_KNN_GRID_CASE
  FDR_CUDA_KERNEL_LAUNCH_CHECK();
}

std::tuple<Tensor, Tensor> knn_cuda(const Tensor& query_in, const Tensor& ref_in, int64_t k,
                                            const std::optional<Tensor>& qlen,
                                            const std::optional<Tensor>& rlen) {
  check_knn_args(query_in, ref_in, k, qlen, rlen);
  DeviceGuard guard(query_in);
  const Tensor query = contig(query_in);
  const Tensor ref = contig(ref_in);
  const int64_t B = query.size(0), M = query.size(1), N = ref.size(1), D = query.size(2);
  Tensor dist = empty_k_output({B, M, k}, options(query), k);
  Tensor idx = empty_k_output({B, M, k}, options(query).dtype(kLong), k);
  if (B == 0 || M == 0) return {dist, idx};
  Tensor ql = qlen.has_value() ? contig(*qlen) : Tensor();
  Tensor rl = rlen.has_value() ? contig(*rlen) : Tensor();
  const int64_t* qlp = ql.defined() ? ql.const_data_ptr<int64_t>() : nullptr;
  const int64_t* rlp = rl.defined() ? rl.const_data_ptr<int64_t>() : nullptr;
  const int bpb = int(ceil_div<int64_t>(M, kQueriesPerBlock));
  const unsigned blocks = unsigned(B * bpb);
  const cudaStream_t stream = current_stream(query_in);
  const int kt = register_k(k);
  FDR_DISPATCH_FLOATING(query.scalar_type(), "knn_cuda", [&] {
    using acc_t = std::conditional_t<std::is_same<scalar_t, double>::value, double, float>;
    const scalar_t* qp = query.const_data_ptr<scalar_t>();
    const scalar_t* rp = ref.const_data_ptr<scalar_t>();
    const bool grid = D == 3 && kt > 0 && !std::is_same<scalar_t, double>::value && N >= kGridMinRefs &&
                      N <= kGridMaxRefs && k * kGridMaxKShare <= N;
    if (grid) {
      if constexpr (!std::is_same<scalar_t, double>::value)
        launch_grid<scalar_t>(kt, B, int(M), int(N), int(k), stream, query, ref, qlp, rlp, dist, idx);
    } else if (kt > 0 && D <= kMaxRegD && D >= 1) {
      if (D == 3) {
        launch_reg<scalar_t, acc_t, 3>(kt, blocks, stream, qp, rp, qlp, rlp, dist.mutable_data_ptr<scalar_t>(),
                                       idx.mutable_data_ptr<int64_t>(), int(M), int(N), int(D), int(k), bpb);
      } else {
        launch_reg<scalar_t, acc_t, 0>(kt, blocks, stream, qp, rp, qlp, rlp, dist.mutable_data_ptr<scalar_t>(),
                                       idx.mutable_data_ptr<int64_t>(), int(M), int(N), int(D), int(k), bpb);
      }
    } else {
      Tensor dacc = empty_k_output({B, M, k}, options(query).dtype(scalar_type_v<acc_t>), k);
      knn_generic_kernel<scalar_t, acc_t><<<blocks, kQueriesPerBlock, 0, stream>>>(
          qp, rp, qlp, rlp, dacc.mutable_data_ptr<acc_t>(), idx.mutable_data_ptr<int64_t>(), int(M), int(N), int(D),
              int(k), bpb);
      FDR_CUDA_KERNEL_LAUNCH_CHECK();
      const int64_t total = B * M * k;
      finish_generic_kernel<acc_t, scalar_t><<<unsigned(ceil_div<int64_t>(total, 256)), 256, 0, stream>>>(
          dacc.mutable_data_ptr<acc_t>(), idx.mutable_data_ptr<int64_t>(), dist.mutable_data_ptr<scalar_t>(), total);
      FDR_CUDA_KERNEL_LAUNCH_CHECK();
    }
  });
  return {dist, idx};
}

// One thread per query row: its grad_query row is private; grad_ref gets atomics (or, when
// `contrib` is given, the per-slot contributions are written out for the deterministic reduction).
template <typename scalar_t, typename acc_t>
__global__ void knn_backward_kernel(const scalar_t* __restrict__ grad, const scalar_t* __restrict__ query,
                                    const scalar_t* __restrict__ ref, const int64_t* __restrict__ idx,
                                    acc_t* __restrict__ gq, acc_t* __restrict__ gr, acc_t* __restrict__ contrib,
                                    int64_t* __restrict__ dest, int64_t B, int64_t M, int64_t N, int D, int k) {
  const int64_t row = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (row >= B * M) return;
  const int64_t b = row / M;
  for (int s = 0; s < k; ++s) {
    const int64_t slot = row * k + s;
    const int64_t n = idx[slot];
    const bool ok = n >= 0 && n < N;
    const acc_t c = ok ? acc_t(2) * static_cast<acc_t>(grad[slot]) : acc_t(0);
    if (contrib) dest[slot] = (ok && c != acc_t(0)) ? b * N + n : -1;
    if (!ok || c == acc_t(0)) {
      if (contrib)
        for (int j = 0; j < D; ++j) contrib[slot * D + j] = acc_t(0);
      continue;
    }
    for (int j = 0; j < D; ++j) {
      const acc_t diff = static_cast<acc_t>(query[row * D + j]) - static_cast<acc_t>(ref[(b * N + n) * D + j]);
      gq[row * D + j] += c * diff;
      if (contrib) {
        contrib[slot * D + j] = -c * diff;
      } else {
        atomicAdd(&gr[(b * N + n) * D + j], -c * diff);
      }
    }
  }
}

std::tuple<Tensor, Tensor> knn_backward_cuda(const Tensor& grad_in, const Tensor& query_in,
                                                     const Tensor& ref_in, const Tensor& idx_in,
                                                     bool deterministic) {
  check_knn_backward_args(grad_in, query_in, ref_in, idx_in);
  DeviceGuard guard(query_in);
  const Tensor grad = contig(grad_in), query = contig(query_in), ref = contig(ref_in),
                   idx = contig(idx_in);
  const int64_t B = query.size(0), M = query.size(1), N = ref.size(1), D = query.size(2), k = idx.size(2);
  // (No alertNotDeterministic: the stable ABI has none. The autograd backward passes
  // deterministic = torch.are_deterministic_algorithms_enabled(), so under that mode this path never runs.)
  Tensor grad_q, grad_r;
  const cudaStream_t stream = current_stream(query_in);
  FDR_DISPATCH_FLOATING(query.scalar_type(), "knn_backward_cuda", [&] {
    using acc_t = std::conditional_t<std::is_same<scalar_t, double>::value, double, float>;
    const auto acc_type = scalar_type_v<acc_t>;
    Tensor gq = zeros({B, M, D}, options(query).dtype(acc_type));
    Tensor gr;
    Tensor contrib, dest;
    if (deterministic) {
      contrib = empty({B * M * k, D}, options(query).dtype(acc_type));
      dest = empty({B * M * k}, options(query).dtype(kLong));
    } else {
      gr = zeros({B, N, D}, options(query).dtype(acc_type));
    }
    const int64_t rows = B * M;
    if (rows > 0) {
      knn_backward_kernel<scalar_t, acc_t><<<unsigned(ceil_div<int64_t>(rows, 128)), 128, 0, stream>>>(
          grad.mutable_data_ptr<scalar_t>(), query.mutable_data_ptr<scalar_t>(), ref.mutable_data_ptr<scalar_t>(),
              idx.mutable_data_ptr<int64_t>(),
          gq.mutable_data_ptr<acc_t>(), deterministic ? nullptr : gr.mutable_data_ptr<acc_t>(),
          deterministic ? contrib.mutable_data_ptr<acc_t>() : nullptr,
              deterministic ? dest.mutable_data_ptr<int64_t>() : nullptr, B,
          M, N, int(D), int(k));
      FDR_CUDA_KERNEL_LAUNCH_CHECK();
    }
    if (deterministic) gr = torch::stable::view(deterministic_scatter_add(dest, contrib, B * N), {B, N, D});
    grad_q = to_dtype(gq, query.scalar_type());
    grad_r = to_dtype(gr, ref.scalar_type());
  });
  return {grad_q, grad_r};
}

}  // namespace
}  // namespace cuda

STABLE_TORCH_LIBRARY_IMPL(fourdrvo, CUDA, m) {
  m.impl("knn", TORCH_BOX(&cuda::knn_cuda));
  m.impl("_knn_backward", TORCH_BOX(&cuda::knn_backward_cuda));
}

}  // namespace fourdrvo
