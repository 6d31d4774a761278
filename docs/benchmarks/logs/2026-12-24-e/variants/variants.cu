// Experimental deform_sample kernel variants (float32, D = 32) for timing at Deformable-DETR size.
#include <torch/extension.h>
#ifndef DSX_LOCAL
#include <c10/cuda/CUDAStream.h>
#include <c10/cuda/CUDAException.h>
#define DSX_STREAM c10::cuda::getCurrentCUDAStream()
#else
#define DSX_STREAM cudaStream_t(0)
#define C10_CUDA_KERNEL_LAUNCH_CHECK()
#endif
#include <cuda_runtime.h>

#include <cstdint>

namespace {

constexpr int D = 32;

struct Lv {
  int Hl[4], Wl[4], st[4];
  int soff[4];   // float offset into shared memory of the level's head plane, -1: global
  int L, S, H, Q, B;
};

__constant__ Lv c_lv;

struct C4 {
  int idx[4];
  float w[4];
  float lx, ly;
  int mask;
};

__device__ __forceinline__ bool corners(float locx, float locy, int Hl, int Wl, int st, int S, C4& c) {
  const float x = locx * float(Wl) - 0.5f, y = locy * float(Hl) - 0.5f;
  c.mask = 0;
  if (!(x >= -1.f && x < float(Wl) && y >= -1.f && y < float(Hl))) return false;
  const float fx = floorf(x), fy = floorf(y);
  const int x0 = int(fx), y0 = int(fy);
  c.lx = x - fx;
  c.ly = y - fy;
  const float hx = 1.f - c.lx, hy = 1.f - c.ly;
  const bool vx0 = x0 >= 0, vx1 = x0 + 1 < Wl, vy0 = y0 >= 0, vy1 = y0 + 1 < Hl;
  const int base = y0 * Wl + x0;  // relative to the level start
  const int off[4] = {base, base + 1, base + Wl, base + Wl + 1};
  const bool ok[4] = {vy0 && vx0, vy0 && vx1, vy1 && vx0, vy1 && vx1};
  const float ww[4] = {hy * hx, hy * c.lx, c.ly * hx, c.ly * c.lx};
#pragma unroll
  for (int k = 0; k < 4; ++k) {
    const bool v = ok[k] && st + off[k] >= 0 && st + off[k] < S;
    c.idx[k] = v ? off[k] : 0;
    c.w[k] = v ? ww[k] : 0.f;
    c.mask |= v ? (1 << k) : 0;
  }
  return c.mask != 0;
}

// POL 0: big planes ld.global.cg, small default (the op today); 1: all default; 2: all cg;
// 3: big nc+L1::no_allocate, small nc+L1::evict_last; 4: all __ldg.
template <int POL>
__device__ __forceinline__ float4 ld4(const float* p, bool big) {
  if constexpr (POL == 0) {
    if (big) return __ldcg(reinterpret_cast<const float4*>(p));
    return *reinterpret_cast<const float4*>(p);
  } else if constexpr (POL == 1) {
    return *reinterpret_cast<const float4*>(p);
  } else if constexpr (POL == 2) {
    return __ldcg(reinterpret_cast<const float4*>(p));
  } else if constexpr (POL == 3) {
    float4 r;
    if (big)
      asm volatile("ld.global.nc.L1::no_allocate.v4.f32 {%0,%1,%2,%3}, [%4];"
                   : "=f"(r.x), "=f"(r.y), "=f"(r.z), "=f"(r.w) : "l"(p));
    else
      asm volatile("ld.global.nc.L1::evict_last.v4.f32 {%0,%1,%2,%3}, [%4];"
                   : "=f"(r.x), "=f"(r.y), "=f"(r.z), "=f"(r.w) : "l"(p));
    return r;
  } else {
    return __ldg(reinterpret_cast<const float4*>(p));
  }
}

__device__ __forceinline__ void red4(float* p, float4 v) { atomicAdd(reinterpret_cast<float4*>(p), v); }

__device__ __forceinline__ void fma4(float4& a, float s, float4 v) {
  a.x += s * v.x, a.y += s * v.y, a.z += s * v.z, a.w += s * v.w;
}
__device__ __forceinline__ float dot4(float4 a, float4 b) { return a.x * b.x + a.y * b.y + a.z * b.z + a.w * b.w; }

template <int G>
__device__ __forceinline__ float gsum(float v) {
#pragma unroll
  for (int o = G >> 1; o > 0; o >>= 1) v += __shfl_xor_sync(0xffffffffu, v, o);
  return v;
}

// -------------------------------------------------------------------------------------------------
// forward, one G-lane group per row, P = 4 unrolled; ORDER 0: (b, q, h), 1: (b, h, q)
template <int G, int ORDER, int POL, int MB = 1>
__global__ void __launch_bounds__(256, MB) fwd(const float* __restrict__ value, const float* __restrict__ loc,
                                           const float* __restrict__ weight, float* __restrict__ out) {
  const Lv& lv = c_lv;
  constexpr int NCH = 8 / G;
  constexpr int P = 4;
  const int64_t t = int64_t(blockIdx.x) * 256 + threadIdx.x;
  const int64_t grp = t / G;
  const int64_t rows = int64_t(lv.B) * lv.Q * lv.H;
  if (grp >= rows) return;
  const int lane = int(t % G);
  int64_t b, h, q;
  if (ORDER == 0) {
    b = grp / (int64_t(lv.Q) * lv.H);
    const int64_t r = grp - b * lv.Q * lv.H;
    q = r / lv.H;
    h = r - q * lv.H;
  } else {
    b = grp / (int64_t(lv.Q) * lv.H);
    const int64_t r = grp - b * lv.Q * lv.H;
    h = r / lv.Q;
    q = r - h * lv.Q;
  }
  const int64_t row = (b * lv.Q + q) * lv.H + h;
  const int64_t pstride = int64_t(lv.H) * D;
  const float* vb = value + (b * lv.S * lv.H + h) * D;
  float4 acc[NCH];
#pragma unroll
  for (int j = 0; j < NCH; ++j) acc[j] = make_float4(0.f, 0.f, 0.f, 0.f);
#pragma unroll 1
  for (int l = 0; l < lv.L; ++l) {
    const int Hl = lv.Hl[l], Wl = lv.Wl[l], st = lv.st[l];
    const bool big = int64_t(Hl) * Wl * D * 4 > 256 * 1024;
    const float* vl = vb + int64_t(st) * pstride;
    const int64_t i0 = (row * lv.L + l) * P;
    C4 c[P];
    float a[P];
#pragma unroll
    for (int p = 0; p < P; ++p) {
      const float2 xy = *reinterpret_cast<const float2*>(loc + 2 * (i0 + p));
      a[p] = weight[i0 + p];
      corners(xy.x, xy.y, Hl, Wl, st, lv.S, c[p]);
    }
#pragma unroll
    for (int p = 0; p < P; ++p)
#pragma unroll
      for (int k = 0; k < 4; ++k) {
        if (!(c[p].mask >> k & 1)) continue;
        const float cw = a[p] * c[p].w[k];
        const float* pr = vl + int64_t(c[p].idx[k]) * pstride;
#pragma unroll
        for (int j = 0; j < NCH; ++j) fma4(acc[j], cw, ld4<POL>(pr + (j * G + lane) * 4, big));
      }
  }
#pragma unroll
  for (int j = 0; j < NCH; ++j) *reinterpret_cast<float4*>(out + row * D + (j * G + lane) * 4) = acc[j];
}

// forward, persistent blocks per (b, h) plane chunk; levels with soff >= 0 read from shared memory
template <int G, int THREADS, int POL>
__global__ void __launch_bounds__(THREADS) fwd_smem(const float* __restrict__ value, const float* __restrict__ loc,
                                                    const float* __restrict__ weight, float* __restrict__ out,
                                                    int K) {
  const Lv& lv = c_lv;
  extern __shared__ float4 sm4[];
  constexpr int NCH = 8 / G;
  constexpr int P = 4;
  const int plane = blockIdx.x / K, chunk = blockIdx.x % K;
  const int64_t b = plane / lv.H, h = plane % lv.H;
  const int64_t pstride = int64_t(lv.H) * D;
  const float* vb = value + (b * lv.S * lv.H + h) * D;
  for (int l = 0; l < lv.L; ++l) {
    if (lv.soff[l] < 0) continue;
    const int n = lv.Hl[l] * lv.Wl[l] * (D / 4);
    const float* vl = vb + int64_t(lv.st[l]) * pstride;
    for (int i = threadIdx.x; i < n; i += THREADS) {
      const int pix = i >> 3, c = i & 7;
      sm4[lv.soff[l] / 4 + i] = __ldcg(reinterpret_cast<const float4*>(vl + int64_t(pix) * pstride) + c);
    }
  }
  __syncthreads();
  const int q0 = int(int64_t(chunk) * lv.Q / K), q1 = int(int64_t(chunk + 1) * lv.Q / K);
  const int lane = threadIdx.x % G;
  for (int q = q0 + threadIdx.x / G; q < q1; q += THREADS / G) {
    const int64_t row = (b * lv.Q + q) * lv.H + h;
    float4 acc[NCH];
#pragma unroll
    for (int j = 0; j < NCH; ++j) acc[j] = make_float4(0.f, 0.f, 0.f, 0.f);
#pragma unroll 1
    for (int l = 0; l < lv.L; ++l) {
      const int Hl = lv.Hl[l], Wl = lv.Wl[l], st = lv.st[l], so = lv.soff[l];
      const bool big = int64_t(Hl) * Wl * D * 4 > 256 * 1024;
      const float* vl = vb + int64_t(st) * pstride;
      const int64_t i0 = (row * lv.L + l) * P;
      C4 c[P];
      float a[P];
#pragma unroll
      for (int p = 0; p < P; ++p) {
        const float2 xy = *reinterpret_cast<const float2*>(loc + 2 * (i0 + p));
        a[p] = weight[i0 + p];
        corners(xy.x, xy.y, Hl, Wl, st, lv.S, c[p]);
      }
      if (so >= 0) {
#pragma unroll
        for (int p = 0; p < P; ++p)
#pragma unroll
          for (int k = 0; k < 4; ++k) {
            if (!(c[p].mask >> k & 1)) continue;
            const float cw = a[p] * c[p].w[k];
#pragma unroll
            for (int j = 0; j < NCH; ++j) fma4(acc[j], cw, sm4[so / 4 + c[p].idx[k] * 8 + j * G + lane]);
          }
      } else {
#pragma unroll
        for (int p = 0; p < P; ++p)
#pragma unroll
          for (int k = 0; k < 4; ++k) {
            if (!(c[p].mask >> k & 1)) continue;
            const float cw = a[p] * c[p].w[k];
            const float* pr = vl + int64_t(c[p].idx[k]) * pstride;
#pragma unroll
            for (int j = 0; j < NCH; ++j) fma4(acc[j], cw, ld4<POL>(pr + (j * G + lane) * 4, big));
          }
      }
    }
#pragma unroll
    for (int j = 0; j < NCH; ++j) *reinterpret_cast<float4*>(out + row * D + (j * G + lane) * 4) = acc[j];
  }
}

// -------------------------------------------------------------------------------------------------
// backward: one group per row; grad_value by red.global.add.v4.f32 (or shared accumulation in the
// smem variant for levels with soff >= 0)
template <int G, int POL>
__device__ __forceinline__ void bwd_level(const float* __restrict__ vl, float* __restrict__ gvl, float* smg, int64_t pstride,
                                          bool big, const float4 (&g)[8 / G], const C4 (&c)[4], const float (&a)[4],
                                          int lane, float (&gx)[4], float (&gy)[4], float (&gw)[4]) {
  constexpr int NCH = 8 / G;
#pragma unroll
  for (int p = 0; p < 4; ++p) {
    float dot[4] = {0.f, 0.f, 0.f, 0.f};
#pragma unroll
    for (int k = 0; k < 4; ++k) {
      if (!(c[p].mask >> k & 1)) continue;
      const int64_t off = int64_t(c[p].idx[k]) * pstride;
      const float cw = a[p] * c[p].w[k];
#pragma unroll
      for (int j = 0; j < NCH; ++j) {
        const int ch = (j * G + lane) * 4;
        const float4 v = ld4<POL>(vl + off + ch, big);
        dot[k] += dot4(g[j], v);
        const float4 cg = make_float4(cw * g[j].x, cw * g[j].y, cw * g[j].z, cw * g[j].w);
        if (smg) {
          float* s = smg + c[p].idx[k] * D + ch;
          atomicAdd(s + 0, cg.x);
          atomicAdd(s + 1, cg.y);
          atomicAdd(s + 2, cg.z);
          atomicAdd(s + 3, cg.w);
        } else {
          red4(gvl + off + ch, cg);
        }
      }
    }
    const float hx = 1.f - c[p].lx, hy = 1.f - c[p].ly;
    gx[p] = hy * (dot[1] - dot[0]) + c[p].ly * (dot[3] - dot[2]);
    gy[p] = hx * (dot[2] - dot[0]) + c[p].lx * (dot[3] - dot[1]);
    gw[p] = c[p].w[0] * dot[0] + c[p].w[1] * dot[1] + c[p].w[2] * dot[2] + c[p].w[3] * dot[3];
  }
}

template <int G>
__device__ __forceinline__ void bwd_write(int64_t i0, int Hl, int Wl, const float (&a)[4], const C4 (&c)[4],
                                          float (&gx)[4], float (&gy)[4], float (&gw)[4], int lane,
                                          float* __restrict__ grad_loc, float* __restrict__ grad_weight) {
#pragma unroll
  for (int p = 0; p < 4; ++p) {
    gx[p] = gsum<G>(gx[p]);
    gy[p] = gsum<G>(gy[p]);
    gw[p] = gsum<G>(gw[p]);
  }
  if (lane == 0) {
#pragma unroll
    for (int p = 0; p < 4; ++p) {
      const bool ok = c[p].mask != 0;
      grad_weight[i0 + p] = ok ? gw[p] : 0.f;
      *reinterpret_cast<float2*>(grad_loc + 2 * (i0 + p)) =
          ok ? make_float2(a[p] * gx[p] * float(Wl), a[p] * gy[p] * float(Hl)) : make_float2(0.f, 0.f);
    }
  }
}

template <int G, int ORDER, int POL, int MB = 1>
__global__ void __launch_bounds__(256, MB) bwd(const float* __restrict__ grad, const float* __restrict__ value,
                                           const float* __restrict__ loc, const float* __restrict__ weight,
                                           float* __restrict__ gv, float* __restrict__ grad_loc,
                                           float* __restrict__ grad_weight) {
  const Lv& lv = c_lv;
  constexpr int NCH = 8 / G;
  const int64_t t = int64_t(blockIdx.x) * 256 + threadIdx.x;
  const int64_t grp = t / G;
  const int64_t rows = int64_t(lv.B) * lv.Q * lv.H;
  if (grp >= rows) return;
  const int lane = int(t % G);
  int64_t b, h, q;
  b = grp / (int64_t(lv.Q) * lv.H);
  const int64_t r = grp - b * lv.Q * lv.H;
  if (ORDER == 0) {
    q = r / lv.H;
    h = r - q * lv.H;
  } else {
    h = r / lv.Q;
    q = r - h * lv.Q;
  }
  const int64_t row = (b * lv.Q + q) * lv.H + h;
  const int64_t pstride = int64_t(lv.H) * D;
  const int64_t v0 = (b * lv.S * lv.H + h) * D;
  float4 g[NCH];
#pragma unroll
  for (int j = 0; j < NCH; ++j) g[j] = *reinterpret_cast<const float4*>(grad + row * D + (j * G + lane) * 4);
#pragma unroll 1
  for (int l = 0; l < lv.L; ++l) {
    const int Hl = lv.Hl[l], Wl = lv.Wl[l], st = lv.st[l];
    const bool big = int64_t(Hl) * Wl * D * 4 > 256 * 1024;
    const int64_t i0 = (row * lv.L + l) * 4;
    C4 c[4];
    float a[4];
#pragma unroll
    for (int p = 0; p < 4; ++p) {
      const float2 xy = *reinterpret_cast<const float2*>(loc + 2 * (i0 + p));
      a[p] = weight[i0 + p];
      corners(xy.x, xy.y, Hl, Wl, st, lv.S, c[p]);
    }
    float gx[4], gy[4], gw[4];
    bwd_level<G, POL>(value + v0 + int64_t(st) * pstride, gv + v0 + int64_t(st) * pstride, nullptr, pstride, big, g, c,
                      a, lane, gx, gy, gw);
    bwd_write<G>(i0, Hl, Wl, a, c, gx, gy, gw, lane, grad_loc, grad_weight);
  }
}

template <int G, int THREADS, int POL>
__global__ void __launch_bounds__(THREADS) bwd_smem(const float* __restrict__ grad, const float* __restrict__ value,
                                                    const float* __restrict__ loc, const float* __restrict__ weight,
                                                    float* __restrict__ gv, float* __restrict__ grad_loc,
                                                    float* __restrict__ grad_weight, int K, int smem_floats) {
  const Lv& lv = c_lv;
  extern __shared__ float4 sm4[];
  float* smf = reinterpret_cast<float*>(sm4);
  constexpr int NCH = 8 / G;
  const int plane = blockIdx.x / K, chunk = blockIdx.x % K;
  const int64_t b = plane / lv.H, h = plane % lv.H;
  const int64_t pstride = int64_t(lv.H) * D;
  const int64_t v0 = (b * lv.S * lv.H + h) * D;
  for (int i = threadIdx.x; i < smem_floats / 4; i += THREADS) sm4[i] = make_float4(0.f, 0.f, 0.f, 0.f);
  __syncthreads();
  const int q0 = int(int64_t(chunk) * lv.Q / K), q1 = int(int64_t(chunk + 1) * lv.Q / K);
  const int lane = threadIdx.x % G;
  for (int q = q0 + threadIdx.x / G; q < q1; q += THREADS / G) {
    const int64_t row = (b * lv.Q + q) * lv.H + h;
    float4 g[NCH];
#pragma unroll
    for (int j = 0; j < NCH; ++j) g[j] = *reinterpret_cast<const float4*>(grad + row * D + (j * G + lane) * 4);
#pragma unroll 1
    for (int l = 0; l < lv.L; ++l) {
      const int Hl = lv.Hl[l], Wl = lv.Wl[l], st = lv.st[l], so = lv.soff[l];
      const bool big = int64_t(Hl) * Wl * D * 4 > 256 * 1024;
      const int64_t i0 = (row * lv.L + l) * 4;
      C4 c[4];
      float a[4];
#pragma unroll
      for (int p = 0; p < 4; ++p) {
        const float2 xy = *reinterpret_cast<const float2*>(loc + 2 * (i0 + p));
        a[p] = weight[i0 + p];
        corners(xy.x, xy.y, Hl, Wl, st, lv.S, c[p]);
      }
      float gx[4], gy[4], gw[4];
      bwd_level<G, POL>(value + v0 + int64_t(st) * pstride, gv + v0 + int64_t(st) * pstride,
                        so >= 0 ? smf + so : nullptr, pstride, big, g, c, a, lane, gx, gy, gw);
      bwd_write<G>(i0, Hl, Wl, a, c, gx, gy, gw, lane, grad_loc, grad_weight);
    }
  }
  __syncthreads();
  for (int l = 0; l < lv.L; ++l) {
    if (lv.soff[l] < 0) continue;
    const int n = lv.Hl[l] * lv.Wl[l] * (D / 4);
    float* gl = gv + v0 + int64_t(lv.st[l]) * pstride;
    for (int i = threadIdx.x; i < n; i += THREADS) {
      const int pix = i >> 3, c = i & 7;
      red4(gl + int64_t(pix) * pstride + c * 4, sm4[lv.soff[l] / 4 + i]);
    }
  }
}

Lv make_lv(const torch::Tensor& value, const std::vector<int64_t>& shapes, int64_t Q, const std::vector<int64_t>& soff) {
  Lv lv{};
  lv.L = int(shapes.size() / 2);
  TORCH_CHECK(lv.L <= 4);
  int st = 0;
  for (int l = 0; l < lv.L; ++l) {
    lv.Hl[l] = int(shapes[2 * l]);
    lv.Wl[l] = int(shapes[2 * l + 1]);
    lv.st[l] = st;
    st += lv.Hl[l] * lv.Wl[l];
    lv.soff[l] = soff.empty() ? -1 : int(soff[l]);
  }
  lv.B = int(value.size(0));
  lv.S = int(value.size(1));
  lv.H = int(value.size(2));
  lv.Q = int(Q);
  TORCH_CHECK(value.size(3) == D && st == lv.S);
  return lv;
}

#define FWD_CASE(G, O, P)                                                                       \
  if (g == G && order == O && pol == P)                                                         \
    fwd<G, O, P><<<unsigned((rows * G + 255) / 256), 256, 0, stream>>>(                         \
        value.data_ptr<float>(), loc.data_ptr<float>(), weight.data_ptr<float>(), out.data_ptr<float>()), ok = true;

torch::Tensor forward(torch::Tensor value, std::vector<int64_t> shapes, torch::Tensor loc, torch::Tensor weight,
                      int64_t g, int64_t order, int64_t pol, int64_t smem_k, int64_t threads, std::vector<int64_t> soff,
                      int64_t smem_floats) {
  const int64_t Q = loc.size(1);
  Lv lv = make_lv(value, shapes, Q, soff);
  auto out = torch::empty({value.size(0), Q, value.size(2) * D}, value.options());
  const int64_t rows = int64_t(lv.B) * Q * lv.H;
  auto stream = DSX_STREAM;
  cudaMemcpyToSymbolAsync(c_lv, &lv, sizeof(Lv), 0, cudaMemcpyHostToDevice, stream);
  bool ok = false;
  if (smem_k == 0) {
    FWD_CASE(8, 1, 1) FWD_CASE(4, 0, 0) FWD_CASE(4, 0, 1) FWD_CASE(4, 0, 4) FWD_CASE(2, 0, 1) FWD_CASE(8, 0, 1)
    FWD_CASE(4, 1, 1)
  }
  TORCH_CHECK(ok, "no such variant");
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return out;
}

std::vector<torch::Tensor> backward(torch::Tensor grad, torch::Tensor value, std::vector<int64_t> shapes,
                                    torch::Tensor loc, torch::Tensor weight, int64_t g, int64_t order, int64_t pol,
                                    int64_t smem_k, int64_t threads, std::vector<int64_t> soff, int64_t smem_floats) {
  const int64_t Q = loc.size(1);
  Lv lv = make_lv(value, shapes, Q, soff);
  auto gv = torch::zeros_like(value);
  auto gl = torch::empty_like(loc);
  auto gw = torch::empty_like(weight);
  const int64_t rows = int64_t(lv.B) * Q * lv.H;
  auto stream = DSX_STREAM;
  cudaMemcpyToSymbolAsync(c_lv, &lv, sizeof(Lv), 0, cudaMemcpyHostToDevice, stream);
  bool ok = false;
  if (smem_k == 0) {
#define BC(G, O, P)                                                                                        \
    if (g == G && order == O && pol == P)                                                                  \
      bwd<G, O, P><<<unsigned((rows * G + 255) / 256), 256, 0, stream>>>(                                  \
          grad.data_ptr<float>(), value.data_ptr<float>(), loc.data_ptr<float>(), weight.data_ptr<float>(), \
          gv.data_ptr<float>(), gl.data_ptr<float>(), gw.data_ptr<float>()), ok = true;
    BC(8, 1, 0) BC(8, 0, 1) BC(4, 0, 1)
#undef BC
  }
  TORCH_CHECK(ok, "no such variant");
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return {gv, gl, gw};
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &forward);
  m.def("backward", &backward);
}
