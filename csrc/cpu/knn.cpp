// knn and its backward on the CPU.
//
// Forward: parallel over queries with torch::stable::parallel_for; each query keeps exactly its k
// smallest (distance, index) pairs whatever order the candidates come in (a sorted array for
// k <= 32, a max-heap beyond), so ties go to the smaller index as on CUDA (whose ascending scan
// keeps the same set). For D = 3 the references of each cloud are also bucketed into a uniform
// grid of cubic cells (counting sort, the cell size refined from the occupancy the points see),
// the queries are taken in cell order, and each query starts from a bound on its k-th distance:
// the smaller of its predecessor's k-th distance plus the step between them (triangle inequality)
// and the farthest of the predecessor's k neighbours from it (k points of the cloud); candidates
// beyond it are never inserted. Then one of two exact searches, chosen by the cloud size:
//  * brute force (small clouds, any D): the references are read in blocks, the distances of one
//    query to a block are formed in a plain loop over structure-of-arrays coordinates (the
//    compiler vectorises it), the block's candidates below the bound are gathered without a
//    branch, and only those still below the current bound are inserted;
//  * the grid (D = 3, large clouds): a query visits rings of cells around its own and stops once
//    everything unvisited is farther than its k-th neighbour (or its starting bound). Rows and cells are skipped only when their distance
//    bound, loosened well beyond float rounding, is strictly above the current bound, so ties are
//    found; a query that ends with fewer than k below its starting bound searches again without.
// Every distance is common/distance.h's sqdist in coordinate order (the same float as CUDA and
// fourdrvo_ops.reference), so both paths return the brute force's indices and distances.
// Backward: d(dist2)/dq = 2 (q - r), d(dist2)/dr = -2 (q - r); parallel over the batch so each
// thread owns its clouds' gradient rows: a fixed summation order, deterministic by construction.

#include <algorithm>
#include <cmath>
#include <limits>
#include <tuple>
#include <type_traits>
#include <vector>

#include "common/distance.h"
#include "common/knn_checks.h"
#include "common/knn_grid.h"

