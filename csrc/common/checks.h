// Host-side argument checks shared by the CPU and CUDA entry points. Every message names the
// argument, what it got and what was expected (the Python fake kernels raise the same messages).
#pragma once

#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <c10/util/Exception.h>
#include <c10/util/Optional.h>
#include <c10/util/safe_numerics.h>

#include <string>

namespace fourdrvo {

inline std::string describe(const at::Tensor& t) {
  std::string s = "shape [";
  for (int64_t i = 0; i < t.dim(); ++i) s += (i ? ", " : "") + std::to_string(t.size(i));
  s += "], dtype ";
  s += std::string(c10::toString(t.scalar_type()));
  s += ", device " + t.device().str();
  return s;
}

inline void check_float(const at::Tensor& t, const char* name) {
  auto st = t.scalar_type();
  TORCH_CHECK_TYPE(st == at::kFloat || st == at::kDouble || st == at::kHalf || st == at::kBFloat16, name,
                   ": expected a floating tensor (float16, bfloat16, float32 or float64), got ", describe(t));
}

inline void check_dim(const at::Tensor& t, int64_t dim, const char* name, const char* layout) {
  TORCH_CHECK_VALUE(t.dim() == dim, name, ": expected a ", dim, "-D tensor ", layout, ", got ", describe(t));
}

inline void check_index(const at::Tensor& t, const char* name) {
  TORCH_CHECK_TYPE(t.scalar_type() == at::kLong, name, ": expected an int64 (torch.long) tensor, got ", describe(t));
}

inline void check_same_device(const at::Tensor& a, const char* na, const at::Tensor& b, const char* nb) {
  TORCH_CHECK_VALUE(a.device() == b.device(), nb, " is on ", b.device().str(), " but ", na, " is on ",
                    a.device().str(), "; all tensors must be on one device");
}

inline void check_same_dtype(const at::Tensor& a, const char* na, const at::Tensor& b, const char* nb) {
  TORCH_CHECK_TYPE(a.scalar_type() == b.scalar_type(), nb, " has dtype ", c10::toString(b.scalar_type()),
                   " but ", na, " has ", c10::toString(a.scalar_type()), "; they must match");
}

// lengths: optional int64 [B] on the same device; on CPU the values are checked too (free there).
inline void check_lengths(const c10::optional<at::Tensor>& lengths, const char* name, int64_t batch, int64_t n,
                          const at::Tensor& like) {
  if (!lengths.has_value()) return;
  const at::Tensor& l = *lengths;
  check_index(l, name);
  TORCH_CHECK_VALUE(l.dim() == 1 && l.size(0) == batch, name, ": expected shape [", batch,
                    "] (one length per batch element), got ", describe(l));
  check_same_device(like, "the points", l, name);
  if (l.device().is_cpu() && l.numel() > 0) {
    auto lc = l.contiguous();
    const int64_t* p = lc.data_ptr<int64_t>();
    for (int64_t i = 0; i < batch; ++i) {
      TORCH_CHECK_VALUE(p[i] >= 0 && p[i] <= n, name, ": every length must lie in [0, ", n, "], entry ", i,
                        " is ", p[i]);
    }
  }
}

inline void check_positive(int64_t k, const char* name) {
  TORCH_CHECK_VALUE(k >= 1, name, ": must be >= 1, got ", k);
}

// Kernels index with int32 inside one cloud; the batch offsets are 64-bit.
inline void check_fits_int32(int64_t n, const char* what) {
  TORCH_CHECK_VALUE(n < (int64_t(1) << 31), what, " must be < 2^31, got ", n);
}

// Points [B, N, D] need at least one coordinate: the distance sums of common/distance.h start from
// coordinate 0 (D = 0 would read past an empty row).
inline void check_point_dim(const at::Tensor& t, const char* name) {
  TORCH_CHECK_VALUE(t.size(2) >= 1, name, ": expected at least one coordinate per point (D >= 1), got ", describe(t));
}

// k (samples or neighbours per row) may exceed the points there are: the extra slots are padding.
// So k alone bounds nothing, and what it bounds is checked instead: the kernels count the k slots
// of a row in int32, and the output out_shape (whose last entry is k) must have an element count
// int64 can hold. Before any allocation, so the error names k, not the allocator.
inline void check_k_output(int64_t k, at::IntArrayRef out_shape) {
  TORCH_CHECK_VALUE(k < (int64_t(1) << 31), "k: must be < 2^31 (the kernels count the k slots of a row in int32), got ",
                    k, " (output shape ", out_shape, ")");
  int64_t numel = 1;
  bool overflow = false;
  for (const int64_t s : out_shape) overflow = c10::mul_overflows(numel, s, &numel) || overflow;
  TORCH_CHECK_VALUE(!overflow, "k: the output of shape ", out_shape, " for k = ", k,
                    " has more elements than int64 can count");
}

// at::empty for an output whose size k chose (see check_k_output): an allocation failure names k
// and the shape, which the allocator's own message does not. Out-of-memory stays OutOfMemoryError.
inline at::Tensor empty_k_output(at::IntArrayRef shape, const at::TensorOptions& opts, int64_t k) {
  try {
    return at::empty(shape, opts);
  } catch (const c10::OutOfMemoryError& e) {
    TORCH_CHECK_WITH(OutOfMemoryError, false, "k: cannot allocate the output of shape ", shape, " for k = ", k, ": ",
                     e.what_without_backtrace());
  } catch (const c10::Error& e) {
    TORCH_CHECK(false, "k: cannot allocate the output of shape ", shape, " for k = ", k, ": ",
                e.what_without_backtrace());
  }
}

}  // namespace fourdrvo
