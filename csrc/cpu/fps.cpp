// furthest_point_sample on the CPU.
//
// Clouds are independent, so the batch is split across threads (torch::stable::parallel_for). Each cloud is
// first converted to the accumulation dtype in one contiguous buffer; nothing is allocated inside
// the k iterations. Two exact paths, chosen by the size of the cloud:
//  * the plain scan: one running min-distance array, every point updated every iteration;
//  * the bucket tree (D = 3, all but tiny clouds): the finite points are split into a kd-tree whose
//    leaves are buckets of up to kFpsBucketSize points, each node keeping its bounding box and the largest
//    min-distance below it with its index. A new sample can only lower the min-distance of a point
//    closer to it than that point's current min-distance, so a subtree whose box is farther from
//    the sample than its largest min-distance is left untouched (the idea of QuickFPS, Han et al.
//    2023, which fpsample's bucket FPS implements). The root then holds the next sample.
// Both paths compute every distance with common/distance.h, in the same order, and the bucket
// path skips a subtree only when no distance in it could be below its maximum even after float
// rounding, so every min-distance, and so every index, is the one of the plain scan, cuda/fps.cu
// and fourdrvo_ops.reference (first maximum wins ties; NaN/Inf points never chosen while a
// finite point exists).

#include <algorithm>
#include <cstdint>
#include <limits>
#include <vector>

#include "common/distance.h"
#include "common/fps_checks.h"

namespace fourdrvo {
namespace {

// Points per bucket of the tree. Smaller buckets prune more finely but add tree nodes to visit
// per iteration and shorten the vectorised bucket loop; of 16..256, 64..256 were within a few
// percent of each other and the fastest for 4096 -> 1024 and 50000 -> 4096 on the 2-core
// benchmark machine (docs/benchmarks/cpu-2core.md), 128 the middle.
constexpr int64_t kFpsBucketSize = 128;
// Clouds with fewer points take the plain scan: with k = N / 2 the tree (one vectorised bucket
// for small clouds) was faster from 32 points on and equal at 16 (same machine).
constexpr int64_t kFpsTreeMinPoints = 32;

template <typename acc_t>
void fps_scan(const acc_t* buf, int64_t n, int64_t D, int64_t k, int64_t start, int64_t* out,
              std::vector<acc_t>& mind) {
  mind.resize(n);
  const acc_t inf = std::numeric_limits<acc_t>::infinity();
  for (int64_t i = 0; i < n; ++i) {
    bool fin = true;
    for (int64_t j = 0; j < D; ++j) fin = fin && is_finite_val(buf[i * D + j]);
    mind[i] = fin ? inf : acc_t(-1);  // -1 marks a non-finite point: never the farthest
  }
  const int64_t kk = std::min(k, n);
  int64_t cur = start;
  for (int64_t it = 0; it < kk; ++it) {
    out[it] = cur;
    if (it + 1 == kk) break;
    const acc_t* sel = &buf[cur * D];
    int64_t best = 0;
    acc_t best_d = -std::numeric_limits<acc_t>::infinity();
    for (int64_t i = 0; i < n; ++i) {
      acc_t m = mind[i];
      if (m >= acc_t(0)) {
        acc_t d = D == 3 ? sqdist<3>(&buf[i * D], sel) : sqdist_dyn(&buf[i * D], 1, sel, 1, int(D));
        if (d != d) d = inf;  // NaN (distance to a non-finite start point) carries no information
        m = d < m ? d : m;
        mind[i] = m;
      }
      if (m > best_d) {  // strict: the first maximum wins ties
        best_d = m;
        best = i;
      }
    }
    cur = best;
  }
}

// The bucket tree of one cloud (D = 3). Points are stored in tree order (each bucket's points
// ascending in their cloud index, so a strict > scan inside a bucket finds its first maximum).
template <typename acc_t>
struct FpsTree {
  struct Node {
    acc_t lo[3], hi[3];
    int32_t left, right;  // children (-1: a bucket)
    int64_t begin, end;   // its points in tree order
    acc_t maxd;           // largest min-distance of its points ...
    int64_t maxi;         // ... and the smallest cloud index that has it
  };
  std::vector<Node> nodes;
  std::vector<int64_t> order;  // tree order -> cloud index
  std::vector<acc_t> px, py, pz;  // coordinates in tree order (unit strides for the update loop)
  std::vector<acc_t> mind;     // min-distance in tree order

