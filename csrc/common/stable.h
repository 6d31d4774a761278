// The LibTorch stable-ABI vocabulary of the op library: the tensor type, dtypes, tensor creation,
// dtype dispatch and typed argument errors, for the CPU and CUDA kernels alike.
//
// Why the stable ABI: the compiled library then calls only the C shim of libtorch (aoti_torch_* /
// torch_* functions, versioned by TORCH_TARGET_VERSION) and loads into every torch from the target
// release on, instead of only into the minor it was built against. Everything here is header-only.
//
// Errors: the stable ABI has no c10::ValueError / TypeError / IndexError, so the checks throw the
// standard exceptions that Python's binding layer maps to the same Python types: std::invalid_argument
// -> ValueError, std::out_of_range -> IndexError. No standard exception maps to TypeError, so a type
// error is a std::runtime_error whose message starts with FDR_TYPE_ERROR_TAG; the Python wrappers
// (fourdrvo_ops/_errors.py) re-raise it as TypeError without the tag.
#pragma once

#ifndef TORCH_TARGET_VERSION
#error "fourdrvo: build with -DTORCH_TARGET_VERSION=... (setup.py sets it): the stable ABI release the library targets"
#endif

#include <torch/csrc/inductor/aoti_torch/c/shim.h>
#include <torch/csrc/stable/library.h>
#include <torch/csrc/stable/ops.h>
#include <torch/csrc/stable/tensor.h>
#include <torch/headeronly/core/ScalarType.h>
#include <torch/headeronly/util/BFloat16.h>
#include <torch/headeronly/util/Half.h>

#include <array>
#include <atomic>
#include <exception>
#include <cstdint>
#include <optional>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

// torch 2.11's stable headers spell it TORCH_ERROR_CODE_CHECK; the STABLE_ name came later.
#ifndef STABLE_TORCH_ERROR_CODE_CHECK
#define STABLE_TORCH_ERROR_CODE_CHECK(call) TORCH_ERROR_CODE_CHECK(call)
#endif

