// Host-side argument checks shared by the CPU and CUDA entry points. Every message names the
// argument, what it got and what was expected (the Python fake kernels raise the same messages).
#pragma once

#include <string>

#include "common/stable.h"

namespace fourdrvo {

inline std::string describe(const Tensor& t) {
  std::string s = "shape [";
  for (int64_t i = 0; i < t.dim(); ++i) s += (i ? ", " : "") + std::to_string(t.size(i));
  s += "], dtype ";
  s += dtype_name(t.scalar_type());
  s += ", device " + device_str(t.device());
  return s;
}

inline void check_float(const Tensor& t, const char* name) {
  auto st = t.scalar_type();
  FDR_CHECK_TYPE(st == kFloat || st == kDouble || st == kHalf || st == kBFloat16, name,
                   ": expected a floating tensor (float16, bfloat16, float32 or float64), got ", describe(t));
}

inline void check_dim(const Tensor& t, int64_t dim, const char* name, const char* layout) {
  FDR_CHECK_VALUE(t.dim() == dim, name, ": expected a ", dim, "-D tensor ", layout, ", got ", describe(t));
}

inline void check_index(const Tensor& t, const char* name) {
  FDR_CHECK_TYPE(t.scalar_type() == kLong, name, ": expected an int64 (torch.long) tensor, got ", describe(t));
}

inline void check_same_device(const Tensor& a, const char* na, const Tensor& b, const char* nb) {
  FDR_CHECK_VALUE(a.device() == b.device(), nb, " is on ", device_str(b.device()), " but ", na, " is on ",
                    device_str(a.device()), "; all tensors must be on one device");
}

inline void check_same_dtype(const Tensor& a, const char* na, const Tensor& b, const char* nb) {
  FDR_CHECK_TYPE(a.scalar_type() == b.scalar_type(), nb, " has dtype ", dtype_name(b.scalar_type()),
                   " but ", na, " has ", dtype_name(a.scalar_type()), "; they must match");
}

// lengths: optional int64 [B] on the same device; on CPU the values are checked too (free there).
inline void check_lengths(const std::optional<Tensor>& lengths, const char* name, int64_t batch, int64_t n,
                          const Tensor& like) {
  if (!lengths.has_value()) return;
  const Tensor& l = *lengths;
  check_index(l, name);
  FDR_CHECK_VALUE(l.dim() == 1 && l.size(0) == batch, name, ": expected shape [", batch,
                    "] (one length per batch element), got ", describe(l));
  check_same_device(like, "the points", l, name);
  if (l.device().is_cpu() && l.numel() > 0) {
    auto lc = contig(l);
    const int64_t* p = lc.const_data_ptr<int64_t>();
    for (int64_t i = 0; i < batch; ++i) {
      FDR_CHECK_VALUE(p[i] >= 0 && p[i] <= n, name, ": every length must lie in [0, ", n, "], entry ", i,
                        " is ", p[i]);
    }
  }
}

inline void check_positive(int64_t k, const char* name) {
  FDR_CHECK_VALUE(k >= 1, name, ": must be >= 1, got ", k);
}

// Kernels index with int32 inside one cloud; the batch offsets are 64-bit.
inline void check_fits_int32(int64_t n, const char* what) {
  FDR_CHECK_VALUE(n < (int64_t(1) << 31), what, " must be < 2^31, got ", n);
}

// Points [B, N, D] need at least one coordinate: the distance sums of common/distance.h start from
// coordinate 0 (D = 0 would read past an empty row).
inline void check_point_dim(const Tensor& t, const char* name) {
  FDR_CHECK_VALUE(t.size(2) >= 1, name, ": expected at least one coordinate per point (D >= 1), got ", describe(t));
}

// k (samples or neighbours per row) may exceed the points there are: the extra slots are padding.
// So k alone bounds nothing, and what it bounds is checked instead: the kernels count the k slots
// of a row in int32, and the output out_shape (whose last entry is k) must have an element count
// int64 can hold. Before any allocation, so the error names k, not the allocator.
inline void check_k_output(int64_t k, IntArrayRef out_shape) {
  FDR_CHECK_VALUE(k < (int64_t(1) << 31), "k: must be < 2^31 (the kernels count the k slots of a row in int32), got ",
                    k, " (output shape ", out_shape, ")");
  int64_t numel = 1;
  bool overflow = false;
  for (const int64_t s : out_shape) overflow = __builtin_mul_overflow(numel, s, &numel) || overflow;
  FDR_CHECK_VALUE(!overflow, "k: the output of shape ", out_shape, " for k = ", k,
                    " has more elements than int64 can count");
}

// empty() for an output whose size k chose (see check_k_output): an allocation failure names k and
// the shape, which the allocator's own message does not. (The stable ABI reports every allocation
// failure, out-of-memory included, as one RuntimeError.)
inline Tensor empty_k_output(IntArrayRef shape, const TensorOptions& opts, int64_t k) {
  try {
    return empty(shape, opts);
  } catch (const std::exception& e) {
    FDR_CHECK(false, "k: cannot allocate the output of shape ", shape, " for k = ", k, ": ", e.what());
  }
  return Tensor();  // unreachable: FDR_CHECK(false) throws
}

}  // namespace fourdrvo