  // Lower bound of the float distance between `s` and any point of node `nd`, so that skipping is
  // exact: the box distance, computed in double, less a relative margin far above the rounding of
  // sqdist (a few ulps of acc_t per coordinate) and an absolute one for underflowing squares.
  static double box_lower_bound(const Node& nd, const acc_t* s) {
    double lb = 0;
    for (int j = 0; j < 3; ++j) {
      const double e = std::max({double(nd.lo[j]) - double(s[j]), double(s[j]) - double(nd.hi[j]), 0.0});
      lb += e * e;
    }
    const double eps = std::numeric_limits<acc_t>::epsilon();
    return lb * (1.0 - 64 * eps) - 16 * double(std::numeric_limits<acc_t>::min());
  }

  // Builds the tree over the finite points of buf [n, 3]; returns false if there are none.
  bool build(const acc_t* buf, int64_t n) {
    order.clear();
    for (int64_t i = 0; i < n; ++i)
      if (is_finite_val(buf[i * 3]) && is_finite_val(buf[i * 3 + 1]) && is_finite_val(buf[i * 3 + 2]))
        order.push_back(i);
    nodes.clear();
    if (order.empty()) return false;
    split(buf, 0, int64_t(order.size()));
    const int64_t nf = int64_t(order.size());
    px.resize(nf), py.resize(nf), pz.resize(nf);
    for (int64_t t = 0; t < nf; ++t) {
      px[t] = buf[order[t] * 3];
      py[t] = buf[order[t] * 3 + 1];
      pz[t] = buf[order[t] * 3 + 2];
    }
    mind.assign(nf, std::numeric_limits<acc_t>::infinity());
    // Every min-distance starts at +inf, so the first update visits (and sets) every node.
    for (Node& nd : nodes) {
      nd.maxd = std::numeric_limits<acc_t>::infinity();
      nd.maxi = -1;
    }
    return true;
  }

  // Node over order[begin, end): tight box, split at the median of the widest axis.
  int32_t split(const acc_t* buf, int64_t begin, int64_t end) {
    Node nd;
    for (int j = 0; j < 3; ++j) {
      nd.lo[j] = std::numeric_limits<acc_t>::infinity();
      nd.hi[j] = -std::numeric_limits<acc_t>::infinity();
    }
    for (int64_t t = begin; t < end; ++t)
      for (int j = 0; j < 3; ++j) {
        const acc_t v = buf[order[t] * 3 + j];
        nd.lo[j] = std::min(nd.lo[j], v);
        nd.hi[j] = std::max(nd.hi[j], v);
      }
    nd.begin = begin;
    nd.end = end;
    nd.left = nd.right = -1;
    const int32_t id = int32_t(nodes.size());
    nodes.push_back(nd);
    int axis = 0;
    for (int j = 1; j < 3; ++j)
      if (nd.hi[j] - nd.lo[j] > nd.hi[axis] - nd.lo[axis]) axis = j;
    if (end - begin <= kFpsBucketSize || !(nd.hi[axis] > nd.lo[axis])) {
      // A bucket (also a box of identical points, which no split can separate).
      std::sort(order.begin() + begin, order.begin() + end);
      return id;
    }
    const int64_t mid = begin + (end - begin) / 2;
    std::nth_element(order.begin() + begin, order.begin() + mid, order.begin() + end,
                     [&](int64_t a, int64_t b) { return buf[a * 3 + axis] < buf[b * 3 + axis]; });
    const int32_t l = split(buf, begin, mid);
    const int32_t r = split(buf, mid, end);
    nodes[id].left = l;
    nodes[id].right = r;
    return id;
  }

  static bool better(acc_t d, int64_t i, acc_t bd, int64_t bi) { return d > bd || (d == bd && i < bi); }