namespace fourdrvo {
namespace {

// References per block of the brute force: a block's distances (1 KiB in float) and coordinates
// stay in L1 while its candidates are filtered.
constexpr int64_t kKnnRefBlock = 256;
// Clouds with at least this many references (D = 3) take the grid search: below it visiting
// cells costs more than scanning every reference (benchmarks/op_cases/cpu_peers.py's sizes on the
// 2-core benchmark machine, docs/benchmarks/cpu-2core.md: the brute force was as fast at 256
// references and slower at 512, k = 16).
constexpr int64_t kKnnGridMinRefs = 384;
// ... and only while k is small next to the cloud: a k that is a large share of the references
// makes every query visit most cells, where the plain scan is cheaper.
constexpr int64_t kKnnGridMaxKShare = 8;  // grid only when k * kKnnGridMaxKShare <= N
// Calls with fewer queries in all (D = 3) run on one thread: each parallel region waits for its
// slowest thread, and on the shared 2-core benchmark machine 8 x 256 queries (k = 16, 256
// references) took twice as long on two threads as on one.
constexpr int64_t kKnnMinParallelQueries = 4096;
template <typename acc_t>
acc_t point_dist(const acc_t* q, const acc_t* r, int64_t D) {
  return D == 3 ? sqdist<3>(q, r) : sqdist_dyn(q, 1, r, 1, int(D));
}

// The k best candidates of one query, exactly the k smallest (distance, index) pairs whatever
// order the candidates come in (the grid visits cells, not indices), which is what the ascending
// scan with ties to the smaller index keeps. KT > 0 (k <= 32): a sorted array on the stack, a
// candidate inserted by shifting the larger ones up; for such k this beats a heap (no heap sort
// at the end, short predictable shifts, since most admitted candidates land near the end).
// KT == 0 (any k): a max-heap ordered by (distance, index), its root the current k-th neighbour.
template <int KT, typename acc_t>
struct TopK {
  static constexpr bool kSorted = KT > 0;
  acc_t fd[KT > 0 ? KT : 1];
  int64_t fi[KT > 0 ? KT : 1];
  std::vector<acc_t> vd;
  std::vector<int64_t> vi;
  acc_t* d;
  int64_t* i;
  int64_t k;
  int64_t size = 0;
  // A known upper bound of the k-th distance (+inf: none): nothing farther is needed.
  acc_t cap = std::numeric_limits<acc_t>::infinity();
  explicit TopK(int64_t k_) : vd(KT > 0 ? 0 : k_), vi(KT > 0 ? 0 : k_), k(KT > 0 ? KT : k_) {
    d = KT > 0 ? fd : vd.data();
    i = KT > 0 ? fi : vi.data();
  }
  void reset() {
    size = 0;
    cap = std::numeric_limits<acc_t>::infinity();
  }
  bool full() const { return size == k; }
  // The current k-th distance (the largest kept).
  acc_t kth() const { return kSorted ? d[k - 1] : d[0]; }
  // The distance a candidate must not exceed to be needed (cap while not full).
  acc_t bound() const { return size == k && kth() < cap ? kth() : cap; }
  static bool less(acc_t da, int64_t ia, acc_t db, int64_t ib) { return da < db || (da == db && ia < ib); }
  // A non-finite distance never enters, as in the brute force (its empty slots are +inf).
  void push(acc_t dist, int64_t idx) {
    if (!(dist < std::numeric_limits<acc_t>::infinity())) return;
    if constexpr (kSorted) {
      int64_t c;
      if (size < k) {
        c = size++;
      } else {
        if (!less(dist, idx, d[k - 1], i[k - 1])) return;
        c = k - 1;
      }
      while (c > 0 && less(dist, idx, d[c - 1], i[c - 1])) {
        d[c] = d[c - 1];
        i[c] = i[c - 1];
        --c;
      }
      d[c] = dist;
      i[c] = idx;
      return;
    } else {
      if (size < k) {
        int64_t c = size++;
        while (c > 0) {  // sift up
          const int64_t p = (c - 1) / 2;
          if (!less(d[p], i[p], dist, idx)) break;
          d[c] = d[p];
          i[c] = i[p];
          c = p;
        }
        d[c] = dist;
        i[c] = idx;
        return;
      }
      if (!less(dist, idx, d[0], i[0])) return;
      sift_down(0, size, dist, idx);
    }
  }
  // push() for a candidate below bound() whose index is above every kept one (the brute force's
  // ascending scan): no index comparison, a tie stays behind the equal distances. The heap (KT ==
  // 0) takes it through push().
  void push_ascending(acc_t dist, int64_t idx) {
    if constexpr (kSorted) {
      int64_t c = size < k ? size++ : k - 1;
      while (c > 0 && dist < d[c - 1]) {
        d[c] = d[c - 1];
        i[c] = i[c - 1];
        --c;
      }
      d[c] = dist;
      i[c] = idx;
    } else {
      push(dist, idx);
    }
  }
  // Places (dist, idx) at hole `c` of the heap d[0, n) and sifts it down.
  void sift_down(int64_t c, int64_t n, acc_t dist, int64_t idx) {
    for (;;) {
      int64_t ch = 2 * c + 1;
      if (ch >= n) break;
      if (ch + 1 < n && less(d[ch], i[ch], d[ch + 1], i[ch + 1])) ++ch;
      if (!less(dist, idx, d[ch], i[ch])) break;
      d[c] = d[ch];
      i[c] = i[ch];
      c = ch;
    }
    d[c] = dist;
    i[c] = idx;
  }
  // Writes the neighbours ascending by (distance, index), then the padding (-1, +inf); empties it.
  template <typename out_t>
  void write(out_t* dout, int64_t* iout) {
    for (int64_t s = size; s < k; ++s) {
      iout[s] = -1;
      dout[s] = static_cast<out_t>(std::numeric_limits<acc_t>::infinity());
    }
    if constexpr (kSorted) {
      for (int64_t s = 0; s < size; ++s) {
        dout[s] = static_cast<out_t>(d[s]);
        iout[s] = i[s];
      }
    } else {
      for (int64_t n = size; n > 0; --n) {  // heap sort: the root is the largest left
        dout[n - 1] = static_cast<out_t>(d[0]);
        iout[n - 1] = i[0];
        if (n > 1) sift_down(0, n - 1, d[n - 1], i[n - 1]);
      }
    }
    reset();
  }
};

// The margins of knn_safe_lower_bound (common/knn_grid.h) the other way: above every distance
// sqdist can round to for points whose exact squared distance is at most `ub`.
template <typename acc_t>
double safe_upper_bound(double ub) {
  const double eps = std::numeric_limits<acc_t>::epsilon();
  return ub * (1.0 + 64 * eps) + 16 * double(std::numeric_limits<acc_t>::min());
}

// Uniform grid over the finite references [0, nr) of one cloud (D = 3), built by the rules of
// common/knn_grid.h and searched with its knn_grid_search (the CUDA grid's code).
template <typename acc_t>
struct KnnGrid {
  KnnGridGeom geom;
  std::vector<int64_t> cell_start;  // cell c holds sorted points [cell_start[c], cell_start[c + 1])
  std::vector<acc_t> xs, ys, zs;    // coordinates, sorted by cell (ascending index within a cell)
  std::vector<int64_t> ids;         // reference index of each sorted point

