// Sorted top-k insertion shared by the CPU KNN and the CUDA register-resident KNN.
//
// Candidates arrive in ascending reference index. A candidate enters only if strictly closer than
// the current k-th, and is placed after every kept entry with an equal distance, so ties keep the
// smaller index (the contract of knn). With K a compile-time constant every index below is a
// constant after unrolling, which keeps the arrays in registers on the GPU.
#pragma once

#include <cstdint>

#include "common/macros.h"

namespace fourdrvo {

template <int K, typename T, typename I>
FDR_HD void topk_insert(T (&bd)[K], I (&bi)[K], T d, I i) {
  if (!(d < bd[K - 1])) return;  // also rejects NaN
#pragma unroll
  for (int j = K - 1; j > 0; --j) {
    if (d < bd[j - 1]) {
      bd[j] = bd[j - 1];
      bi[j] = bi[j - 1];
    } else if (d < bd[j]) {
      bd[j] = d;
      bi[j] = i;
    }
  }
  if (d < bd[0]) {
    bd[0] = d;
    bi[0] = i;
  }
}

// Candidates in any order (the CUDA grid search visits cells, not indices): a candidate enters if
// its (distance, index) pair is below the K-th kept pair, and the kept pairs stay sorted by
// (distance, index), so the result is the K smallest pairs, which is what the ascending scan with
// ties to the smaller index keeps. Empty slots are (+inf, -1); a non-finite distance never enters.
template <typename T, typename I>
FDR_HD bool topk_pair_less(T da, I ia, T db, I ib) {
  return da < db || (da == db && ia < ib);
}

template <int K, typename T, typename I>
FDR_HD void topk_insert_any_order(T (&bd)[K], I (&bi)[K], T d, I i) {
  if (!(d < bd[K - 1] || (d == bd[K - 1] && i < bi[K - 1] && bi[K - 1] >= 0))) return;  // also rejects NaN
#pragma unroll
  for (int j = K - 1; j > 0; --j) {
    if (topk_pair_less(d, i, bd[j - 1], bi[j - 1])) {
      bd[j] = bd[j - 1];
      bi[j] = bi[j - 1];
    } else if (topk_pair_less(d, i, bd[j], bi[j])) {
      bd[j] = d;
      bi[j] = i;
    }
  }
  if (topk_pair_less(d, i, bd[0], bi[0])) {
    bd[0] = d;
    bi[0] = i;
  }
}

// Run-time k version over plain arrays (any k): same ordering rule.
template <typename T, typename I>
FDR_HD void topk_insert_dyn(T* bd, I* bi, int64_t k, T d, I i) {
  if (!(d < bd[k - 1])) return;
  int64_t j = k - 1;
  while (j > 0 && d < bd[j - 1]) {
    bd[j] = bd[j - 1];
    bi[j] = bi[j - 1];
    --j;
  }
  bd[j] = d;
  bi[j] = i;
}

}  // namespace fourdrvo
