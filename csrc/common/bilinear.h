// Bilinear sampling of one deformable-attention sample, shared by the CPU and CUDA kernels of
// deform_sample (so the CPU tests exercise exactly the corner logic the GPU runs).
//
// Convention (Deformable-DETR, = grid_sample(align_corners=False, padding_mode="zeros") on 2*loc-1):
// the pixel coordinate is x = loc_x * W - 0.5, y = loc_y * H - 0.5; the corners are
// (floor(y), floor(x)) .. (floor(y)+1, floor(x)+1); a corner outside the level reads 0. The
// floor convention is grid_sample's, including its one-sided derivative on the support boundary
// (x == -1 exactly still gets a gradient through the x0+1 == 0 column; x == W gets none). A sample
// with no corner inside (|x| or |y| far outside, NaN or Inf) contributes 0 and gets 0 gradient.
//
// Memory safety without a host check: the CUDA path never reads spatial_shapes on the host, so a
// level whose (H, W, start) is inconsistent with value's S is skipped whole: deform_level_fits says
// whether every pixel of the level lies in [0, S), and only such levels are sampled. The corner
// indices are then relative to the level start and need no bounds check of their own. With
// H, W <= S < 2^31 the products below cannot overflow int64.
#pragma once

#include <cmath>
#include <cstdint>

#include "common/macros.h"

namespace fourdrvo {

FDR_HD bool deform_level_fits(int64_t H, int64_t W, int64_t start, int64_t S) {
  return H >= 1 && W >= 1 && H <= S && W <= S && start >= 0 && start < S && H * W <= S - start;
}

// Corner k = 2*dy + dx: 0 = (y0, x0), 1 = (y0, x1), 2 = (y1, x0), 3 = (y1, x1).
template <typename acc_t>
struct BilinearCorners {
  int idx[4];  // pixel index inside the level (y * W + x, add the level start for value's S axis); only
               // where `mask` has bit k
  acc_t w[4];  // bilinear weights, 0 where the corner is invalid
  acc_t lx, ly;  // fractional offsets x - x0, y - y0 (the backward needs them)
  int mask;      // bit k set: corner k is inside the level
};

// No corner: mask 0 and every weight and offset 0, so a caller may run the backward formulas on it.
template <typename acc_t>
FDR_HD void clear_corners(BilinearCorners<acc_t>& c) {
  for (int k = 0; k < 4; ++k) c.idx[k] = 0, c.w[k] = acc_t(0);
  c.lx = c.ly = acc_t(0);
  c.mask = 0;
}

FDR_HD float floor_acc(float v) {
#if defined(__CUDA_ARCH__)
  return floorf(v);
#else
  return std::floor(v);
#endif
}
FDR_HD double floor_acc(double v) {
#if defined(__CUDA_ARCH__)
  return ::floor(v);
#else
  return std::floor(v);
#endif
}

// Fills c for the sample at normalised (loc_x, loc_y) of a level of H x W pixels. Returns false
// (and cleared corners) when no corner is inside (the sample contributes nothing and gets no gradient). The
// caller must have checked deform_level_fits for the level.
template <typename acc_t>
FDR_HD bool bilinear_corners(acc_t loc_x, acc_t loc_y, int64_t H, int64_t W, BilinearCorners<acc_t>& c) {
  const acc_t x = loc_x * acc_t(W) - acc_t(0.5);
  const acc_t y = loc_y * acc_t(H) - acc_t(0.5);
  // Written so that NaN fails: only samples with a corner possibly inside go on, which also keeps
  // the float -> int conversions below in range.
  if (!(x >= acc_t(-1) && x < acc_t(W) && y >= acc_t(-1) && y < acc_t(H))) {
    clear_corners(c);
    return false;
  }
  const acc_t fx = floor_acc(x), fy = floor_acc(y);
  // -1 <= x0 < W and -1 <= y0 < H; an in-level corner index is < H * W <= S < 2^31 (an int), the
  // others are computed in int64 (y0 + 1 = H may reach past 2^31) and dropped
  const int64_t x0 = int64_t(fx), y0 = int64_t(fy);
  c.lx = x - fx;
  c.ly = y - fy;
  const acc_t hx = acc_t(1) - c.lx, hy = acc_t(1) - c.ly;
  const bool vx0 = x0 >= 0, vx1 = x0 + 1 < W, vy0 = y0 >= 0, vy1 = y0 + 1 < H;
  const int64_t base = y0 * W + x0;
  const int64_t off[4] = {base, base + 1, base + W, base + W + 1};
  const bool ok[4] = {vy0 && vx0, vy0 && vx1, vy1 && vx0, vy1 && vx1};
  const acc_t ww[4] = {hy * hx, hy * c.lx, c.ly * hx, c.ly * c.lx};
  c.mask = 0;
#if defined(__CUDACC__)
#pragma unroll
#endif
  for (int k = 0; k < 4; ++k) {
    c.idx[k] = ok[k] ? int(off[k]) : 0;
    c.w[k] = ok[k] ? ww[k] : acc_t(0);
    c.mask |= ok[k] ? (1 << k) : 0;
  }
  return c.mask != 0;
}

// d(sum_k w_k v_k)/dx and /dy from the four corner values (0 for invalid corners):
// dx = (1-ly)(v1 - v0) + ly (v3 - v2), dy = (1-lx)(v2 - v0) + lx (v3 - v1), in pixel units.
template <typename acc_t>
FDR_HD void bilinear_grad_xy(const BilinearCorners<acc_t>& c, const acc_t v[4], acc_t& gx, acc_t& gy) {
  const acc_t hx = acc_t(1) - c.lx, hy = acc_t(1) - c.ly;
  gx = hy * (v[1] - v[0]) + c.ly * (v[3] - v[2]);
  gy = hx * (v[2] - v[0]) + c.lx * (v[3] - v[1]);
}

}  // namespace fourdrvo