  int64_t cell_id(const acc_t* p) const { return geom.cell_id(double(p[0]), double(p[1]), double(p[2])); }

  void build(const acc_t* r, int64_t nr) {
    std::vector<int64_t> fin;
    fin.reserve(nr);
    double lo[3], hi[3];
    for (int j = 0; j < 3; ++j) {
      lo[j] = std::numeric_limits<double>::infinity();
      hi[j] = -std::numeric_limits<double>::infinity();
    }
    for (int64_t n = 0; n < nr; ++n) {
      const acc_t* p = r + n * 3;
      if (!(is_finite_val(p[0]) && is_finite_val(p[1]) && is_finite_val(p[2]))) continue;
      fin.push_back(n);
      for (int j = 0; j < 3; ++j) {
        lo[j] = std::min(lo[j], double(p[j]));
        hi[j] = std::max(hi[j], double(p[j]));
      }
    }
    const int64_t nf = int64_t(fin.size());
    geom = KnnGridGeom();
    if (nf == 0) {
      cell_start.assign(2, 0);
      xs.clear(), ys.clear(), zs.clear(), ids.clear();
      return;
    }
    double ext[3];
    for (int j = 0; j < 3; ++j) {
      geom.lo[j] = lo[j];
      ext[j] = hi[j] - lo[j];
    }
    double h = knn_grid_initial_edge(ext, nf);
    std::vector<int64_t> cid(nf);
    for (int pass = 0;; ++pass) {
      geom.set_edge(h, ext, nf);
      const int64_t ncell = geom.cells();
      cell_start.assign(ncell + 1, 0);
      for (int64_t t = 0; t < nf; ++t) {
        const int64_t c = cell_id(r + fin[t] * 3);
        cid[t] = c;
        ++cell_start[c + 1];
      }
      double occ = 0;
      for (int64_t c = 1; c <= ncell; ++c) occ += double(cell_start[c]) * double(cell_start[c]);
      occ /= double(nf);
      h = geom.h;
      if (knn_grid_refine(pass, occ, ncell, nf, h)) break;
    }
    const int64_t ncell = geom.cells();
    for (int64_t c = 0; c < ncell; ++c) cell_start[c + 1] += cell_start[c];
    std::vector<int64_t> pos(cell_start.begin(), cell_start.end() - 1);
    xs.resize(nf), ys.resize(nf), zs.resize(nf), ids.resize(nf);
    for (int64_t t = 0; t < nf; ++t) {  // stable: ascending index within each cell
      const int64_t s = pos[cid[t]]++;
      const acc_t* p = r + fin[t] * 3;
      xs[s] = p[0], ys[s] = p[1], zs[s] = p[2];
      ids[s] = fin[t];
    }
  }

  template <int KT>
  void query(const acc_t* q, TopK<KT, acc_t>& top) const {
    knn_grid_search<acc_t>(geom, cell_start.data(), q, [&] { return top.bound(); },
                           [&](int64_t s0, int64_t s1) { scan(q, s0, s1, top); });
  }

