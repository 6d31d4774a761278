// The uniform grid of knn's spatial search (D = 3), shared by the CPU (cpu/knn.cpp) and CUDA
// (cuda/knn.cu) kernels: how the cell edge is chosen, which cell a point falls in, the distance
// bounds that let a query skip cells, and the ring-by-ring search itself. Both sides build the grid
// by the same rules and search it with this code, so the CPU tests exercise the traversal the GPU
// runs. The grid only decides which references a query looks at; every candidate is then judged by
// its exact (distance, index) pair, so the result is the brute force's whatever the grid.
#pragma once

#include <math.h>

#include <cstdint>
#include <limits>

#include "common/macros.h"

namespace fourdrvo {

// Mean references per grid cell a point sees: a query's 27 nearest cells then hold a few dozen,
// about what k = 16 needs (1, 2, 4 and 8 were within the CPU machine's noise at 4 x 4096^2, k = 16;
// 1 was slower at 8 x 4096^2).
constexpr double kKnnPointsPerCell = 2.0;
// Memory bound of the grid: cells per reference point at most (so at most 4 N + 8 cells).
constexpr double kKnnMaxCellsPerPoint = 4.0;

FDR_HD int64_t knn_grid_max_cells(int64_t n) { return int64_t(kKnnMaxCellsPerPoint * double(n)) + 8; }

// A bound on squared distances in acc_t, loosened so that it is below every distance sqdist can
// round to for points it bounds: a relative margin far above sqdist's few ulps and an absolute
// one for squares that underflow. `lb` is the exact-arithmetic bound computed in double.
template <typename acc_t>
FDR_HD double knn_safe_lower_bound(double lb) {
  const double eps = std::numeric_limits<acc_t>::epsilon();
  return lb * (1.0 - 64 * eps) - 16 * double(std::numeric_limits<acc_t>::min());
}

// Geometry of one cloud's grid: cubic cells of edge h from lo, dims cells per axis, z fastest.
struct KnnGridGeom {
  double lo[3] = {0, 0, 0};
  double h = 1, inv_h = 1;
  double slack = 0;  // per-axis slop of a cell's bounds: a point's cell comes from rounded arithmetic
  int64_t dims[3] = {1, 1, 1};

  FDR_HD int64_t cells() const { return dims[0] * dims[1] * dims[2]; }

  FDR_HD int64_t cell_of(double v, int j) const {
    const double c = floor((v - lo[j]) * inv_h);
    return c <= 0 ? 0 : (c >= double(dims[j] - 1) ? dims[j] - 1 : int64_t(c));
  }

  FDR_HD int64_t cell_id(double x, double y, double z) const {
    return (cell_of(x, 0) * dims[1] + cell_of(y, 1)) * dims[2] + cell_of(z, 2);
  }

  // Fixes h (and inv_h, slack, dims) after the cap on the cell count: at most
  // knn_grid_max_cells(nf) cells, whatever h came in as.
  FDR_HD void set_edge(double h_in, const double ext[3], int64_t nf) {
    h = h_in;
    for (;;) {
      double n = 1;
      for (int j = 0; j < 3; ++j) n *= floor(ext[j] / h) + 1;
      if (n <= kKnnMaxCellsPerPoint * double(nf) + 8) break;
      h *= 1.25;
    }
    inv_h = 1.0 / h;
    slack = 1e-4 * h;
    for (int j = 0; j < 3; ++j) dims[j] = int64_t(floor(ext[j] / h)) + 1;
  }