namespace fourdrvo {

using Tensor = torch::stable::Tensor;
using Device = torch::stable::Device;
using ScalarType = torch::headeronly::ScalarType;
using IntArrayRef = torch::headeronly::IntHeaderOnlyArrayRef;
using Half = torch::headeronly::Half;
using BFloat16 = torch::headeronly::BFloat16;

// Element-wise: torch 2.11's HeaderOnlyArrayRef has no operator==.
inline bool same_sizes(IntArrayRef a, IntArrayRef b) {
  if (a.size() != b.size()) return false;
  for (size_t i = 0; i < a.size(); ++i)
    if (a[i] != b[i]) return false;
  return true;
}

inline constexpr ScalarType kFloat = ScalarType::Float;
inline constexpr ScalarType kDouble = ScalarType::Double;
inline constexpr ScalarType kHalf = ScalarType::Half;
inline constexpr ScalarType kBFloat16 = ScalarType::BFloat16;
inline constexpr ScalarType kLong = ScalarType::Long;
inline constexpr ScalarType kInt = ScalarType::Int;

// The ScalarType of a C++ scalar (the accumulation types and the index types the kernels allocate).
template <typename T>
struct scalar_type_of;
template <> struct scalar_type_of<float> { static constexpr ScalarType value = kFloat; };
template <> struct scalar_type_of<double> { static constexpr ScalarType value = kDouble; };
template <> struct scalar_type_of<Half> { static constexpr ScalarType value = kHalf; };
template <> struct scalar_type_of<BFloat16> { static constexpr ScalarType value = kBFloat16; };
template <> struct scalar_type_of<int64_t> { static constexpr ScalarType value = kLong; };
template <> struct scalar_type_of<int32_t> { static constexpr ScalarType value = kInt; };
template <typename T>
inline constexpr ScalarType scalar_type_v = scalar_type_of<T>::value;

// ---- messages ----------------------------------------------------------------------------------

// "[2, 3]", as c10 prints a shape.
inline std::ostream& operator<<(std::ostream& os, IntArrayRef shape) {
  os << "[";
  for (size_t i = 0; i < shape.size(); ++i) os << (i ? ", " : "") << shape[i];
  return os << "]";
}

template <typename... A>
std::string str_cat(const A&... a) {
  std::ostringstream s;
  (s << ... << a);
  return s.str();
}

inline const char* dtype_name(ScalarType st) { return torch::headeronly::toString(st); }

// "cpu", "cuda:0": the way torch.device prints.
inline std::string device_str(const Device& d) {
  std::string s = d.is_cpu() ? "cpu" : d.is_cuda() ? "cuda" : "device";
  if (!d.is_cpu() && d.index() >= 0) s += ":" + std::to_string(d.index());
  return s;
}

#define FDR_TYPE_ERROR_TAG "TypeError: "

// Every check names the argument in its message (see common/checks.h). The exception type picks
// the Python exception torch raises (ValueError, IndexError, RuntimeError; the tag turns the
// last into a TypeError in fourdrvo_ops/_errors.py).
#define FDR_CHECK_THROW(exception, tag, cond, ...) \
  do {                                             \
    if (!(cond)) [[unlikely]]                      \
      throw exception(::fourdrvo::str_cat(tag, __VA_ARGS__)); \
  } while (0)
#define FDR_CHECK_VALUE(cond, ...) FDR_CHECK_THROW(std::invalid_argument, "", cond, __VA_ARGS__)
#define FDR_CHECK_INDEX(cond, ...) FDR_CHECK_THROW(std::out_of_range, "", cond, __VA_ARGS__)
#define FDR_CHECK_TYPE(cond, ...) FDR_CHECK_THROW(std::runtime_error, FDR_TYPE_ERROR_TAG, cond, __VA_ARGS__)
#define FDR_CHECK(cond, ...) FDR_CHECK_THROW(std::runtime_error, "", cond, __VA_ARGS__)

// ---- tensors -----------------------------------------------------------------------------------

// What TensorOptions carried for the kernels: a dtype and a device.
struct TensorOptions {
  ScalarType dtype_;
  Device device_;
  TensorOptions dtype(ScalarType st) const { return {st, device_}; }
  ScalarType dtype() const { return dtype_; }
};

inline TensorOptions options(const Tensor& t) { return {t.scalar_type(), t.device()}; }

// Host overhead: torch::stable's creation and conversion ops go through the boxed dispatcher
// (torch_call_dispatcher: an operator lookup by name and a boxed stack per call), several
// microseconds each, which a radar-scale kernel call makes a dozen of. So tensors are allocated
// with the C shim's empty_strided / zero_ directly, and contig / to_dtype return their input
// without a call when there is nothing to do (as at::Tensor::contiguous and aten::to do).

// A contiguous uninitialised tensor (at::empty).
inline Tensor empty(IntArrayRef shape, const TensorOptions& o) {
  const size_t n = shape.size();
  std::vector<int64_t> strides(n);
  int64_t stride = 1;
  for (size_t i = n; i-- > 0;) {  // c10's contiguous strides: empty dimensions count as 1
    strides[i] = stride;
    stride *= shape[i] > 1 ? shape[i] : 1;
  }
  const int32_t dtype = torch::stable::detail::to<int32_t>(torch::stable::detail::from(o.dtype_));
  const int32_t device_type = torch::stable::detail::to<int32_t>(torch::stable::detail::from(o.device_.type()));
  AtenTensorHandle handle = nullptr;
  STABLE_TORCH_ERROR_CODE_CHECK(aoti_torch_empty_strided(int64_t(n), shape.data(), strides.data(), dtype,
                                                         device_type, o.device_.index(), &handle));
  return Tensor(handle);
}

inline Tensor& fill_zero(Tensor& t) {
  STABLE_TORCH_ERROR_CODE_CHECK(aoti_torch_zero_(t.get()));
  return t;
}

inline Tensor zeros(IntArrayRef shape, const TensorOptions& o) {
  Tensor t = empty(shape, o);
  return fill_zero(t);
}

inline Tensor zeros_like(const Tensor& t) { return zeros(t.sizes(), options(t)); }

inline Tensor contig(const Tensor& t) { return t.is_contiguous() ? t : torch::stable::contiguous(t); }

// t in dtype st (t itself when it has that dtype already).
inline Tensor to_dtype(const Tensor& t, ScalarType st) { return t.scalar_type() == st ? t : torch::stable::to(t, st); }

// t in dtype st, contiguous: how the kernels read an input in their accumulation type.
inline Tensor to_contiguous(const Tensor& t, ScalarType st) { return contig(to_dtype(t, st)); }

inline std::vector<int64_t> shape_of(const Tensor& t) {
  const IntArrayRef s = t.sizes();
  return std::vector<int64_t>(s.begin(), s.end());
}

// ---- parallelism -------------------------------------------------------------------------------

// torch::stable::parallel_for (torch's intra-op pool) for bodies that may throw (the CPU index
// checks): an exception may not cross the C shim, which would report only "API call failed", so
// the first one a chunk throws is kept and rethrown here once every chunk has returned.
template <class F>
void parallel_for(int64_t begin, int64_t end, int64_t grain, const F& f) {
  std::exception_ptr error;
  std::atomic<bool> failed{false};
  torch::stable::parallel_for(begin, end, grain, [&](int64_t b, int64_t e) {
    if (failed.load(std::memory_order_relaxed)) return;
    try {
      f(b, e);
    } catch (...) {
      if (!failed.exchange(true)) error = std::current_exception();
    }
  });
  if (error) std::rethrow_exception(error);
}

// ---- aten through the stable dispatcher ----------------------------------------------------------

// Calls the aten (or any registered) operator `op.overload` with `args`, boxed through the stable
// dispatcher; returns the first of its N outputs (N = 1) or all of them as an array. For the few
// operators torch::stable does not wrap (sort, searchsorted, ...).
template <size_t N = 1, typename... Args>
auto call_op(const char* op, const char* overload, const Args&... args) {
  constexpr size_t n_in = sizeof...(Args);
  std::array<StableIValue, (n_in > N ? n_in : N)> stack{torch::stable::detail::from(args)...};
  STABLE_TORCH_ERROR_CODE_CHECK(torch_call_dispatcher(op, overload, stack.data(), TORCH_ABI_VERSION));
  if constexpr (N == 1) {
    return torch::stable::detail::to<Tensor>(stack[0]);
  } else {
    std::array<Tensor, N> out;
    for (size_t i = 0; i < N; ++i) out[i] = torch::stable::detail::to<Tensor>(stack[i]);
    return out;
  }
}

}  // namespace fourdrvo

