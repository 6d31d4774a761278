// furthest_point_sample on CUDA.
//
// Design (why it is fast): the k iterations of FPS are sequential, so the cost per iteration is
// what matters. Each thread keeps its points' coordinates AND running min-distances in registers
// (PPT points per thread, compile-time), so an iteration touches no global memory at all. The
// argmax is a warp-shuffle reduction on a packed 64-bit key (distance bits << 32 | ~index): one
// integer max gives "largest distance, then smallest index", the tie rule that makes CPU and CUDA
// agree. Only the key goes through the shuffles; the winner's coordinates then come from the lane
// that holds it, so no thread reads them back from memory. One barrier per iteration
// (double-buffered slots of the warp winners, which every warp then reduces itself).
//
// A cloud of B=1 would leave all but one SM idle; when B is small and N large, a cloud is split
// over a thread-block cluster (Hopper, sm_90) of up to 16 CTAs: every warp writes its winner into
// every CTA's shared memory (distributed shared memory) and the one barrier of the iteration is the
// cluster's. This also multiplies the register capacity: 16 CTAs x 512 threads x 16 points = 131072
// points without any memory traffic. The barrier of a larger cluster costs more
// (benchmarks/fps_cluster_sweep.py), so a cloud is split over at most 4 CTAs unless its points need
// more registers. Clouds beyond that, or D != 3, take a generic kernel (coordinates from global
// memory, min-distances in a global scratch buffer).
#include <cooperative_groups.h>

#include <cstdlib>
#include <limits>

#include "common/distance.h"
#include "common/fps_checks.h"
#include "cuda/utils.cuh"

namespace cg = cooperative_groups;

