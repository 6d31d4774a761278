#include "cuda/deterministic_scatter.h"

#include <ATen/Dispatch.h>
#include <ATen/ops/arange.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/full_like.h>
#include <ATen/ops/searchsorted.h>
#include <ATen/ops/sort.h>
#include <ATen/ops/where.h>

#include "cuda/utils.cuh"

namespace fourdrvo {
namespace cuda {
namespace {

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

}  // namespace

at::Tensor deterministic_scatter_add(const at::Tensor& dest, const at::Tensor& src_in, int64_t num_rows) {
  const at::Tensor src = src_in.contiguous();
  const int64_t C = src.size(1);
  at::Tensor out = at::empty({num_rows, C}, src.options());
  if (num_rows == 0 || C == 0) return out;
  // Out-of-range destinations sort to the end (key num_rows) and fall outside every segment.
  at::Tensor key = at::where(dest.ge(0).logical_and(dest.lt(num_rows)), dest, at::full_like(dest, num_rows));
  auto sorted = at::sort(key, /*stable=*/true, /*dim=*/0, /*descending=*/false);
  const at::Tensor& skey = std::get<0>(sorted);
  const at::Tensor perm = std::get<1>(sorted).contiguous();
  at::Tensor bounds = at::searchsorted(skey, at::arange(num_rows + 1, dest.options())).contiguous();
  const int threads = 256;
  const int64_t blocks = ceil_div<int64_t>(num_rows * C, threads);
  auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES(src.scalar_type(), "deterministic_scatter_add", [&] {
    segment_sum_kernel<scalar_t><<<blocks, threads, 0, stream>>>(
        src.data_ptr<scalar_t>(), perm.data_ptr<int64_t>(), bounds.data_ptr<int64_t>(), out.data_ptr<scalar_t>(),
        num_rows, C);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return out;
}

}  // namespace cuda
}  // namespace fourdrvo