  // Lowers the min-distances by sample s below node id; refreshes the node's (maxd, maxi).
  void update(int32_t id, const acc_t* s) {
    Node& nd = nodes[id];
    if (box_lower_bound(nd, s) > double(nd.maxd)) return;  // no point below can get closer
    const acc_t inf = std::numeric_limits<acc_t>::infinity();
    if (nd.left < 0) {
      // Two plain loops the compiler vectorises: the min-distance update in sqdist<3>'s order
      // (a NaN distance, from a non-finite start point, fails d < m and keeps m, as the scan's
      // NaN -> +inf does), then the bucket's first maximum (ascending cloud index inside a bucket).
      acc_t* mp = mind.data();
      const acc_t s0 = s[0], s1 = s[1], s2 = s[2];
      for (int64_t t = nd.begin; t < nd.end; ++t) {
        const acc_t d0 = px[t] - s0, d1 = py[t] - s1, d2 = pz[t] - s2;
        const acc_t d = (d0 * d0 + d1 * d1) + d2 * d2;
        mp[t] = d < mp[t] ? d : mp[t];
      }
      acc_t bd = -inf;
      int64_t bt = nd.begin;
      for (int64_t t = nd.begin; t < nd.end; ++t) {
        if (mp[t] > bd) {
          bd = mp[t];
          bt = t;
        }
      }
      nd.maxd = bd;
      nd.maxi = order[bt];
      return;
    }
    update(nd.left, s);
    update(nd.right, s);
    const Node& a = nodes[nd.left];
    const Node& b = nodes[nd.right];
    const bool left_wins = better(a.maxd, a.maxi, b.maxd, b.maxi);
    nodes[id].maxd = left_wins ? a.maxd : b.maxd;
    nodes[id].maxi = left_wins ? a.maxi : b.maxi;
  }
};

template <typename acc_t>
void fps_tree(const acc_t* buf, int64_t n, int64_t k, int64_t start, int64_t* out, FpsTree<acc_t>& tree) {
  const int64_t kk = std::min(k, n);
  if (!tree.build(buf, n)) {  // no finite point: the scan picks the first point every time
    for (int64_t it = 0; it < kk; ++it) out[it] = it == 0 ? start : 0;
    return;
  }
  int64_t cur = start;
  for (int64_t it = 0; it < kk; ++it) {
    out[it] = cur;
    if (it + 1 == kk) break;
    tree.update(0, &buf[cur * 3]);
    cur = tree.nodes[0].maxi;
  }
}

template <typename scalar_t, typename acc_t>
void fps_cloud(const scalar_t* pts, int64_t n, int64_t D, int64_t k, int64_t start, int64_t* out,
               std::vector<acc_t>& buf, std::vector<acc_t>& mind, FpsTree<acc_t>& tree) {
  buf.resize(n * D);
  for (int64_t i = 0; i < n * D; ++i) buf[i] = static_cast<acc_t>(pts[i]);
  if (D == 3 && n >= kFpsTreeMinPoints) {
    fps_tree(buf.data(), n, k, start, out, tree);
  } else {
    fps_scan(buf.data(), n, D, k, start, out, mind);
  }
  for (int64_t it = std::min(k, n); it < k; ++it) out[it] = -1;
}

Tensor fps_cpu(const Tensor& points_in, int64_t k, const std::optional<Tensor>& lengths,
                   const std::optional<Tensor>& start_idx) {
  check_fps_args(points_in, k, lengths, start_idx);
  const Tensor points = contig(points_in);
  const int64_t B = points.size(0), N = points.size(1), D = points.size(2);
  Tensor out = empty_k_output({B, k}, options(points).dtype(kLong), k);
  Tensor len_c = lengths.has_value() ? contig(*lengths) : Tensor();
  Tensor start_c = start_idx.has_value() ? contig(*start_idx) : Tensor();
  const int64_t* lp = len_c.defined() ? len_c.const_data_ptr<int64_t>() : nullptr;
  const int64_t* sp = start_c.defined() ? start_c.const_data_ptr<int64_t>() : nullptr;
  for (int64_t b = 0; sp && b < B; ++b) {
    const int64_t n = lp ? lp[b] : N;
    FDR_CHECK_VALUE(n == 0 || (sp[b] >= 0 && sp[b] < n), "start_idx: entry ", b, " is ", sp[b],
                      ", outside the valid points [0, ", n, ")");
  }
  int64_t* op = out.mutable_data_ptr<int64_t>();
  FDR_DISPATCH_FLOATING(points.scalar_type(), "furthest_point_sample_cpu", [&] {
    using acc_t = std::conditional_t<std::is_same<scalar_t, double>::value, double, float>;
    const scalar_t* pp = points.const_data_ptr<scalar_t>();
    parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
      std::vector<acc_t> buf, mind;  // per thread, reused across the clouds of this chunk
      FpsTree<acc_t> tree;
      for (int64_t b = b0; b < b1; ++b) {
        const int64_t n = lp ? lp[b] : N;
        int64_t* ob = op + b * k;
        if (n == 0) {
          for (int64_t j = 0; j < k; ++j) ob[j] = -1;
          continue;
        }
        fps_cloud<scalar_t, acc_t>(pp + b * N * D, n, D, k, sp ? sp[b] : 0, ob, buf, mind, tree);
      }
    });
  });
  return out;
}

}  // namespace

STABLE_TORCH_LIBRARY_IMPL(fourdrvo, CPU, m) {
  m.impl("furthest_point_sample", TORCH_BOX(&fps_cpu));
}

}  // namespace fourdrvo
