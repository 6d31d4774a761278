#include "cuda/deterministic_scatter.h"

#include "cuda/utils.cuh"

namespace fourdrvo {
namespace cuda {
namespace {

constexpr int kThreads = 256;

template <typename T>
__global__ void segment_sum_kernel(const T* __restrict__ src, const int64_t* __restrict__ perm,
                                   const int64_t* __restrict__ bounds, T* __restrict__ out, int64_t num_rows,
                                   int64_t C) {
  const int64_t t = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (t >= num_rows * C) return;
  const int64_t row = t / C, c = t % C;
  T acc = T(0);
  for (int64_t j = bounds[row]; j < bounds[row + 1]; ++j) acc += src[perm[j] * C + c];
  out[t] = acc;
}

// key[i] = dest[i] where it lies in [0, num_rows), else num_rows: out-of-range destinations sort to
// the end and fall outside every segment.
__global__ void clamp_keys_kernel(const int64_t* __restrict__ dest, int64_t* __restrict__ key, int64_t n,
                                  int64_t num_rows) {
  const int64_t i = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (i >= n) return;
  const int64_t d = dest[i];
  key[i] = (d >= 0 && d < num_rows) ? d : num_rows;
}

// bounds[r] = lower_bound(keys, r) for r in [0, num_rows] (what aten::searchsorted of arange gave).
template <typename K>
__global__ void segment_bounds_kernel(const K* __restrict__ keys, int64_t n, int64_t* __restrict__ bounds,
                                      int64_t num_rows) {
  const int64_t r = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (r > num_rows) return;
  int64_t lo = 0, hi = n;
  while (lo < hi) {
    const int64_t mid = lo + (hi - lo) / 2;
    if (int64_t(keys[mid]) < r) {
      lo = mid + 1;
    } else {
      hi = mid;
    }
  }
  bounds[r] = lo;
}

}  // namespace

std::pair<Tensor, Tensor> stable_sort(const Tensor& keys) {
  // aten::sort.stable(Tensor self, *, bool? stable, int dim=-1, bool descending=False)
  auto r = call_op<2>("aten::sort", "stable", keys, std::optional<bool>(true), int64_t(0), false);
  return {r[0], contig(r[1])};
}

Tensor segment_bounds(const Tensor& sorted_keys, int64_t num_rows) {
  Tensor bounds = empty({num_rows + 1}, options(sorted_keys).dtype(kLong));
  const int64_t n = sorted_keys.numel();
  const Tensor keys = contig(sorted_keys);
  const cudaStream_t stream = current_stream(keys);  // the caller's device guard made keys' device current
  const unsigned blocks = unsigned(ceil_div<int64_t>(num_rows + 1, kThreads));
  if (keys.scalar_type() == kInt) {
    segment_bounds_kernel<int32_t><<<blocks, kThreads, 0, stream>>>(keys.const_data_ptr<int32_t>(), n,
                                                                    bounds.mutable_data_ptr<int64_t>(), num_rows);
  } else {
    segment_bounds_kernel<int64_t><<<blocks, kThreads, 0, stream>>>(keys.const_data_ptr<int64_t>(), n,
                                                                    bounds.mutable_data_ptr<int64_t>(), num_rows);
  }
  FDR_CUDA_KERNEL_LAUNCH_CHECK();
  return bounds;
}

Tensor deterministic_scatter_add(const Tensor& dest_in, const Tensor& src_in, int64_t num_rows) {
  const Tensor src = contig(src_in);
  const Tensor dest = contig(dest_in);
  const int64_t C = src.size(1), R = dest.numel();
  Tensor out = empty({num_rows, C}, options(src));
  if (num_rows == 0 || C == 0) return out;
  const cudaStream_t stream = current_stream(src);  // the caller's device guard made src's device current
  Tensor key = empty({R}, options(dest));
  if (R > 0) {
    clamp_keys_kernel<<<unsigned(ceil_div<int64_t>(R, kThreads)), kThreads, 0, stream>>>(
        dest.const_data_ptr<int64_t>(), key.mutable_data_ptr<int64_t>(), R, num_rows);
    FDR_CUDA_KERNEL_LAUNCH_CHECK();
  }
  const auto [skey, perm] = stable_sort(key);
  const Tensor bounds = segment_bounds(skey, num_rows);
  const int64_t blocks = ceil_div<int64_t>(num_rows * C, kThreads);
  auto launch = [&](auto zero) {
    using scalar_t = decltype(zero);
    segment_sum_kernel<scalar_t><<<unsigned(blocks), kThreads, 0, stream>>>(
        src.const_data_ptr<scalar_t>(), perm.const_data_ptr<int64_t>(), bounds.const_data_ptr<int64_t>(),
        out.mutable_data_ptr<scalar_t>(), num_rows, C);
    FDR_CUDA_KERNEL_LAUNCH_CHECK();
  };
  if (src.scalar_type() == kDouble) {
    launch(double(0));
  } else {
    FDR_CHECK(src.scalar_type() == kFloat, "deterministic_scatter_add: src must be float32 or float64, got ",
              dtype_name(src.scalar_type()));
    launch(float(0));
  }
  return out;
}

}  // namespace cuda
}  // namespace fourdrvo