  // Squared distance bound from q to the slab of cells with index c along axis j.
  FDR_HD double axis_bound(double qj, int j, int64_t c) const {
    // The outermost cells also hold points past the grid's nominal edge (clamped): unbounded there.
    const double below = c > 0 ? lo[j] + double(c) * h - slack - qj : 0.0;
    const double above = c < dims[j] - 1 ? qj - (lo[j] + double(c + 1) * h + slack) : 0.0;
    double e = below > above ? below : above;
    e = e > 0.0 ? e : 0.0;
    return e * e;
  }
};

// The first cell edge of a cloud of nf finite points whose box has extents ext: cells over the box
// hold kKnnPointsPerCell points on average; an axis narrower than h counts as one cell, so flat or
// linear clouds get 2-D or 1-D grids.
FDR_HD double knn_grid_initial_edge(const double ext[3], int64_t nf) {
  const double want = double(nf) / kKnnPointsPerCell > 1.0 ? double(nf) / kKnnPointsPerCell : 1.0;
  double max_ext = ext[0];
  for (int j = 1; j < 3; ++j) max_ext = ext[j] > max_ext ? ext[j] : max_ext;
  double h = max_ext > 0 ? max_ext : 1.0;
  for (int pass = 0; pass < 3 && max_ext > 0; ++pass) {
    double vol = 1;
    int wide = 0;
    for (int j = 0; j < 3; ++j)
      if (ext[j] >= h) {
        vol *= ext[j];
        ++wide;
      }
    if (wide == 0) break;
    const double hn = pow(vol / want, 1.0 / wide);
    if (!(hn > 0) || !isfinite(hn)) break;
    h = hn;
  }
  return h;
}

// Clouds are rarely uniform in their box (a dense core, sparse outskirts), so h is refined from the
// mean occupancy a point sees (occ: sum of squared cell counts / points): up to two rescalings
// towards kKnnPointsPerCell, never above the cell cap. Returns true when the grid of this pass is
// final, else rescales h for another pass.
FDR_HD bool knn_grid_refine(int pass, double occ, int64_t ncell, int64_t nf, double& h) {
  if (pass == 2 || occ <= 2 * kKnnPointsPerCell || double(ncell) >= kKnnMaxCellsPerPoint * double(nf)) return true;
  h *= cbrt(kKnnPointsPerCell / occ);
  return false;
}

// The exact search of one query q over a grid: rings of cells around q's own, each cell or row of
// cells skipped when even its distance bound (loosened beyond rounding) is strictly above the
// current bound, and the search ends once everything unvisited is. `cell_start[c]..cell_start[c+1]`
// are the sorted points of cell c; `bound()` is the current k-th distance (+inf while fewer than k);
// `scan(s0, s1)` offers the sorted points [s0, s1) to the top-k. Ties with the bound are visited.
template <typename acc_t, typename Start, typename Bound, typename Scan>
FDR_HD void knn_grid_search(const KnnGridGeom& g, const Start* cell_start, const acc_t* q, Bound&& bound,
                            Scan&& scan) {
  int64_t qc[3];
  int64_t rmax = 0;
  for (int j = 0; j < 3; ++j) {
    qc[j] = g.cell_of(double(q[j]), j);
    const int64_t lo_side = qc[j], hi_side = g.dims[j] - 1 - qc[j];
    rmax = lo_side > rmax ? lo_side : rmax;
    rmax = hi_side > rmax ? hi_side : rmax;
  }
  for (int64_t ring = 0; ring <= rmax; ++ring) {
    if (ring > 0) {
      // Everything unvisited lies outside the cube of rings < `ring`, i.e. in a cell past one of
      // its faces; such a point is at least that face's distance away, less the cell slack.
      double o = std::numeric_limits<double>::infinity();
      for (int j = 0; j < 3; ++j) {
        const double qj = double(q[j]);
        if (qc[j] - (ring - 1) > 0) {
          const double f = qj - (g.lo[j] + double(qc[j] - ring + 1) * g.h) - g.slack;
          o = f < o ? f : o;
        }
        if (qc[j] + (ring - 1) < g.dims[j] - 1) {
          const double f = (g.lo[j] + double(qc[j] + ring) * g.h) - qj - g.slack;
          o = f < o ? f : o;
        }
      }
      o = o > 0.0 ? o : 0.0;
      if (knn_safe_lower_bound<acc_t>(o * o) > double(bound())) return;
    }
    int64_t c0[3], c1[3];
    for (int j = 0; j < 3; ++j) {
      c0[j] = qc[j] - ring > 0 ? qc[j] - ring : 0;
      c1[j] = qc[j] + ring < g.dims[j] - 1 ? qc[j] + ring : g.dims[j] - 1;
    }
    // Cells are z-fastest, so the cells of one (x, y) over a z range are one contiguous run of
    // points. A row or cell is skipped when even its axis-wise bound exceeds the k-th distance.
    for (int64_t x = c0[0]; x <= c1[0]; ++x) {
      const double ex = g.axis_bound(double(q[0]), 0, x);
      if (knn_safe_lower_bound<acc_t>(ex) > double(bound())) continue;
      const bool xe = x == qc[0] - ring || x == qc[0] + ring;
      for (int64_t y = c0[1]; y <= c1[1]; ++y) {
        const double exy = ex + g.axis_bound(double(q[1]), 1, y);
        if (knn_safe_lower_bound<acc_t>(exy) > double(bound())) continue;
        const int64_t row = (x * g.dims[1] + y) * g.dims[2];
        if (xe || y == qc[1] - ring || y == qc[1] + ring) {
          // A face row of the ring's cube: every z. The passing z form one interval (the bound
          // grows away from the query's cell), found from both ends.
          int64_t za = c0[2], zb = c1[2];
          const double lim = double(bound());
          while (za <= zb && knn_safe_lower_bound<acc_t>(exy + g.axis_bound(double(q[2]), 2, za)) > lim) ++za;
          while (zb >= za && knn_safe_lower_bound<acc_t>(exy + g.axis_bound(double(q[2]), 2, zb)) > lim) --zb;
          if (za <= zb) scan(int64_t(cell_start[row + za]), int64_t(cell_start[row + zb + 1]));
        } else {
          // Inside the cube's x-y square: only the two z ends are new.
          for (int e = 0; e < 2; ++e) {
            const int64_t z = e == 0 ? qc[2] - ring : qc[2] + ring;
            if (z < 0 || z >= g.dims[2]) continue;
            if (knn_safe_lower_bound<acc_t>(exy + g.axis_bound(double(q[2]), 2, z)) > double(bound())) continue;
            scan(int64_t(cell_start[row + z]), int64_t(cell_start[row + z + 1]));
          }
        }
      }
    }
  }
}

}  // namespace fourdrvo
