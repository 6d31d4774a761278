// gather and weighted_gather_sum (and their backward ops) on CUDA.
//
// Layout of every kernel here: a group of G = 2^logG consecutive lanes (G <= 32, so a group never
// straddles a warp) owns one row (an index of gather, an output point of weighted_gather_sum) and
// walks its C channels in vectors of up to 16 bytes. blockIdx.x tiles the rows of one batch element
// and blockIdx.y strides over the batch, so no thread needs a 64-bit division. All offsets are 64-bit.
//
// gather forward is dtype-agnostic: it copies raw 16/8/4/2-byte words (the widest that divides the
// row and the pointers' alignment), reads features through the read-only path (they are reused K
// times and should stay in L2) and writes the output with streaming stores (read once, later).
//
// Backward scatters: default paths use atomics and call alertNotDeterministic. gather's backward
// accumulates small problems (radar size) in shared memory, one block per (batch, channel slab), and
// writes the final dtype itself (one launch, no zero-fill); larger ones add into a float32/float64
// buffer with global atomics (float4 vector atomics on sm_90). Under
// torch.use_deterministic_algorithms(True) the per-source contributions go through
// cuda/deterministic_scatter (stable sort by destination + segmented sum, fixed order).
//
// Index values are never checked here (that would need a host sync): indices outside [0, N) are
// padding (zero rows, no gradient), so a bad index cannot read or write out of bounds.

#include <cstring>
#include <tuple>
#include <type_traits>
#include <vector>

#include "common/gather_checks.h"
#include "common/vec.h"
#include "cuda/deterministic_scatter.h"
#include "cuda/utils.cuh"