namespace fourdrvo {
namespace cuda {
namespace {

// Encoded per-point state: mind >= 0 finite point (its distance to the chosen set), -1 point with a
// non-finite coordinate (loses to every finite point), -2 no point in this register slot.
template <typename acc_t>
struct FpsKey;

template <>
struct FpsKey<float> {
  using Key = unsigned long long;
  static __device__ __forceinline__ Key make(float mind, int idx) {
    if (mind < -1.5f) return 0ull;
    const unsigned hi = mind < 0.f ? 0u : __float_as_uint(mind) + 1u;  // non-negative float bits are monotone
    return (Key(hi) << 32) | Key(0xFFFFFFFFu - unsigned(idx));
  }
  static __device__ __forceinline__ bool greater(Key a, Key b) { return a > b; }
  static __device__ __forceinline__ bool same(Key a, Key b) { return a == b; }
  static __device__ __forceinline__ int index(Key k) { return int(0xFFFFFFFFu - unsigned(k & 0xFFFFFFFFull)); }
  static __device__ __forceinline__ Key shfl_xor(Key k, int m) { return __shfl_xor_sync(0xffffffffu, k, m); }
  static __device__ __forceinline__ Key lowest() { return 0ull; }
};

// float64 distances do not fit a 32-bit half of the key: carry (distance, index) as a pair.
template <>
struct FpsKey<double> {
  struct Key {
    double d;
    int idx;
  };
  static __device__ __forceinline__ Key make(double mind, int idx) { return mind < -1.5 ? lowest() : Key{mind, idx}; }
  static __device__ __forceinline__ bool greater(Key a, Key b) {
    return a.d > b.d || (a.d == b.d && a.idx < b.idx);
  }
  static __device__ __forceinline__ bool same(Key a, Key b) { return a.d == b.d && a.idx == b.idx; }
  static __device__ __forceinline__ int index(Key k) { return k.idx; }
  static __device__ __forceinline__ Key shfl_xor(Key k, int m) {
    return Key{__shfl_xor_sync(0xffffffffu, k.d, m), __shfl_xor_sync(0xffffffffu, k.idx, m)};
  }
  static __device__ __forceinline__ Key lowest() { return Key{-3.0, 0x7fffffff}; }
};

template <typename acc_t, int D>
struct Cand {
  typename FpsKey<acc_t>::Key key;
  acc_t c[D];
};

// The largest key of the warp, in every lane, with its candidate's coordinates. Keys are unique
// (the index is part of them), so only the key travels through the butterfly and the coordinates
// come from the one lane that holds the winner: 2 shuffles per step instead of 5, which matters
// because every warp of the CTA reduces at the same time and shares the SM's shuffle throughput.
template <typename acc_t, int D>
__device__ __forceinline__ void warp_argmax(Cand<acc_t, D>& x) {
  using Ops = FpsKey<acc_t>;
  auto k = x.key;
#pragma unroll
  for (int off = 16; off > 0; off >>= 1) {
    const auto o = Ops::shfl_xor(k, off);
    if (Ops::greater(o, k)) k = o;
  }
  const int src = __ffs(__ballot_sync(0xffffffffu, Ops::same(x.key, k))) - 1;
#pragma unroll
  for (int j = 0; j < D; ++j) x.c[j] = __shfl_sync(0xffffffffu, x.c[j], src);
  x.key = k;
}

constexpr int kRegThreadsMax = 512;
constexpr int kMaxClusterCtas = 16;

template <typename scalar_t, typename acc_t, int PPT>
__global__ void __launch_bounds__(kRegThreadsMax) fps_reg_kernel(const scalar_t* __restrict__ pts,
                                                      const int64_t* __restrict__ lengths,
                                                      const int64_t* __restrict__ start_idx,
                                                      int64_t* __restrict__ out, int N, int k, int csize,
                                                      int per_cta) {
  constexpr int D = 3;
  using Ops = FpsKey<acc_t>;
  using C = Cand<acc_t, D>;
  // The warp winners of one iteration, [rank * warps + warp], double-buffered: each warp writes its
  // own into every CTA of its cluster (into this CTA alone without a cluster).
  __shared__ C slot[2][kMaxClusterCtas * (kRegThreadsMax / 32)];
  int rank = 0;
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  if (csize > 1) rank = int(cg::this_cluster().block_rank());
#endif
  const int64_t b = blockIdx.x / csize;
  int n = lengths ? int(min(max(lengths[b], int64_t(0)), int64_t(N))) : N;
  const int kk = min(k, n);
  int64_t* ob = out + b * k;
  if (rank == 0)
    for (int j = kk + threadIdx.x; j < k; j += blockDim.x) ob[j] = -1;
  if (n == 0) return;  // uniform over the cluster, so no CTA waits at a barrier alone
  int s = start_idx ? int(start_idx[b]) : 0;
  if (s < 0 || s >= n) s = 0;  // memory safety; the CPU path raises for this input
  const scalar_t* P = pts + b * int64_t(N) * D;
  const acc_t inf = std::numeric_limits<acc_t>::infinity();

  acc_t px[PPT][D];
  acc_t mind[PPT];
  const int base = rank * per_cta;
#pragma unroll
  for (int i = 0; i < PPT; ++i) {
    const int local = threadIdx.x + i * blockDim.x;
    const int g = base + local;
    const bool present = local < per_cta && g < n;
    bool fin = true;
#pragma unroll
    for (int j = 0; j < D; ++j) {
      px[i][j] = present ? static_cast<acc_t>(P[int64_t(g) * D + j]) : acc_t(0);
      fin = fin && is_finite_val(px[i][j]);
    }
    mind[i] = !present ? acc_t(-2) : (fin ? inf : acc_t(-1));
  }
  acc_t sel[D];
#pragma unroll
  for (int j = 0; j < D; ++j) sel[j] = static_cast<acc_t>(P[int64_t(s) * D + j]);
  if (rank == 0 && threadIdx.x == 0) ob[0] = s;

  const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5, nwarps = blockDim.x >> 5;
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  // A CTA may write into another's shared memory only once that CTA has started (compute-sanitizer
  // racecheck: "a block that might not have entered yet"); the first iteration's writes need this.
  if (csize > 1) cg::this_cluster().sync();
#endif
  int buf = 0;
  for (int it = 1; it < kk; ++it) {
    // This thread's best point as a plain (distance, slot) pair: strict > keeps the first of
    // equal ones, i.e. the smaller index; the key and coordinates are formed once, after the loop.
    acc_t bestd = acc_t(-3);  // below every state (-2: no point in the slot)
    int besti = 0;
#pragma unroll
    for (int i = 0; i < PPT; ++i) {
      if (mind[i] >= acc_t(0)) {
        acc_t d = sqdist<D>(px[i], sel);
        if (d != d) d = inf;  // distance to a non-finite start point: no information
        mind[i] = d < mind[i] ? d : mind[i];
      }
      if (mind[i] > bestd) {
        bestd = mind[i];
        besti = i;
      }
    }
    C best;
    best.key = Ops::make(bestd, base + int(threadIdx.x) + besti * int(blockDim.x));
#pragma unroll
    for (int j = 0; j < D; ++j) {
      acc_t c = px[0][j];
#pragma unroll
      for (int i = 1; i < PPT; ++i) c = i == besti ? px[i][j] : c;
      best.c[j] = c;
    }
    warp_argmax<acc_t, D>(best);
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
    if (csize > 1) {
      // One cluster barrier per iteration and no CTA barrier: the remote writes before it are
      // visible after it (cluster.sync is a release / acquire), and every CTA then reads its own
      // copy of all the warp winners.
      cg::cluster_group cluster = cg::this_cluster();
      if (lane < csize) cluster.map_shared_rank(&slot[buf][0], lane)[rank * nwarps + warp] = best;
      cluster.sync();
    } else
#endif
    {
      if (lane == 0) slot[buf][warp] = best;
      __syncthreads();
    }
    // Every warp reduces the winners itself: no second barrier, every thread learns the winner.
    best.key = Ops::lowest();
    for (int e = lane; e < csize * nwarps; e += 32) {
      const C o = slot[buf][e];
      if (Ops::greater(o.key, best.key)) best = o;
    }
    warp_argmax<acc_t, D>(best);
#pragma unroll
    for (int j = 0; j < D; ++j) sel[j] = best.c[j];
    if (rank == 0 && threadIdx.x == 0) ob[it] = Ops::index(best.key);
    buf ^= 1;
  }
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  // No CTA may leave while another can still write into its shared memory.
  if (csize > 1) cg::this_cluster().sync();
#endif
}

// Generic fallback: any D, any N. One CTA per cloud; coordinates read from global memory each
// iteration and the min-distances in a scratch buffer (what the register path avoids).
template <typename scalar_t, typename acc_t>
__global__ void __launch_bounds__(1024) fps_generic_kernel(const scalar_t* __restrict__ pts,
                                                           const int64_t* __restrict__ lengths,
                                                           const int64_t* __restrict__ start_idx,
                                                           acc_t* __restrict__ scratch, int64_t* __restrict__ out,
                                                           int N, int D, int k) {
  using Ops = FpsKey<acc_t>;
  using Key = typename Ops::Key;
  __shared__ Key warp_slot[2][32];
  const int64_t b = blockIdx.x;
  const int n = lengths ? int(min(max(lengths[b], int64_t(0)), int64_t(N))) : N;
  const int kk = min(k, n);
  int64_t* ob = out + b * k;
  for (int j = kk + threadIdx.x; j < k; j += blockDim.x) ob[j] = -1;
  if (n == 0) return;
  int s = start_idx ? int(start_idx[b]) : 0;
  if (s < 0 || s >= n) s = 0;
  const scalar_t* P = pts + b * int64_t(N) * D;
  acc_t* mind = scratch + b * int64_t(N);
  const acc_t inf = std::numeric_limits<acc_t>::infinity();
  for (int i = threadIdx.x; i < n; i += blockDim.x) {
    bool fin = true;
    for (int j = 0; j < D; ++j) fin = fin && is_finite_val(static_cast<acc_t>(P[int64_t(i) * D + j]));
    mind[i] = fin ? inf : acc_t(-1);
  }
  if (threadIdx.x == 0) ob[0] = s;
  const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5, nwarps = blockDim.x >> 5;
  int cur = s, buf = 0;
  for (int it = 1; it < kk; ++it) {
    Key best = Ops::lowest();
    for (int i = threadIdx.x; i < n; i += blockDim.x) {
      acc_t m = mind[i];
      if (m >= acc_t(0)) {
        const scalar_t* a = P + int64_t(i) * D;
        const scalar_t* c = P + int64_t(cur) * D;
        acc_t d0 = static_cast<acc_t>(a[0]) - static_cast<acc_t>(c[0]);
        acc_t d = mul_rn(d0, d0);
        for (int j = 1; j < D; ++j) {
          acc_t dj = static_cast<acc_t>(a[j]) - static_cast<acc_t>(c[j]);
          d = add_rn(d, mul_rn(dj, dj));
        }
        if (d != d) d = inf;
        m = d < m ? d : m;
        mind[i] = m;
      }
      const Key key = Ops::make(m, i);
      if (Ops::greater(key, best)) best = key;
    }
#pragma unroll
    for (int off = 16; off > 0; off >>= 1) {
      Key o = Ops::shfl_xor(best, off);
      if (Ops::greater(o, best)) best = o;
    }
    if (lane == 0) warp_slot[buf][warp] = best;
    __syncthreads();
    best = lane < nwarps ? warp_slot[buf][lane] : Ops::lowest();
#pragma unroll
    for (int off = 16; off > 0; off >>= 1) {
      Key o = Ops::shfl_xor(best, off);
      if (Ops::greater(o, best)) best = o;
    }
    cur = Ops::index(best);
    if (threadIdx.x == 0) ob[it] = cur;
    buf ^= 1;
  }
}

struct FpsPlan {
  int csize = 1, threads = 32, ppt = 1, per_cta = 0;
  bool generic = false;
};

constexpr int kMaxPPT = 16;
constexpr int kRegThreads = kRegThreadsMax;

FpsPlan plan_fps(int64_t B, int64_t N, int64_t D, int device) {
  FpsPlan p;
  if (D != 3) {
    p.generic = true;
    return p;
  }
  const bool clusters = cc_major(device) >= 9;
  const int sms = sm_count(device);
  // Split a cloud over up to 4 CTAs while the GPU has idle SMs and each CTA keeps >= 1024 points,
  // and further if the cloud does not fit one CTA's registers.
  if (clusters) {
    while (p.csize < 4 && B * p.csize * 2 <= sms && N / (p.csize * 2) >= 1024) p.csize *= 2;
    while (p.csize < 16 && ceil_div<int64_t>(N, p.csize) > int64_t(kRegThreads) * kMaxPPT) p.csize *= 2;
    // Tuning only (benchmarks/fps_cluster_sweep.py): FOURDRVO_FPS_CLUSTER=1|2|4|8|16 forces the
    // cluster size where the cloud still fits the CTAs' registers.
    if (const char* forced = std::getenv("FOURDRVO_FPS_CLUSTER")) {
      const int c = std::atoi(forced);
      if ((c == 1 || c == 2 || c == 4 || c == 8 || c == 16) &&
          ceil_div<int64_t>(N, c) <= int64_t(kRegThreads) * kMaxPPT)
        p.csize = c;
    }
  }
  p.per_cta = int(ceil_div<int64_t>(N, p.csize));
  if (p.per_cta > kRegThreads * kMaxPPT) {
    p.generic = true;
    return p;
  }
  if (p.per_cta <= kRegThreads) {
    p.threads = pow2_at_least(p.per_cta, 32, kRegThreads);
    p.ppt = 1;
  } else {
    p.threads = kRegThreads;
    p.ppt = pow2_at_least(ceil_div<int64_t>(p.per_cta, kRegThreads), 1, kMaxPPT);
  }
  return p;
}

template <typename scalar_t, typename acc_t, int PPT>
bool launch_reg(const FpsPlan& p, const scalar_t* pts, const int64_t* lp, const int64_t* sp, int64_t* op, int64_t B,
                int N, int k, cudaStream_t stream) {
  auto kernel = fps_reg_kernel<scalar_t, acc_t, PPT>;
  cudaLaunchConfig_t cfg = {};
  cfg.gridDim = dim3(unsigned(B * p.csize));
  cfg.blockDim = dim3(unsigned(p.threads));
  cfg.dynamicSmemBytes = 0;
  cfg.stream = stream;
  cudaLaunchAttribute attr[1];
  cfg.attrs = attr;
  cfg.numAttrs = 0;
  if (p.csize > 1) {
    if (p.csize > 8) {
      FDR_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeNonPortableClusterSizeAllowed, 1));
    }
    attr[0].id = cudaLaunchAttributeClusterDimension;
    attr[0].val.clusterDim.x = unsigned(p.csize);
    attr[0].val.clusterDim.y = 1;
    attr[0].val.clusterDim.z = 1;
    cfg.numAttrs = 1;
    if (p.csize > 8) {
      int clusters = 0;
      if (cudaOccupancyMaxActiveClusters(&clusters, kernel, &cfg) != cudaSuccess || clusters < 1) {
        (void)cudaGetLastError();  // clear the sticky-free error of the query and fall back
        return false;
      }
    }
  }
  FDR_CUDA_CHECK(cudaLaunchKernelEx(&cfg, kernel, pts, lp, sp, op, N, k, p.csize, p.per_cta));
  return true;
}

Tensor fps_cuda(const Tensor& points_in, int64_t k, const std::optional<Tensor>& lengths,
                    const std::optional<Tensor>& start_idx) {
  check_fps_args(points_in, k, lengths, start_idx);
  DeviceGuard guard(points_in);
  const Tensor points = contig(points_in);
  const int64_t B = points.size(0), N = points.size(1), D = points.size(2);
  Tensor out = empty_k_output({B, k}, options(points).dtype(kLong), k);
  if (B == 0) return out;
  Tensor lc = lengths.has_value() ? contig(*lengths) : Tensor();
  Tensor sc = start_idx.has_value() ? contig(*start_idx) : Tensor();
  const int64_t* lp = lc.defined() ? lc.const_data_ptr<int64_t>() : nullptr;
  const int64_t* sp = sc.defined() ? sc.const_data_ptr<int64_t>() : nullptr;
  int64_t* op = out.mutable_data_ptr<int64_t>();
  const cudaStream_t stream = current_stream(points_in);
  FpsPlan plan = plan_fps(B, N, D, points.get_device());
  FDR_DISPATCH_FLOATING(points.scalar_type(), "furthest_point_sample_cuda", [&] {
    using acc_t = std::conditional_t<std::is_same<scalar_t, double>::value, double, float>;
    const scalar_t* pp = points.const_data_ptr<scalar_t>();
    bool done = false;
    if (!plan.generic && N > 0) {
      switch (plan.ppt) {
        case 1: done = launch_reg<scalar_t, acc_t, 1>(plan, pp, lp, sp, op, B, int(N), int(k), stream); break;
        case 2: done = launch_reg<scalar_t, acc_t, 2>(plan, pp, lp, sp, op, B, int(N), int(k), stream); break;
        case 4: done = launch_reg<scalar_t, acc_t, 4>(plan, pp, lp, sp, op, B, int(N), int(k), stream); break;
        case 8: done = launch_reg<scalar_t, acc_t, 8>(plan, pp, lp, sp, op, B, int(N), int(k), stream); break;
        default: done = launch_reg<scalar_t, acc_t, 16>(plan, pp, lp, sp, op, B, int(N), int(k), stream); break;
      }
    }
    if (!done) {
      Tensor scratch = empty({B, std::max<int64_t>(N, 1)}, options(points).dtype(
                                                                       scalar_type_v<acc_t>));
      fps_generic_kernel<scalar_t, acc_t><<<unsigned(B), 1024, 0, stream>>>(
          pp, lp, sp, scratch.mutable_data_ptr<acc_t>(), op, int(N), int(D), int(k));
      FDR_CUDA_KERNEL_LAUNCH_CHECK();
    }
  });
  return out;
}

}  // namespace
}  // namespace cuda

STABLE_TORCH_LIBRARY_IMPL(fourdrvo, CUDA, m) {
  m.impl("furthest_point_sample", TORCH_BOX(&cuda::fps_cuda));
}

}  // namespace fourdrvo
