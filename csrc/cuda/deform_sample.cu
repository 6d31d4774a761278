// deform_sample (multi-scale deformable attention sampling) and its backward on CUDA.
//
// Thread mapping (forward and backward): a group of G lanes (a power of two <= 32, aligned inside
// the warp) per output row (b, q, h); lane j owns the channel vectors [(k*G + j)*VEC, +VEC) for
// k < NCH, VEC = 16 bytes of value's dtype when D allows it (float4 / 8 halves / 2 doubles), else 1.
// All lanes of a group walk the same L*P samples: the location, weight and the 4 corner indices and
// weights are computed by every lane (a broadcast load of 12 bytes and ~20 instructions, cheaper
// than shuffling 8 values from one lane), then each lane gathers its channels of the valid corners
// with vector loads and accumulates in float32 (float64 for float64). The forward takes the samples
// in chunks of kUnroll: the corners of a chunk first, then all of its loads, so 16 corner loads per
// lane are in flight at once. Rows whose D exceeds G*VEC*NCH take several channel passes (only
// large D).
// With uniformly spread samples the forward is bound by the instructions of that corner math, not
// by memory (Deformable-DETR size on an H200: SM throughput 77 %, L2 31 % in Nsight Compute), so
// it gives each lane two channel vectors where D has them (half the lanes repeat the math); the
// backward, which also carries the atomics, keeps one vector per lane. Both take the rows
// head-major inside a batch element ((b, h, q) order, row_of_group), so the few (b, h) value planes
// an SM works on at a time keep the small levels in L1. In the backward, levels whose per-head
// plane exceeds L1 bypass it (ld.global.cg) so they do not evict those; in the forward the same
// bypass made it slower (kernel variants timed side by side at that size).
// spatial_shapes and level_start_index are read on the device (a few cached loads per level): no
// host synchronisation anywhere, so the op is CUDA-graph capturable. Inconsistent level values are
// not detected here (that needs a device-to-host copy); a level that does not lie inside value's
// S pixels is skipped whole (common/bilinear.h: deform_level_fits), so they cannot make the kernels
// read or write out of bounds.
//
// Backward: the group keeps its grad_out channels in registers; per sample each lane forms the 4
// partial dot products <grad_out, corner value> over its channels, folds them into the three
// per-sample scalars (grad_weight, d/dx, d/dy) and the group reduces those with 3*log2(G)
// xor-shuffles (no shared memory, no barriers); lane 0 writes grad_loc / grad_weight, so those two
// never use atomics and are deterministic. grad_value is a scatter:
// * default: vector atomics (red.global.add.v4.f32 on sm_90, scalar elsewhere) into a float32
//   (float64) buffer; the autograd backward never takes it under
//   torch.use_deterministic_algorithms(True);
// * deterministic: the kernel writes, per sample corner, the scalar coefficient weight*bilinear and
//   the destination pixel-row key (b, s, h); a stable sort of the keys groups the contributions
//   per destination in ascending source order and a gather kernel sums coef * grad_out rows. This
//   keeps D-wide data out of the sort: its memory is 4 scalars per sample corner instead of D
//   (cuda/deterministic_scatter's per-contribution rows would take B*Q*H*L*P*4*D floats, 5 GB at
//   Deformable-DETR size).

#include <cstdint>
#include <cstring>
#include <limits>
#include <type_traits>
#include <tuple>

#include "common/bilinear.h"
#include "common/deform_sample_checks.h"
#include "common/vec.h"
#include "cuda/deterministic_scatter.h"
#include "cuda/utils.cuh"