namespace fourdrvo {
namespace cuda {
namespace {

constexpr int kThreads = 256;
constexpr int kSmemThreads = 512;
constexpr int kMaxGridY = 65535;
constexpr int64_t kSmemBytes = 48 * 1024;       // no opt-in attribute needed below this
constexpr int64_t kSmemMaxWork = int64_t(1) << 22;  // scattered elements up to which the smem path wins

// Raw words with __ldg / __ldcs / __stcs overloads.
template <int BYTES>
struct RawWord;
template <>
struct RawWord<2> { using type = unsigned short; };
template <>
struct RawWord<4> { using type = unsigned int; };
template <>
struct RawWord<8> { using type = uint2; };
template <>
struct RawWord<16> { using type = uint4; };

// Read-only-path load (data reused by other rows: keep it cached).
template <typename T, int VEC>
__device__ __forceinline__ Pack<T, VEC> load_ro(const T* p) {
  using R = typename RawWord<sizeof(T) * VEC>::type;
  const R r = __ldg(reinterpret_cast<const R*>(p));
  Pack<T, VEC> out;
  memcpy(&out, &r, sizeof(R));
  return out;
}

// Streaming load (read once: evict first, leave L2 to the accumulators and the features).
template <typename T, int VEC>
__device__ __forceinline__ Pack<T, VEC> load_stream(const T* p) {
  using R = typename RawWord<sizeof(T) * VEC>::type;
  const R r = __ldcs(reinterpret_cast<const R*>(p));
  Pack<T, VEC> out;
  memcpy(&out, &r, sizeof(R));
  return out;
}

// p must be 16-byte aligned when A is float and VEC % 4 == 0 (vector atomics on sm_90+).
template <typename A, int VEC>
__device__ __forceinline__ void atomic_add_vec(A* p, const A (&a)[VEC]) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  constexpr bool kVec4 = std::is_same<A, float>::value && VEC % 4 == 0;
#else
  constexpr bool kVec4 = false;
#endif
  if constexpr (kVec4) {
#pragma unroll
    for (int i = 0; i < VEC; i += 4) {
      atomicAdd(reinterpret_cast<float4*>(p + i), make_float4(a[i], a[i + 1], a[i + 2], a[i + 3]));
    }
  } else {
#pragma unroll
    for (int i = 0; i < VEC; ++i) atomicAdd(p + i, a[i]);
  }
}

// Lanes of a group of G (a power of two <= 32, aligned within the warp) sum their values.
template <typename A>
__device__ __forceinline__ A group_sum(A v, int G) {
  for (int off = G >> 1; off > 0; off >>= 1) v += __shfl_xor_sync(0xffffffffu, v, off);
  return v;
}

struct RowLaunch {
  dim3 grid;
  int logG;
};

// G lanes per row: the smallest power of two covering the row's vectors, at most a warp.
RowLaunch row_launch(int64_t rows_per_batch, int64_t B, int64_t nvec) {
  const int G = pow2_at_least(nvec, 1, 32);
  int logG = 0;
  while ((1 << logG) < G) ++logG;
  const int64_t rpb = kThreads >> logG;
  const int64_t gx = ceil_div<int64_t>(rows_per_batch, rpb);
  FDR_CHECK_VALUE(gx < (int64_t(1) << 31), "too many rows per batch element for one launch: ", rows_per_batch);
  return {dim3(unsigned(gx), unsigned(std::min<int64_t>(B, kMaxGridY))), logG};
}

bool aligned(const void* p, int64_t bytes) { return reinterpret_cast<uintptr_t>(p) % uintptr_t(bytes) == 0; }

// ---- gather forward ---------------------------------------------------------------------------------

template <typename R>
__global__ void __launch_bounds__(kThreads) gather_kernel(const R* __restrict__ feat, const int64_t* __restrict__ idx,
                                                          R* __restrict__ out, int64_t B, int64_t L, int64_t N,
                                                          int nvec, int logG) {
  const int G = 1 << logG;
  const int lane = threadIdx.x & (G - 1);
  const int64_t l = int64_t(blockIdx.x) * (kThreads >> logG) + (threadIdx.x >> logG);
  if (l >= L) return;
  for (int64_t b = blockIdx.y; b < B; b += gridDim.y) {
    const int64_t row = b * L + l;
    const int64_t j = __ldg(idx + row);
    R* o = out + row * nvec;
    if (j >= 0 && j < N) {
      const R* f = feat + (b * N + j) * nvec;
      for (int v = lane; v < nvec; v += G) __stcs(o + v, __ldg(f + v));
    } else {
      for (int v = lane; v < nvec; v += G) __stcs(o + v, R{});
    }
  }
}

template <int W>
void launch_gather(const Tensor& features, const Tensor& idx, Tensor& out, int64_t B, int64_t L,
                   int64_t N, int64_t row_bytes, cudaStream_t stream) {
  using R = typename RawWord<W>::type;
  const int64_t nvec = row_bytes / W;
  const RowLaunch rl = row_launch(L, B, nvec);
  gather_kernel<R><<<rl.grid, kThreads, 0, stream>>>(static_cast<const R*>(features.data_ptr()),
                                                     idx.mutable_data_ptr<int64_t>(), static_cast<R*>(out.data_ptr()),
                                                         B,
                                                     L, N, int(nvec), rl.logG);
  FDR_CUDA_KERNEL_LAUNCH_CHECK();
}

Tensor gather_cuda(const Tensor& features_in, const Tensor& idx_in) {
  check_gather_args(features_in, idx_in);
  DeviceGuard guard(features_in);
  const Tensor features = contig(features_in);
  const Tensor idx = contig(idx_in);
  const int64_t B = features.size(0), N = features.size(1), C = features.size(2);
  std::vector<int64_t> shape(idx.sizes().begin(), idx.sizes().end());
  shape.push_back(C);
  Tensor out = empty(shape, options(features));
  if (out.numel() == 0) return out;
  const int64_t L = idx.numel() / B;
  const int64_t row_bytes = C * int64_t(features.element_size());
  check_fits_int32(row_bytes, "features: C * element size");
  int W = 16;  // element sizes are >= 2 bytes, so W = 2 always fits
  while (W > 2 && (row_bytes % W || !aligned(features.data_ptr(), W) || !aligned(out.data_ptr(), W))) W >>= 1;
  const cudaStream_t stream = current_stream(features_in);
  switch (W) {
    case 16: launch_gather<16>(features, idx, out, B, L, N, row_bytes, stream); break;
    case 8: launch_gather<8>(features, idx, out, B, L, N, row_bytes, stream); break;
    case 4: launch_gather<4>(features, idx, out, B, L, N, row_bytes, stream); break;
    default: launch_gather<2>(features, idx, out, B, L, N, row_bytes, stream); break;
  }
  return out;
}

// ---- gather backward --------------------------------------------------------------------------------

// Small problems: one block per (batch, slab of CS channels) accumulates its whole [n, CS] gradient
// block in shared memory, then writes it in the output dtype. Loads are unrolled (U independent
// index + gradient loads in flight per thread before their atomics) because with few blocks the
// kernel is latency-bound.
template <typename scalar_t, typename acc_t>
__global__ void __launch_bounds__(kSmemThreads) gather_backward_smem_kernel(
    const scalar_t* __restrict__ grad, const int64_t* __restrict__ idx, scalar_t* __restrict__ out, int64_t L,
    int64_t n, int64_t C, int logCS, int slabs) {
  extern __shared__ __align__(16) unsigned char smem_raw[];
  acc_t* s = reinterpret_cast<acc_t*>(smem_raw);
  constexpr int U = 8;
  const int CS = 1 << logCS;
  const int64_t b = blockIdx.x / slabs;
  const int64_t c0 = int64_t(blockIdx.x % slabs) * CS;
  const int64_t cells = n << logCS;
  for (int64_t e = threadIdx.x; e < cells; e += blockDim.x) s[e] = acc_t(0);
  __syncthreads();
  const int64_t work = L << logCS;
  const int64_t* ib = idx + b * L;
  const scalar_t* gb = grad + b * L * C;
  for (int64_t e0 = threadIdx.x; e0 < work; e0 += int64_t(U) * blockDim.x) {
    int64_t dst[U];
    acc_t val[U];
#pragma unroll
    for (int u = 0; u < U; ++u) {
      const int64_t e = e0 + int64_t(u) * blockDim.x;
      const int64_t l = e >> logCS;
      const int c = int(e & (CS - 1));
      dst[u] = -1;
      val[u] = acc_t(0);
      if (e < work && c0 + c < C) {
        const int64_t j = __ldg(ib + l);
        val[u] = static_cast<acc_t>(gb[l * C + c0 + c]);
        if (j >= 0 && j < n) dst[u] = (j << logCS) + c;
      }
    }
#pragma unroll
    for (int u = 0; u < U; ++u)
      if (dst[u] >= 0) atomicAdd(&s[dst[u]], val[u]);
  }
  __syncthreads();
  scalar_t* ob = out + b * n * C;
  for (int64_t e = threadIdx.x; e < cells; e += blockDim.x) {
    const int64_t j = e >> logCS;
    const int64_t cc = c0 + (e & (CS - 1));
    if (cc < C) ob[j * C + cc] = static_cast<scalar_t>(s[e]);
  }
}

template <typename scalar_t, typename acc_t, int VEC>
__global__ void __launch_bounds__(kThreads) gather_backward_atomic_kernel(
    const scalar_t* __restrict__ grad, const int64_t* __restrict__ idx, acc_t* __restrict__ out, int64_t B,
    int64_t L, int64_t n, int nvec, int logG) {
  const int G = 1 << logG;
  const int lane = threadIdx.x & (G - 1);
  const int64_t l = int64_t(blockIdx.x) * (kThreads >> logG) + (threadIdx.x >> logG);
  if (l >= L) return;
  const int64_t C = int64_t(nvec) * VEC;
  for (int64_t b = blockIdx.y; b < B; b += gridDim.y) {
    const int64_t row = b * L + l;
    const int64_t j = __ldg(idx + row);
    if (j < 0 || j >= n) continue;
    const scalar_t* g = grad + row * C;
    acc_t* o = out + (b * n + j) * C;
    for (int v = lane; v < nvec; v += G) {
      const Pack<scalar_t, VEC> p = load_stream<scalar_t, VEC>(g + int64_t(v) * VEC);
      acc_t a[VEC];
#pragma unroll
      for (int i = 0; i < VEC; ++i) a[i] = static_cast<acc_t>(p.v[i]);
      atomic_add_vec<acc_t, VEC>(o + int64_t(v) * VEC, a);
    }
  }
}

// dest[b * L + l] = b * n + idx[b, l] for a valid index, else -1 (skipped by the scatter).
__global__ void scatter_dest_kernel(const int64_t* __restrict__ idx, int64_t* __restrict__ dest, int64_t L,
                                    int64_t n, int64_t total) {
  const int64_t t = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (t >= total) return;
  const int64_t j = idx[t];
  dest[t] = (j >= 0 && j < n) ? (t / L) * n + j : -1;
}

Tensor gather_backward_cuda(const Tensor& grad_in, const Tensor& idx_in, int64_t n,
                                bool deterministic) {
  check_gather_backward_args(grad_in, idx_in, n);
  DeviceGuard guard(grad_in);
  const Tensor grad = contig(grad_in);
  const Tensor idx = contig(idx_in);
  const int64_t B = idx.size(0), C = grad.size(-1);
  const auto st = grad.scalar_type();
  // (No alertNotDeterministic: the stable ABI has none. The autograd backward passes
  // deterministic = torch.are_deterministic_algorithms_enabled(), so under that mode this path never runs.)
  if (B == 0 || n == 0 || C == 0 || idx.numel() == 0) return zeros({B, n, C}, options(grad));
  const int64_t L = idx.numel() / B;
  const cudaStream_t stream = current_stream(grad_in);
  Tensor result;
  FDR_DISPATCH_FLOATING(st, "gather_backward_cuda", [&] {
    using acc_t = acc_type_t<scalar_t>;
    const auto acc_st = scalar_type_v<acc_t>;
    if (deterministic) {
      Tensor dest = empty({B * L}, options(idx));
      const int64_t total = B * L;
      scatter_dest_kernel<<<unsigned(ceil_div<int64_t>(total, 256)), 256, 0, stream>>>(
          idx.mutable_data_ptr<int64_t>(), dest.mutable_data_ptr<int64_t>(), L, n, total);
      FDR_CUDA_KERNEL_LAUNCH_CHECK();
      result = to_dtype(torch::stable::view(deterministic_scatter_add(dest, to_dtype(torch::stable::reshape(grad,
          {B * L, C}), acc_st), B * n), {B, n, C}), st);
      return;
    }
    // Shared-memory path: the widest channel slab (<= 32) whose [n, CS] block fits, narrowed while
    // that leaves SMs idle, but never below 4 channels (16-byte row segments).
    const int cpow = pow2_at_least(C, 1, 32);
    int CS = cpow;
    while (CS > 1 && n * CS * int64_t(sizeof(acc_t)) > kSmemBytes) CS >>= 1;
    const int64_t sms = sm_count(grad.device().index());
    while (CS > 4 && B * ceil_div<int64_t>(C, CS) < sms) CS >>= 1;
    const bool smem_ok = n * CS * int64_t(sizeof(acc_t)) <= kSmemBytes && CS >= std::min(cpow, 4) &&
                         B * L * C <= kSmemMaxWork;
    if (smem_ok) {
      int logCS = 0;
      while ((1 << logCS) < CS) ++logCS;
      const int slabs = int(ceil_div<int64_t>(C, CS));
      Tensor out = empty({B, n, C}, options(grad));
      gather_backward_smem_kernel<scalar_t, acc_t>
          <<<unsigned(B * slabs), kSmemThreads, size_t(n * CS * int64_t(sizeof(acc_t))), stream>>>(
              grad.mutable_data_ptr<scalar_t>(), idx.mutable_data_ptr<int64_t>(), out.mutable_data_ptr<scalar_t>(), L,
                  n, C, logCS, slabs);
      FDR_CUDA_KERNEL_LAUNCH_CHECK();
      result = out;
      return;
    }
    Tensor acc = zeros({B, n, C}, options(grad).dtype(acc_st));
    constexpr int VEC = 16 / int(sizeof(scalar_t));
    if (C % VEC == 0 && aligned(grad.data_ptr(), 16)) {
      const RowLaunch rl = row_launch(L, B, C / VEC);
      gather_backward_atomic_kernel<scalar_t, acc_t, VEC><<<rl.grid, kThreads, 0, stream>>>(
          grad.mutable_data_ptr<scalar_t>(), idx.mutable_data_ptr<int64_t>(), acc.mutable_data_ptr<acc_t>(), B, L, n,
              int(C / VEC), rl.logG);
    } else {
      const RowLaunch rl = row_launch(L, B, C);
      gather_backward_atomic_kernel<scalar_t, acc_t, 1><<<rl.grid, kThreads, 0, stream>>>(
          grad.mutable_data_ptr<scalar_t>(), idx.mutable_data_ptr<int64_t>(), acc.mutable_data_ptr<acc_t>(), B, L, n,
              int(C), rl.logG);
    }
    FDR_CUDA_KERNEL_LAUNCH_CHECK();
    result = to_dtype(acc, st);
  });
  return result;
}

// ---- weighted_gather_sum forward --------------------------------------------------------------------

// A padding slot is skipped by a select, not a branch, so the loads of the K slots are independent
// and can all be in flight at once (the row read for padding is row 0 of the batch: in bounds).
template <typename scalar_t, typename acc_t, int VEC, bool PER_CH>
__global__ void __launch_bounds__(kThreads) wgs_forward_kernel(const scalar_t* __restrict__ feat,
                                                               const int64_t* __restrict__ idx,
                                                               const scalar_t* __restrict__ w,
                                                               scalar_t* __restrict__ out, int64_t B, int64_t M,
                                                               int64_t N, int K, int nvec, int logG) {
  const int G = 1 << logG;
  const int lane = threadIdx.x & (G - 1);
  const int64_t m = int64_t(blockIdx.x) * (kThreads >> logG) + (threadIdx.x >> logG);
  if (m >= M) return;
  for (int64_t b = blockIdx.y; b < B; b += gridDim.y) {
    const int64_t row = b * M + m;
    const int64_t* ir = idx + row * K;
    const scalar_t* fb = feat + b * N * nvec * VEC;
    for (int v = lane; v < nvec; v += G) {
      acc_t a[VEC];
#pragma unroll
      for (int i = 0; i < VEC; ++i) a[i] = acc_t(0);
#pragma unroll 4
      for (int k = 0; k < K; ++k) {
        const int64_t j = __ldg(ir + k);
        const bool valid = j >= 0 && j < N;
        const Pack<scalar_t, VEC> f = load_ro<scalar_t, VEC>(fb + ((valid ? j : 0) * nvec + v) * VEC);
        if constexpr (PER_CH) {
          const Pack<scalar_t, VEC> wv = load_stream<scalar_t, VEC>(w + ((row * K + k) * nvec + v) * VEC);
#pragma unroll
          for (int i = 0; i < VEC; ++i) {
            const acc_t t = a[i] + static_cast<acc_t>(wv.v[i]) * static_cast<acc_t>(f.v[i]);
            a[i] = valid ? t : a[i];
          }
        } else {
          const acc_t wk = static_cast<acc_t>(load_ro<scalar_t, 1>(w + row * K + k).v[0]);
#pragma unroll
          for (int i = 0; i < VEC; ++i) {
            const acc_t t = a[i] + wk * static_cast<acc_t>(f.v[i]);
            a[i] = valid ? t : a[i];
          }
        }
      }
      store_vec<VEC>(out + (row * nvec + v) * VEC, a);
    }
  }
}

template <typename scalar_t, int VEC, bool PER_CH>
void launch_wgs_forward(const Tensor& f, const Tensor& idx, const Tensor& w, Tensor& out, int64_t B,
                        int64_t M, int64_t N, int64_t K, int64_t C, cudaStream_t stream) {
  using acc_t = acc_type_t<scalar_t>;
  const RowLaunch rl = row_launch(M, B, C / VEC);
  wgs_forward_kernel<scalar_t, acc_t, VEC, PER_CH><<<rl.grid, kThreads, 0, stream>>>(
      f.mutable_data_ptr<scalar_t>(), idx.mutable_data_ptr<int64_t>(), w.mutable_data_ptr<scalar_t>(),
          out.mutable_data_ptr<scalar_t>(), B, M, N,
      int(K), int(C / VEC), rl.logG);
  FDR_CUDA_KERNEL_LAUNCH_CHECK();
}

Tensor weighted_gather_sum_cuda(const Tensor& features_in, const Tensor& idx_in,
                                    const Tensor& weights_in) {
  check_wgs_args(features_in, idx_in, weights_in);
  DeviceGuard guard(features_in);
  const Tensor f = contig(features_in);
  const Tensor idx = contig(idx_in);
  const Tensor w = contig(weights_in);
  const int64_t B = f.size(0), N = f.size(1), C = f.size(2), M = idx.size(1), K = idx.size(2);
  const bool per_ch = w.dim() == 4;
  check_fits_int32(K, "idx: K");
  check_fits_int32(C, "features: C");
  if (B * M * C == 0) return empty({B, M, C}, options(f));
  if (N == 0 || K == 0) return zeros({B, M, C}, options(f));  // only padding: nothing to read
  Tensor out = empty({B, M, C}, options(f));
  const cudaStream_t stream = current_stream(features_in);
  FDR_DISPATCH_FLOATING(f.scalar_type(), "weighted_gather_sum_cuda", [&] {
    constexpr int VEC = 16 / int(sizeof(scalar_t));
    const bool vec = C % VEC == 0 && aligned(f.data_ptr(), 16) && aligned(out.data_ptr(), 16) &&
                     (!per_ch || aligned(w.data_ptr(), 16));
    if (vec) {
      if (per_ch) launch_wgs_forward<scalar_t, VEC, true>(f, idx, w, out, B, M, N, K, C, stream);
      else launch_wgs_forward<scalar_t, VEC, false>(f, idx, w, out, B, M, N, K, C, stream);
    } else {
      if (per_ch) launch_wgs_forward<scalar_t, 1, true>(f, idx, w, out, B, M, N, K, C, stream);
      else launch_wgs_forward<scalar_t, 1, false>(f, idx, w, out, B, M, N, K, C, stream);
    }
  });
  return out;
}

// ---- weighted_gather_sum backward -------------------------------------------------------------------

// One fused pass per output row and slot: grad_weights (a group-reduced dot over C, or the per-channel
// product) is written directly, w * grad_out is either atomically added to the grad_features buffer
// or, for the deterministic path, written to `contrib` with its destination row in `dest`.
// No early return: every lane of a warp must reach the group shuffles.
template <typename scalar_t, typename acc_t, int VEC, bool PER_CH>
__global__ void __launch_bounds__(kThreads) wgs_backward_kernel(
    const scalar_t* __restrict__ grad, const scalar_t* __restrict__ feat, const int64_t* __restrict__ idx,
    const scalar_t* __restrict__ w, acc_t* __restrict__ gf, acc_t* __restrict__ contrib, int64_t* __restrict__ dest,
    scalar_t* __restrict__ gw, int64_t B, int64_t M, int64_t N, int K, int nvec, int logG) {
  const int G = 1 << logG;
  const int lane = threadIdx.x & (G - 1);
  const int64_t m = int64_t(blockIdx.x) * (kThreads >> logG) + (threadIdx.x >> logG);
  const bool active = m < M;
  const int64_t C = int64_t(nvec) * VEC;
  for (int64_t b = blockIdx.y; b < B; b += gridDim.y) {
    const int64_t row = b * M + m;
    for (int k = 0; k < K; ++k) {
      const int64_t s = row * K + k;
      const int64_t j = active ? __ldg(idx + s) : int64_t(-1);
      const bool valid = j >= 0 && j < N;
      acc_t dot = acc_t(0);
      if (active) {
        acc_t wk = acc_t(0);
        if constexpr (!PER_CH) wk = static_cast<acc_t>(load_ro<scalar_t, 1>(w + s).v[0]);
        for (int v = lane; v < nvec; v += G) {
          const int64_t cv = int64_t(v) * VEC;
          const Pack<scalar_t, VEC> go = load_ro<scalar_t, VEC>(grad + row * C + cv);
          acc_t c[VEC];
          acc_t prod[VEC];
          if (valid) {
            const Pack<scalar_t, VEC> f = load_ro<scalar_t, VEC>(feat + (b * N + j) * C + cv);
            if constexpr (PER_CH) {
              const Pack<scalar_t, VEC> wv = load_ro<scalar_t, VEC>(w + s * C + cv);
#pragma unroll
              for (int i = 0; i < VEC; ++i) {
                c[i] = static_cast<acc_t>(wv.v[i]) * static_cast<acc_t>(go.v[i]);
                prod[i] = static_cast<acc_t>(go.v[i]) * static_cast<acc_t>(f.v[i]);
              }
              store_vec<VEC>(gw + s * C + cv, prod);
            } else {
#pragma unroll
              for (int i = 0; i < VEC; ++i) {
                c[i] = wk * static_cast<acc_t>(go.v[i]);
                dot += static_cast<acc_t>(go.v[i]) * static_cast<acc_t>(f.v[i]);
              }
            }
            if (contrib) {
              store_vec<VEC>(contrib + s * C + cv, c);
            } else {
              atomic_add_vec<acc_t, VEC>(gf + (b * N + j) * C + cv, c);
            }
          } else if constexpr (PER_CH) {
            // A padding slot's contrib row is never read (its dest is -1), only gw needs zeros.
#pragma unroll
            for (int i = 0; i < VEC; ++i) c[i] = acc_t(0);
            store_vec<VEC>(gw + s * C + cv, c);
          }
        }
      }
      if constexpr (!PER_CH) {
        dot = group_sum(dot, G);
        if (active && lane == 0) gw[s] = static_cast<scalar_t>(dot);
      }
      if (contrib && active && lane == 0) dest[s] = valid ? b * N + j : -1;
    }
  }
}

template <typename scalar_t, int VEC, bool PER_CH>
void launch_wgs_backward(const Tensor& g, const Tensor& f, const Tensor& idx, const Tensor& w,
                         acc_type_t<scalar_t>* gf, acc_type_t<scalar_t>* contrib, int64_t* dest, Tensor& gw,
                         int64_t B, int64_t M, int64_t N, int64_t K, int64_t C, cudaStream_t stream) {
  using acc_t = acc_type_t<scalar_t>;
  const RowLaunch rl = row_launch(M, B, C / VEC);
  wgs_backward_kernel<scalar_t, acc_t, VEC, PER_CH><<<rl.grid, kThreads, 0, stream>>>(
      g.mutable_data_ptr<scalar_t>(), f.mutable_data_ptr<scalar_t>(), idx.mutable_data_ptr<int64_t>(),
          w.mutable_data_ptr<scalar_t>(), gf, contrib,
      dest, gw.mutable_data_ptr<scalar_t>(), B, M, N, int(K), int(C / VEC), rl.logG);
  FDR_CUDA_KERNEL_LAUNCH_CHECK();
}

std::tuple<Tensor, Tensor> weighted_gather_sum_backward_cuda(const Tensor& grad_in,
                                                                     const Tensor& features_in,
                                                                     const Tensor& idx_in,
                                                                     const Tensor& weights_in,
                                                                     bool deterministic) {
  check_wgs_backward_args(grad_in, features_in, idx_in, weights_in);
  DeviceGuard guard(features_in);
  const Tensor g = contig(grad_in);
  const Tensor f = contig(features_in);
  const Tensor idx = contig(idx_in);
  const Tensor w = contig(weights_in);
  const int64_t B = f.size(0), N = f.size(1), C = f.size(2), M = idx.size(1), K = idx.size(2);
  const bool per_ch = w.dim() == 4;
  check_fits_int32(K, "idx: K");
  check_fits_int32(C, "features: C");
  // (No alertNotDeterministic: the stable ABI has none. The autograd backward passes
  // deterministic = torch.are_deterministic_algorithms_enabled(), so under that mode this path never runs.)
  const auto st = f.scalar_type();
  if (B * M * K == 0 || C == 0) return {zeros({B, N, C}, options(f)), zeros(w.sizes(), options(w))};
  Tensor grad_f;
  Tensor gw = empty(w.sizes(), options(w));
  const cudaStream_t stream = current_stream(features_in);
  FDR_DISPATCH_FLOATING(st, "weighted_gather_sum_backward_cuda", [&] {
    using acc_t = acc_type_t<scalar_t>;
    const auto acc_st = scalar_type_v<acc_t>;
    Tensor acc, contrib, dest;
    if (deterministic) {
      contrib = empty({B * M * K, C}, options(f).dtype(acc_st));
      dest = empty({B * M * K}, options(idx));
    } else {
      acc = zeros({B, N, C}, options(f).dtype(acc_st));
    }
    acc_t* gfp = deterministic ? nullptr : acc.mutable_data_ptr<acc_t>();
    acc_t* cp = deterministic ? contrib.mutable_data_ptr<acc_t>() : nullptr;
    int64_t* dp = deterministic ? dest.mutable_data_ptr<int64_t>() : nullptr;
    constexpr int VEC = 16 / int(sizeof(scalar_t));
    const bool vec = C % VEC == 0 && aligned(g.data_ptr(), 16) && aligned(f.data_ptr(), 16) &&
                     (!per_ch || (aligned(w.data_ptr(), 16) && aligned(gw.data_ptr(), 16)));
    if (vec) {
      if (per_ch) launch_wgs_backward<scalar_t, VEC, true>(g, f, idx, w, gfp, cp, dp, gw, B, M, N, K, C, stream);
      else launch_wgs_backward<scalar_t, VEC, false>(g, f, idx, w, gfp, cp, dp, gw, B, M, N, K, C, stream);
    } else {
      if (per_ch) launch_wgs_backward<scalar_t, 1, true>(g, f, idx, w, gfp, cp, dp, gw, B, M, N, K, C, stream);
      else launch_wgs_backward<scalar_t, 1, false>(g, f, idx, w, gfp, cp, dp, gw, B, M, N, K, C, stream);
    }
    if (deterministic) acc = torch::stable::view(deterministic_scatter_add(dest, contrib, B * N), {B, N, C});
    grad_f = to_dtype(acc, st);
  });
  return {grad_f, gw};
}

}  // namespace
}  // namespace cuda

STABLE_TORCH_LIBRARY_IMPL(fourdrvo, CUDA, m) {
  m.impl("gather", TORCH_BOX(&cuda::gather_cuda));
  m.impl("_gather_backward", TORCH_BOX(&cuda::gather_backward_cuda));
  m.impl("weighted_gather_sum", TORCH_BOX(&cuda::weighted_gather_sum_cuda));
  m.impl("_weighted_gather_sum_backward", TORCH_BOX(&cuda::weighted_gather_sum_backward_cuda));
}

}  // namespace fourdrvo