// Floating dispatch (float32, float64, float16, bfloat16): the body sees `scalar_t`, as under
// FDR_DISPATCH_FLOATING(...).
#define FDR_DISPATCH_CASE(enum_value, type, ...) \
  case enum_value: {                             \
    using scalar_t = type;                       \
    return __VA_ARGS__();                        \
  }

#define FDR_DISPATCH_FLOATING(st, name, ...)                                                          \
  [&] {                                                                                               \
    const ::fourdrvo::ScalarType fdr_st_ = (st);                                                      \
    switch (fdr_st_) {                                                                                \
      FDR_DISPATCH_CASE(::fourdrvo::kFloat, float, __VA_ARGS__)                                       \
      FDR_DISPATCH_CASE(::fourdrvo::kDouble, double, __VA_ARGS__)                                     \
      FDR_DISPATCH_CASE(::fourdrvo::kHalf, ::fourdrvo::Half, __VA_ARGS__)                             \
      FDR_DISPATCH_CASE(::fourdrvo::kBFloat16, ::fourdrvo::BFloat16, __VA_ARGS__)                     \
      default:                                                                                        \
        throw std::runtime_error(::fourdrvo::str_cat(FDR_TYPE_ERROR_TAG, name, ": unsupported dtype ", \
                                                     ::fourdrvo::dtype_name(fdr_st_)));              \
    }                                                                                                 \
  }()