namespace fourdrvo {
namespace cuda {
namespace {

constexpr int kThreads = 256;

// PTX ISA 8.1 (CUDA 12.1) added the vector f32 reductions for sm_90; one instruction per 4 channels
// instead of 4. p is 16-byte aligned wherever VEC % 4 == 0 (D % VEC == 0, channel offsets % VEC == 0).
#if defined(__CUDACC_VER_MAJOR__) && (__CUDACC_VER_MAJOR__ > 12 || (__CUDACC_VER_MAJOR__ == 12 && __CUDACC_VER_MINOR__ >= 1))
#define FDR_HAVE_VEC_ATOMIC 1
#endif

template <int VEC>
__device__ __forceinline__ void atomic_add_vec(float* p, const float (&v)[VEC]) {
#if defined(FDR_HAVE_VEC_ATOMIC) && defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  constexpr bool kVec4 = VEC % 4 == 0;
#else
  constexpr bool kVec4 = false;
#endif
  if constexpr (kVec4) {
#if defined(FDR_HAVE_VEC_ATOMIC) && defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
#pragma unroll
    for (int e = 0; e < VEC; e += 4)
      atomicAdd(reinterpret_cast<float4*>(p + e), make_float4(v[e], v[e + 1], v[e + 2], v[e + 3]));
#endif
  } else {
#pragma unroll
    for (int e = 0; e < VEC; ++e) atomicAdd(p + e, v[e]);
  }
}

template <int VEC>
__device__ __forceinline__ void atomic_add_vec(double* p, const double (&v)[VEC]) {
#pragma unroll
  for (int e = 0; e < VEC; ++e) atomicAdd(p + e, v[e]);
}

// Shuffle mask of the G-lane group that holds this lane (groups are aligned: G divides 32).
__device__ __forceinline__ unsigned group_mask(int G) {
  if (G >= 32) return 0xffffffffu;
  const unsigned lane = threadIdx.x & 31u;
  return ((1u << G) - 1u) << (lane & ~unsigned(G - 1));
}

template <typename acc_t>
__device__ __forceinline__ acc_t group_sum(acc_t v, unsigned mask, int G) {
  for (int o = G >> 1; o > 0; o >>= 1) v += __shfl_xor_sync(mask, v, o);
  return v;
}

struct Dims {
  int64_t rows;  // B*Q*H
  int64_t QH;    // Q*H
  int64_t Q;
  int S, H, D, L, P;
  int G, log2G;
  bool loc_pairs;  // loc is aligned to a pair of scalars: (x, y) in one load (forward)
};

// Groups walk the rows head-major inside a batch element: group t -> (b, h, q), so the blocks
// resident on an SM at a time work on a few (b, h) value planes and the small levels' planes
// (Deformable-DETR: 25x38 and 13x19 pixels x D = 122 KB and 32 KB per head in float32) stay in L1.
// Returns the row index of (b, q, h) in loc / weight / out / grad_out ([B, Q, H, ...]).
__device__ __forceinline__ int64_t row_of_group(int64_t t, const Dims& d, int64_t& b, int64_t& h) {
  b = t / d.QH;
  const int64_t rem = t - b * d.QH;
  h = rem / d.Q;
  const int64_t q = rem - h * d.Q;
  return (b * d.Q + q) * d.H + h;
}

// A level whose value plane of one head is larger than L1 (256 KB on sm_90) cannot be reused from
// it; its corner loads bypass L1 (ld.global.cg) so they do not evict the small levels' lines.
constexpr int64_t kL1PlaneBytes = 256 * 1024;

template <int VEC, typename scalar_t, typename acc_t>
__device__ __forceinline__ void load_vec_l2(const scalar_t* __restrict__ p, acc_t (&out)[VEC]) {
  if constexpr (std::is_same<scalar_t, float>::value && VEC == 4) {
    const float4 u = __ldcg(reinterpret_cast<const float4*>(p));
    out[0] = u.x, out[1] = u.y, out[2] = u.z, out[3] = u.w;
  } else if constexpr (std::is_same<scalar_t, double>::value && VEC == 2) {
    const double2 u = __ldcg(reinterpret_cast<const double2*>(p));
    out[0] = u.x, out[1] = u.y;
  } else if constexpr (std::is_same<scalar_t, float>::value || std::is_same<scalar_t, double>::value) {
#pragma unroll
    for (int e = 0; e < VEC; ++e) out[e] = __ldcg(p + e);
  } else if constexpr (sizeof(Pack<scalar_t, VEC>) == 16) {  // 8 halves / bfloat16s
    const uint4 u = __ldcg(reinterpret_cast<const uint4*>(p));
    Pack<scalar_t, VEC> pk;
    memcpy(&pk, &u, 16);
#pragma unroll
    for (int e = 0; e < VEC; ++e) out[e] = static_cast<acc_t>(pk.v[e]);
  } else {
    load_vec<VEC>(p, out);  // a scalar half / bfloat16: the plain load
  }
}

// via_l1 is uniform over a level (and so over the group): the branch does not diverge, and costs
// fewer registers than two template instantiations of the sample loop.
template <int VEC, typename scalar_t, typename acc_t>
__device__ __forceinline__ void load_value(const scalar_t* __restrict__ p, bool via_l1, acc_t (&out)[VEC]) {
  if (via_l1) {
    load_vec<VEC>(p, out);
  } else {
    load_vec_l2<VEC>(p, out);
  }
}



// Samples whose corners are found before any of their value loads is issued: the loads of kUnroll
// samples (4 corners each) are then in flight together instead of one sample's at a time.
constexpr int kUnroll = 4;

// Corners and weights of samples p0 .. p0 + kUnroll - 1 of one level (cleared past P or outside).
template <typename scalar_t, typename acc_t>
__device__ __forceinline__ void sample_chunk(const scalar_t* __restrict__ loc, const scalar_t* __restrict__ weight,
                                             int64_t i0, int p0, const Dims& d, int64_t Hl, int64_t Wl,
                                             BilinearCorners<acc_t> (&c)[kUnroll], acc_t (&a)[kUnroll]) {
#pragma unroll
  for (int u = 0; u < kUnroll; ++u) {
    const int64_t i = i0 + p0 + u;
    a[u] = acc_t(0);
    if (p0 + u >= d.P) {
      clear_corners(c[u]);
      continue;
    }
    acc_t x, y;
    if (d.loc_pairs) {
      const Pack<scalar_t, 2> xy = *reinterpret_cast<const Pack<scalar_t, 2>*>(loc + 2 * i);
      x = static_cast<acc_t>(xy.v[0]), y = static_cast<acc_t>(xy.v[1]);
    } else {
      x = static_cast<acc_t>(loc[2 * i]), y = static_cast<acc_t>(loc[2 * i + 1]);
    }
    if (bilinear_corners(x, y, Hl, Wl, c[u])) a[u] = static_cast<acc_t>(weight[i]);
  }
}

template <typename scalar_t, typename acc_t, int VEC, int NCH>
__global__ void __launch_bounds__(kThreads) deform_fwd_kernel(const scalar_t* __restrict__ value,
                                                              const int64_t* __restrict__ shapes,
                                                              const int64_t* __restrict__ starts,
                                                              const scalar_t* __restrict__ loc,
                                                              const scalar_t* __restrict__ weight,
                                                              scalar_t* __restrict__ out, Dims d) {
  const int64_t t = int64_t(blockIdx.x) * kThreads + threadIdx.x;
  const int64_t grp = t >> d.log2G;
  if (grp >= d.rows) return;  // the whole group leaves together
  const int lane = int(t & (d.G - 1));
  int64_t b, h;
  const int64_t row = row_of_group(grp, d, b, h);
  const int pix_stride = d.H * d.D;  // fits an int (checked on the host)
  const scalar_t* vb = value + (b * d.S * d.H + h) * d.D;
  const int span = d.G * VEC * NCH;
  for (int c0 = 0; c0 < d.D; c0 += span) {
    acc_t acc[NCH][VEC];
#pragma unroll
    for (int j = 0; j < NCH; ++j)
#pragma unroll
      for (int e = 0; e < VEC; ++e) acc[j][e] = acc_t(0);
    for (int l = 0; l < d.L; ++l) {
      const int64_t Hl = shapes[2 * l], Wl = shapes[2 * l + 1], st = starts[l];
      if (!deform_level_fits(Hl, Wl, st, int64_t(d.S))) continue;
      const scalar_t* vl = vb + st * pix_stride;
      const int64_t i0 = (row * d.L + l) * d.P;
      for (int p0 = 0; p0 < d.P; p0 += kUnroll) {
        BilinearCorners<acc_t> c[kUnroll];
        acc_t a[kUnroll];
        sample_chunk(loc, weight, i0, p0, d, Hl, Wl, c, a);
#pragma unroll
        for (int u = 0; u < kUnroll; ++u)
#pragma unroll
          for (int k = 0; k < 4; ++k) {
            if (!(c[u].mask >> k & 1)) continue;
            const acc_t cw = a[u] * c[u].w[k];
            const scalar_t* vr = vl + int64_t(c[u].idx[k]) * pix_stride;  // one 32 x 32 -> 64-bit multiply
#pragma unroll
            for (int j = 0; j < NCH; ++j) {
              const int ch = c0 + (j * d.G + lane) * VEC;
              if (ch < d.D) {
                acc_t v[VEC];
                load_vec<VEC>(vr + ch, v);
#pragma unroll
                for (int e = 0; e < VEC; ++e) acc[j][e] += cw * v[e];
              }
            }
          }
      }
    }
#pragma unroll
    for (int j = 0; j < NCH; ++j) {
      const int ch = c0 + (j * d.G + lane) * VEC;
      if (ch < d.D) store_vec<VEC>(out + row * d.D + ch, acc[j]);
    }
  }
}

// The backward is bound by the loads and atomics it has in flight: for one channel vector per lane
// and 32-bit or smaller scalars, three resident blocks per SM (at most 85 registers a thread) beat
// the compiler's own allocation (96 registers, two blocks) at Deformable-DETR size, and a chunked
// sample loop like the forward's (more registers again) was slower still
// (docs/benchmarks/nvidia-h200.md). Wider lanes and float64 need their registers: no bound there.
template <typename scalar_t, int NCH>
constexpr int bwd_blocks_per_sm() {
  return NCH == 1 && sizeof(scalar_t) <= 4 ? 3 : 1;
}

// grad_value goes to `gv` with atomics, or (gv == nullptr) to coef/keys for the deterministic gather.
template <typename scalar_t, typename acc_t, int VEC, int NCH>
__global__ void __launch_bounds__(kThreads, bwd_blocks_per_sm<scalar_t, NCH>()) deform_bwd_kernel(
    const scalar_t* __restrict__ grad, const scalar_t* __restrict__ value, const int64_t* __restrict__ shapes,
    const int64_t* __restrict__ starts, const scalar_t* __restrict__ loc, const scalar_t* __restrict__ weight,
    acc_t* __restrict__ gv, acc_t* __restrict__ coef, void* __restrict__ keys, bool key32,
    scalar_t* __restrict__ grad_loc, scalar_t* __restrict__ grad_weight, Dims d) {
  const int64_t t = int64_t(blockIdx.x) * kThreads + threadIdx.x;
  const int64_t grp = t >> d.log2G;
  if (grp >= d.rows) return;  // the whole group leaves together, the shuffles below stay in-group
  const int lane = int(t & (d.G - 1));
  const unsigned mask = group_mask(d.G);
  int64_t b, h;
  const int64_t row = row_of_group(grp, d, b, h);
  const int pix_stride = d.H * d.D;  // fits an int (checked on the host)
  const int64_t plane_bytes_per_pixel = int64_t(d.D) * int64_t(sizeof(scalar_t));
  const int64_t vrow0 = (b * d.S * d.H + h) * d.D;  // value / grad_value offset of pixel 0
  const int64_t key_none = int64_t(d.rows / d.QH) * d.S * d.H;  // B*S*H: sorts after every real key
  const int span = d.G * VEC * NCH;
  const scalar_t* g_row = grad + row * d.D;
  acc_t greg[NCH][VEC];  // this lane's grad_out channels of the first pass
#pragma unroll
  for (int j = 0; j < NCH; ++j) {
    const int ch = (j * d.G + lane) * VEC;
    if (ch < d.D) {
      load_vec<VEC>(g_row + ch, greg[j]);
    } else {
#pragma unroll
      for (int e = 0; e < VEC; ++e) greg[j][e] = acc_t(0);
    }
  }
  // One level's samples; via_l1: the L1 policy of its corner loads.
  auto level = [&](bool via_l1, bool level_ok, int64_t Hl, int64_t Wl, int64_t st, int64_t i0) {
    const int64_t lrow0 = level_ok ? vrow0 + st * pix_stride : vrow0;  // offset of the level's pixel 0
    for (int p = 0; p < d.P; ++p) {
      const int64_t i = i0 + p;
      BilinearCorners<acc_t> c;
      const bool ok = level_ok && bilinear_corners(static_cast<acc_t>(loc[2 * i]), static_cast<acc_t>(loc[2 * i + 1]),
                                                   Hl, Wl, c);
      if (!ok) {
        if (lane == 0) {
          grad_weight[i] = static_cast<scalar_t>(0.f);
          grad_loc[2 * i] = static_cast<scalar_t>(0.f);
          grad_loc[2 * i + 1] = static_cast<scalar_t>(0.f);
          if (coef) {
#pragma unroll
            for (int k = 0; k < 4; ++k) {
              coef[4 * i + k] = acc_t(0);
              if (key32) static_cast<int32_t*>(keys)[4 * i + k] = int32_t(key_none);
              else static_cast<int64_t*>(keys)[4 * i + k] = key_none;
            }
          }
        }
        continue;
      }
      const acc_t a = static_cast<acc_t>(weight[i]);
      acc_t dot[4] = {acc_t(0), acc_t(0), acc_t(0), acc_t(0)};
      for (int c0 = 0; c0 < d.D; c0 += span) {
#pragma unroll
        for (int j = 0; j < NCH; ++j) {
          const int ch = c0 + (j * d.G + lane) * VEC;
          if (ch >= d.D) continue;
          acc_t g[VEC];
          if (c0 == 0) {
#pragma unroll
            for (int e = 0; e < VEC; ++e) g[e] = greg[j][e];
          } else {
            load_vec<VEC>(g_row + ch, g);
          }
#pragma unroll
          for (int k = 0; k < 4; ++k) {
            if (!(c.mask >> k & 1)) continue;
            const int64_t off = lrow0 + int64_t(c.idx[k]) * pix_stride + ch;
            acc_t v[VEC];
            load_value<VEC>(value + off, via_l1, v);
            acc_t s = acc_t(0);
#pragma unroll
            for (int e = 0; e < VEC; ++e) s += g[e] * v[e];
            dot[k] += s;
            if (gv) {
              const acc_t cw = a * c.w[k];
              acc_t contrib[VEC];
#pragma unroll
              for (int e = 0; e < VEC; ++e) contrib[e] = cw * g[e];
              atomic_add_vec<VEC>(gv + off, contrib);
            }
          }
        }
      }
      acc_t gx, gy;
      bilinear_grad_xy(c, dot, gx, gy);
      acc_t gw = c.w[0] * dot[0] + c.w[1] * dot[1] + c.w[2] * dot[2] + c.w[3] * dot[3];
      gw = group_sum(gw, mask, d.G);
      gx = group_sum(gx, mask, d.G);
      gy = group_sum(gy, mask, d.G);
      if (lane == 0) {
        grad_weight[i] = static_cast<scalar_t>(gw);
        grad_loc[2 * i] = static_cast<scalar_t>(a * gx * acc_t(Wl));
        grad_loc[2 * i + 1] = static_cast<scalar_t>(a * gy * acc_t(Hl));
        if (coef) {
#pragma unroll
          for (int k = 0; k < 4; ++k) {
            const bool v = c.mask >> k & 1;
            coef[4 * i + k] = v ? a * c.w[k] : acc_t(0);
            const int64_t key = v ? (b * d.S + st + c.idx[k]) * d.H + h : key_none;
            if (key32) static_cast<int32_t*>(keys)[4 * i + k] = int32_t(key);
            else static_cast<int64_t*>(keys)[4 * i + k] = key;
          }
        }
      }
    }
  };
  for (int l = 0; l < d.L; ++l) {
    const int64_t Hl = shapes[2 * l], Wl = shapes[2 * l + 1], st = starts[l];
    const bool level_ok = deform_level_fits(Hl, Wl, st, int64_t(d.S));
    const int64_t i0 = (row * d.L + l) * d.P;
    level(level_ok && Hl * Wl * plane_bytes_per_pixel <= kL1PlaneBytes, level_ok, Hl, Wl, st, i0);
  }
}

// Deterministic grad_value: one thread per (pixel row r = (b, s, h), channel); the contributions of
// r are the sorted entries [bounds[r], bounds[r+1]), in ascending source order (stable sort).
template <typename scalar_t, typename acc_t>
__global__ void deform_gather_grad_value_kernel(const scalar_t* __restrict__ grad, const int64_t* __restrict__ perm,
                                                const int64_t* __restrict__ bounds, const acc_t* __restrict__ coef,
                                                scalar_t* __restrict__ gv, int64_t num_rows, int D,
                                                int64_t corners_per_row) {
  const int64_t t = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (t >= num_rows * D) return;
  const int64_t r = t / D;
  const int ch = int(t - r * D);
  acc_t acc = acc_t(0);
  for (int64_t j = bounds[r]; j < bounds[r + 1]; ++j) {
    const int64_t e = perm[j];
    acc += coef[e] * static_cast<acc_t>(grad[(e / corners_per_row) * D + ch]);
  }
  gv[t] = static_cast<scalar_t>(acc);
}

// Launch configuration shared by forward and backward.
struct Config {
  int vec;  // 1 or the 16-byte vector width
  int nch;  // channel vectors per lane: 1, 2 or 4
  Dims d;
};

// forward: two channel vectors per lane where D has them (half the lanes repeat a sample's corner
// math, which bounds the forward; at Deformable-DETR size 4 lanes x 2 float4 beat 8 x 1,
// docs/benchmarks/nvidia-h200.md); backward: one, its lanes also carry the atomics and the dot
// products. loc_pairs is the forward's (the backward reads loc by scalars).
Config make_config(int64_t B, int64_t S, int64_t H, int64_t D, int64_t L, int64_t P, int64_t Q, int vec_max,
                   bool aligned, bool forward) {
  Config cfg;
  cfg.vec = (aligned && D % vec_max == 0) ? vec_max : 1;
  const int64_t nvec = D / cfg.vec;
  if (forward) cfg.nch = nvec <= 1 ? 1 : nvec <= 64 ? 2 : 4;
  else cfg.nch = nvec <= 32 ? 1 : nvec <= 64 ? 2 : 4;
  int G = pow2_at_least(std::max<int64_t>(1, (nvec + cfg.nch - 1) / cfg.nch), 1, 32);
  int log2G = 0;
  while ((1 << log2G) < G) ++log2G;
  cfg.d = Dims{B * Q * H, Q * H, Q, int(S), int(H), int(D), int(L), int(P), G, log2G, false};
  return cfg;
}

bool aligned16(const void* p) { return reinterpret_cast<uintptr_t>(p) % 16 == 0; }

unsigned grid_for(const Dims& d) { return unsigned(ceil_div<int64_t>(d.rows << d.log2G, kThreads)); }

#define FDR_DEFORM_SWITCH(VECMAX, ...)                           \
  [&] {                                                          \
    if (cfg.vec == 1) {                                          \
      constexpr int VEC = 1;                                     \
      if (cfg.nch == 1) { constexpr int NCH = 1; __VA_ARGS__(); } \
      else if (cfg.nch == 2) { constexpr int NCH = 2; __VA_ARGS__(); } \
      else { constexpr int NCH = 4; __VA_ARGS__(); }             \
    } else {                                                     \
      constexpr int VEC = VECMAX;                                \
      if (cfg.nch == 1) { constexpr int NCH = 1; __VA_ARGS__(); } \
      else if (cfg.nch == 2) { constexpr int NCH = 2; __VA_ARGS__(); } \
      else { constexpr int NCH = 4; __VA_ARGS__(); }             \
    }                                                            \
  }()

void check_dims_fit(int64_t H, int64_t D, int64_t L, int64_t P) {
  check_fits_int32(H, "value: H");
  check_fits_int32(D, "value: D");
  check_fits_int32(L, "spatial_shapes: L");
  check_fits_int32(P, "loc: P");
  check_fits_int32(H * D, "value: H * D");
}

Tensor deform_sample_cuda(const Tensor& value_in, const Tensor& shapes_in, const Tensor& starts_in,
                              const Tensor& loc_in, const Tensor& weight_in) {
  check_deform_args(value_in, shapes_in, starts_in, loc_in, weight_in);
  DeviceGuard guard(value_in);
  const int64_t B = value_in.size(0), S = value_in.size(1), H = value_in.size(2), D = value_in.size(3);
  const int64_t L = shapes_in.size(0), Q = loc_in.size(1), P = loc_in.size(4);
  check_dims_fit(H, D, L, P);
  Tensor out = empty({B, Q, H * D}, options(value_in));
  if (B * Q * H == 0 || D == 0) return out;
  if (L == 0 || P == 0 || S == 0) return fill_zero(out);
  const Tensor value = contig(value_in), loc = contig(loc_in), weight = contig(weight_in);
  const Tensor shapes = contig(shapes_in), starts = contig(starts_in);
  const cudaStream_t stream = current_stream(value_in);
  FDR_DISPATCH_FLOATING(value.scalar_type(), "deform_sample_cuda", [&] {
    using acc_t = acc_type_t<scalar_t>;
    constexpr int kVecMax = 16 / sizeof(scalar_t);
    Config cfg = make_config(B, S, H, D, L, P, Q, kVecMax,
        aligned16(value.data_ptr()) && aligned16(out.data_ptr()), true);
    cfg.d.loc_pairs = reinterpret_cast<uintptr_t>(loc.data_ptr()) % (2 * sizeof(scalar_t)) == 0;
    FDR_DEFORM_SWITCH(kVecMax, [&] {
      deform_fwd_kernel<scalar_t, acc_t, VEC, NCH><<<grid_for(cfg.d), kThreads, 0, stream>>>(
          value.mutable_data_ptr<scalar_t>(), shapes.mutable_data_ptr<int64_t>(), starts.mutable_data_ptr<int64_t>(),
              loc.mutable_data_ptr<scalar_t>(),
          weight.mutable_data_ptr<scalar_t>(), out.mutable_data_ptr<scalar_t>(), cfg.d);
      FDR_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
  return out;
}

std::tuple<Tensor, Tensor, Tensor> deform_sample_backward_cuda(
    const Tensor& grad_in, const Tensor& value_in, const Tensor& shapes_in, const Tensor& starts_in,
    const Tensor& loc_in, const Tensor& weight_in, bool deterministic) {
  check_deform_backward_args(grad_in, value_in, shapes_in, starts_in, loc_in, weight_in);
  DeviceGuard guard(value_in);
  const int64_t B = value_in.size(0), S = value_in.size(1), H = value_in.size(2), D = value_in.size(3);
  const int64_t L = shapes_in.size(0), Q = loc_in.size(1), P = loc_in.size(4);
  check_dims_fit(H, D, L, P);
  // (No alertNotDeterministic: the stable ABI has none. The autograd backward passes
  // deterministic = torch.are_deterministic_algorithms_enabled(), so under that mode this path never runs.)
  const Tensor value = contig(value_in), loc = contig(loc_in), weight = contig(weight_in);
  const Tensor grad = to_contiguous(grad_in, value.scalar_type());
  const Tensor shapes = contig(shapes_in), starts = contig(starts_in);
  Tensor grad_loc = empty(loc.sizes(), options(loc));
  Tensor grad_weight = empty(weight.sizes(), options(weight));
  Tensor grad_value;
  const int64_t rows = B * Q * H;
  if (rows == 0 || L == 0 || P == 0 || D == 0 || S == 0) {
    return {zeros_like(value), fill_zero(grad_loc), fill_zero(grad_weight)};
  }
  const cudaStream_t stream = current_stream(value_in);
  FDR_DISPATCH_FLOATING(value.scalar_type(), "deform_sample_backward_cuda", [&] {
    using acc_t = acc_type_t<scalar_t>;
    const auto acc_type = scalar_type_v<acc_t>;
    constexpr int kVecMax = 16 / sizeof(scalar_t);
    const Config cfg = make_config(B, S, H, D, L, P, Q, kVecMax,
        aligned16(value.data_ptr()) && aligned16(grad.data_ptr()), false);
    Tensor gv_acc, coef, keys;
    const int64_t num_pix_rows = B * S * H;
    const bool key32 = num_pix_rows < int64_t(std::numeric_limits<int32_t>::max());
    if (deterministic) {
      coef = empty({rows * L * P * 4}, options(value).dtype(acc_type));
      keys = empty({rows * L * P * 4}, options(value).dtype(key32 ? kInt : kLong));
    } else {
      gv_acc = zeros({B, S, H, D}, options(value).dtype(acc_type));
    }
    FDR_DEFORM_SWITCH(kVecMax, [&] {
      deform_bwd_kernel<scalar_t, acc_t, VEC, NCH><<<grid_for(cfg.d), kThreads, 0, stream>>>(
          grad.mutable_data_ptr<scalar_t>(), value.mutable_data_ptr<scalar_t>(), shapes.mutable_data_ptr<int64_t>(),
              starts.mutable_data_ptr<int64_t>(),
          loc.mutable_data_ptr<scalar_t>(), weight.mutable_data_ptr<scalar_t>(),
              deterministic ? nullptr : gv_acc.mutable_data_ptr<acc_t>(),
          deterministic ? coef.mutable_data_ptr<acc_t>() : nullptr, deterministic ? keys.data_ptr() : nullptr, key32,
          grad_loc.mutable_data_ptr<scalar_t>(), grad_weight.mutable_data_ptr<scalar_t>(), cfg.d);
      FDR_CUDA_KERNEL_LAUNCH_CHECK();
    });
    if (deterministic) {
      const auto [skeys, perm] = stable_sort(keys);
      const Tensor bounds = segment_bounds(skeys, num_pix_rows);
      grad_value = empty({B, S, H, D}, options(value));
      const int64_t total = num_pix_rows * D;
      deform_gather_grad_value_kernel<scalar_t, acc_t><<<unsigned(ceil_div<int64_t>(total, kThreads)), kThreads, 0,
                                                         stream>>>(
          grad.mutable_data_ptr<scalar_t>(), perm.mutable_data_ptr<int64_t>(), bounds.mutable_data_ptr<int64_t>(),
              coef.mutable_data_ptr<acc_t>(),
          grad_value.mutable_data_ptr<scalar_t>(), num_pix_rows, int(D), L * P * 4);
      FDR_CUDA_KERNEL_LAUNCH_CHECK();
    } else {
      grad_value = to_dtype(gv_acc, value.scalar_type());
    }
  });
  return {grad_value, grad_loc, grad_weight};
}

#undef FDR_DEFORM_SWITCH

}  // namespace
}  // namespace cuda

STABLE_TORCH_LIBRARY_IMPL(fourdrvo, CUDA, m) {
  m.impl("deform_sample", TORCH_BOX(&cuda::deform_sample_cuda));
  m.impl("_deform_sample_backward", TORCH_BOX(&cuda::deform_sample_backward_cuda));
}

}  // namespace fourdrvo