  template <int KT>
  void scan(const acc_t* q, int64_t s0, int64_t s1, TopK<KT, acc_t>& top) const {
    acc_t bnd = top.bound();
    for (int64_t s = s0; s < s1; ++s) {
      const acc_t p[3] = {xs[s], ys[s], zs[s]};
      const acc_t d = sqdist<3>(q, p);
      if (d <= bnd) {
        top.push(d, ids[s]);
        bnd = top.bound();
      }
    }
  }
};

template <typename acc_t, int KT>
void brute_query(const acc_t* qq, const acc_t* rb, const acc_t* rsoa, int64_t N, int64_t nr, int64_t D,
                 TopK<KT, acc_t>& top) {
  if (D != 3) {
    // A non-finite reference point gives a non-finite distance, which topk rejects.
    for (int64_t n = 0; n < nr; ++n) top.push(point_dist(qq, rb + n * D, D), n);
    return;
  }
  const acc_t* xs = rsoa;
  const acc_t* ys = rsoa + N;
  const acc_t* zs = rsoa + 2 * N;
  const acc_t q0 = qq[0], q1 = qq[1], q2 = qq[2];
  acc_t dist[kKnnRefBlock];
  int64_t cand[kKnnRefBlock];
  acc_t bnd = top.bound();
  for (int64_t n0 = 0; n0 < nr; n0 += kKnnRefBlock) {
    const int64_t len = std::min(kKnnRefBlock, nr - n0);
    // sqdist<3>'s order: ((d0*d0) + d1*d1) + d2*d2, each rounded (no contraction, see setup.py).
    for (int64_t t = 0; t < len; ++t) {
      const acc_t d0 = q0 - xs[n0 + t], d1 = q1 - ys[n0 + t], d2 = q2 - zs[n0 + t];
      dist[t] = (d0 * d0 + d1 * d1) + d2 * d2;
    }
    // The block's candidates below the bound, gathered without a branch (which half of them would
    // mispredict); with a tight starting bound only a few more than k remain for the insertion.
    int64_t nc = 0;
    for (int64_t t = 0; t < len; ++t) {
      cand[nc] = t;
      nc += dist[t] < bnd;
    }
    for (int64_t j = 0; j < nc; ++j) {
      const acc_t v = dist[cand[j]];
      if (v < bnd) {  // ascending index: a tie with the k-th never enters
        top.push_ascending(v, n0 + cand[j]);
        bnd = top.bound();
      }
    }
  }
}

std::tuple<Tensor, Tensor> knn_cpu(const Tensor& query_in, const Tensor& ref_in, int64_t k,
                                           const std::optional<Tensor>& qlen,
                                           const std::optional<Tensor>& rlen) {
  check_knn_args(query_in, ref_in, k, qlen, rlen);
  const int64_t B = query_in.size(0), M = query_in.size(1), N = ref_in.size(1), D = query_in.size(2);
  Tensor dist = empty_k_output({B, M, k}, options(query_in), k);
  Tensor idx = empty_k_output({B, M, k}, options(query_in).dtype(kLong), k);
  Tensor ql = qlen.has_value() ? contig(*qlen) : Tensor();
  Tensor rl = rlen.has_value() ? contig(*rlen) : Tensor();
  const int64_t* qlp = ql.defined() ? ql.const_data_ptr<int64_t>() : nullptr;
  const int64_t* rlp = rl.defined() ? rl.const_data_ptr<int64_t>() : nullptr;
  const bool use_grid = D == 3 && N >= kKnnGridMinRefs && k * kKnnGridMaxKShare <= N;
  FDR_DISPATCH_FLOATING(query_in.scalar_type(), "knn_cpu", [&] {
    using acc_t = std::conditional_t<std::is_same<scalar_t, double>::value, double, float>;
    // One conversion pass to the accumulation dtype (also makes non-contiguous inputs contiguous).
    const Tensor q = to_contiguous(query_in, scalar_type_v<acc_t>);
    const Tensor r = to_contiguous(ref_in, scalar_type_v<acc_t>);
    const acc_t* qp = q.const_data_ptr<acc_t>();
    const acc_t* rp = r.const_data_ptr<acc_t>();
    scalar_t* dp = dist.mutable_data_ptr<scalar_t>();
    int64_t* ip = idx.mutable_data_ptr<int64_t>();
    // Brute force, D = 3: the references as [B, 3, N] so the distance loop reads unit strides.
    const Tensor rsoa = (!use_grid && D == 3) ? contig(torch::stable::transpose(r, 1, 2)) : Tensor();
    const acc_t* rsp = rsoa.defined() ? rsoa.const_data_ptr<acc_t>() : nullptr;
    // D = 3 (both paths): a grid per cloud, searched by the grid path and used by both to order
    // the queries.
    const bool spatial = D == 3;
    std::vector<KnnGrid<acc_t>> grids(spatial ? B : 0);
    // The queries of each cloud in cell order (padded and non-finite ones last), so that
    // consecutive queries are near each other and each can start from its predecessor's bound.
    std::vector<int64_t> qorder(spatial ? B * M : 0);
    if (spatial) {
      parallel_for(0, B, std::max<int64_t>(1, kKnnMinParallelQueries / std::max<int64_t>(1, M)),
                       [&](int64_t b0, int64_t b1) {
        std::vector<std::pair<int64_t, int64_t>> keyed;
        for (int64_t b = b0; b < b1; ++b) {
          const KnnGrid<acc_t>& gr = grids[b];
          grids[b].build(rp + b * N * 3, rlp ? rlp[b] : N);
          const int64_t nq = qlp ? qlp[b] : M;
          keyed.clear();
          for (int64_t m = 0; m < M; ++m) {
            const acc_t* qq = qp + (b * M + m) * 3;
            const bool fin = m < nq && is_finite_val(qq[0]) && is_finite_val(qq[1]) && is_finite_val(qq[2]);
            const int64_t key = fin ? gr.cell_id(qq) : std::numeric_limits<int64_t>::max();
            keyed.emplace_back(key, m);
          }
          std::sort(keyed.begin(), keyed.end());
          for (int64_t m = 0; m < M; ++m) qorder[b * M + m] = b * M + keyed[m].second;
        }
      });
    }
    const int64_t grain = std::max<int64_t>(spatial ? kKnnMinParallelQueries : 1, 4096 / std::max<int64_t>(1, N));
    auto run = [&](auto kt_tag) {
      constexpr int KT = decltype(kt_tag)::value;
      parallel_for(0, B * M, grain, [&](int64_t i0, int64_t i1) {
        TopK<KT, acc_t> top(k);
        const acc_t* prev = nullptr;  // the previous query of this chunk with k neighbours ...
        int64_t prev_b = -1;
        double prev_kth = 0;          // ... its k-th distance ...
        const int64_t* prev_idx = nullptr;  // ... and its neighbours (their output row)
        for (int64_t pos = i0; pos < i1; ++pos) {
          const int64_t bm = spatial ? qorder[pos] : pos;
          const int64_t b = bm / M, m = bm % M;
          const int64_t nq = qlp ? qlp[b] : M;
          const int64_t nr = rlp ? rlp[b] : N;
          top.reset();
          const acc_t* qq = qp + (b * M + m) * D;
          bool qfin = m < nq;
          for (int64_t j = 0; j < D && qfin; ++j) qfin = is_finite_val(qq[j]);
          auto search = [&] {
            if (use_grid) {
              grids[b].query(qq, top);
            } else {
              brute_query(qq, rp + b * N * D, rsp ? rsp + b * 3 * N : nullptr, N, nr, D, top);
            }
          };
          if (qfin && spatial) {
            if (prev && prev_b == b) {
              // Triangle inequality: the predecessor's k neighbours are all within its k-th
              // distance plus the step between the two queries (loosened for rounding).
              double step = 0;
              for (int j = 0; j < 3; ++j) step += (double(qq[j]) - double(prev[j])) * (double(qq[j]) - double(prev[j]));
              const double r = std::sqrt(safe_upper_bound<acc_t>(prev_kth)) + std::sqrt(step);
              const double cap = safe_upper_bound<acc_t>(r * r);
              if (cap < double(std::numeric_limits<acc_t>::max()))  // rounded up into acc_t
                top.cap = std::nextafter(acc_t(cap), std::numeric_limits<acc_t>::infinity());
              // The predecessor's k neighbours are k points of this cloud: the farthest of them
              // from this query bounds its k-th distance, far tighter than the triangle bound
              // when the two share most neighbours. Computed as every path computes distances
              // (sqdist), so the k points are within it exactly; the cap lies just above it.
              acc_t seed = 0;
              for (int64_t s = 0; s < k; ++s) seed = std::max(seed, sqdist<3>(qq, rp + (b * N + prev_idx[s]) * 3));
              if (seed < std::numeric_limits<acc_t>::max())
                top.cap = std::min(top.cap, std::nextafter(seed, std::numeric_limits<acc_t>::infinity()));
            }
            search();
            if (!top.full() && top.cap < std::numeric_limits<acc_t>::infinity()) {
              // Fewer than k below the bound: rounding beyond the margins, or a tie exactly at it
              // (the brute force admits only strictly closer): search again without it.
              top.reset();
              search();
            }
            prev = top.full() ? qq : nullptr;
            prev_b = b;
            prev_kth = top.full() ? double(top.kth()) : 0;
            prev_idx = ip + bm * k;
          } else if (qfin) {
            search();
          }
          top.write(dp + bm * k, ip + bm * k);
        }
      });
    };
    switch (k) {
      case 1: run(std::integral_constant<int, 1>{}); break;
      case 2: run(std::integral_constant<int, 2>{}); break;
      case 3: run(std::integral_constant<int, 3>{}); break;
      case 4: run(std::integral_constant<int, 4>{}); break;
      case 8: run(std::integral_constant<int, 8>{}); break;
      case 16: run(std::integral_constant<int, 16>{}); break;
      case 32: run(std::integral_constant<int, 32>{}); break;
      default: run(std::integral_constant<int, 0>{}); break;
    }
  });
  return {dist, idx};
}

std::tuple<Tensor, Tensor> knn_backward_cpu(const Tensor& grad_in, const Tensor& query_in,
                                                    const Tensor& ref_in, const Tensor& idx_in,
                                                    bool /*deterministic: always*/) {
  check_knn_backward_args(grad_in, query_in, ref_in, idx_in);
  const int64_t B = query_in.size(0), M = query_in.size(1), N = ref_in.size(1), D = query_in.size(2);
  const int64_t k = idx_in.size(2);
  Tensor grad_q, grad_r;
  FDR_DISPATCH_FLOATING(query_in.scalar_type(), "knn_backward_cpu", [&] {
    using acc_t = std::conditional_t<std::is_same<scalar_t, double>::value, double, float>;
    const auto acc_type = scalar_type_v<acc_t>;
    const Tensor q = to_contiguous(query_in, acc_type);
    const Tensor r = to_contiguous(ref_in, acc_type);
    const Tensor g = to_contiguous(grad_in, acc_type);
    const Tensor idx = contig(idx_in);
    Tensor gq = zeros({B, M, D}, options(q));
    Tensor gr = zeros({B, N, D}, options(q));
    const acc_t* qp = q.const_data_ptr<acc_t>();
    const acc_t* rp = r.const_data_ptr<acc_t>();
    const acc_t* gp = g.const_data_ptr<acc_t>();
    const int64_t* ip = idx.const_data_ptr<int64_t>();
    acc_t* gqp = gq.mutable_data_ptr<acc_t>();
    acc_t* grp = gr.mutable_data_ptr<acc_t>();
    parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
      for (int64_t b = b0; b < b1; ++b) {
        for (int64_t m = 0; m < M; ++m) {
          const int64_t row = b * M + m;
          for (int64_t s = 0; s < k; ++s) {
            const int64_t n = ip[row * k + s];
            if (n < 0 || n >= N) continue;  // padding (or a stale index): no gradient
            const acc_t c = acc_t(2) * gp[row * k + s];
            if (c == acc_t(0)) continue;  // also skips inf*0 when the slot's distance grad is 0
            for (int64_t j = 0; j < D; ++j) {
              const acc_t diff = qp[row * D + j] - rp[(b * N + n) * D + j];
              gqp[row * D + j] += c * diff;
              grp[(b * N + n) * D + j] -= c * diff;
            }
          }
        }
      }
    });
    grad_q = to_dtype(gq, query_in.scalar_type());
    grad_r = to_dtype(gr, ref_in.scalar_type());
  });
  return {grad_q, grad_r};
}

}  // namespace

STABLE_TORCH_LIBRARY_IMPL(fourdrvo, CPU, m) {
  m.impl("knn", TORCH_BOX(&knn_cpu));
  m.impl("_knn_backward", TORCH_BOX(&knn_backward_cpu));
}

}  // namespace fourdrvo
