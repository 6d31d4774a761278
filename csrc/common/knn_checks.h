// Argument checks of knn and its backward op, shared by the CPU and CUDA entry points.
#pragma once

#include "common/checks.h"

namespace fourdrvo {

inline void check_knn_args(const Tensor& query, const Tensor& ref, int64_t k,
                           const std::optional<Tensor>& qlen, const std::optional<Tensor>& rlen) {
  check_dim(query, 3, "query", "[B, M, D]");
  check_dim(ref, 3, "ref", "[B, N, D]");
  check_float(query, "query");
  check_float(ref, "ref");
  check_point_dim(query, "query");
  check_point_dim(ref, "ref");
  check_positive(k, "k");
  check_same_device(query, "query", ref, "ref");
  check_same_dtype(query, "query", ref, "ref");
  FDR_CHECK_VALUE(query.size(0) == ref.size(0), "ref: batch size ", ref.size(0), " does not match query's ",
                    query.size(0));
  FDR_CHECK_VALUE(query.size(2) == ref.size(2), "ref: point dimension D=", ref.size(2),
                    " does not match query's D=", query.size(2));
  check_fits_int32(ref.size(1), "ref: N");
  check_fits_int32(query.size(1), "query: M");
  check_k_output(k, {query.size(0), query.size(1), k});
  check_lengths(qlen, "query_lengths", query.size(0), query.size(1), query);
  check_lengths(rlen, "ref_lengths", query.size(0), ref.size(1), query);
}

inline void check_knn_backward_args(const Tensor& grad, const Tensor& query, const Tensor& ref,
                                    const Tensor& idx) {
  check_dim(idx, 3, "idx", "[B, M, k]");
  check_index(idx, "idx");
  FDR_CHECK_VALUE(same_sizes(grad.sizes(), idx.sizes()), "grad_dist2: expected the shape of idx, got ", describe(grad));
  FDR_CHECK_VALUE(idx.size(0) == query.size(0) && idx.size(1) == query.size(1), "idx: expected shape [B=",
                    query.size(0), ", M=", query.size(1), ", k], got ", describe(idx));
  check_same_device(query, "query", idx, "idx");
  check_same_device(query, "query", grad, "grad_dist2");
}

}  // namespace fourdrvo
