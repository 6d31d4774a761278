// Vector and accumulator helpers shared by the CPU and CUDA kernels: the accumulation type of a
// scalar type, an aligned pack of N scalars (one vector load / store), and loads / stores of a pack
// converted to / from the accumulation type. Host and device (FDR_HD), so one definition serves
// both builds; kernel-specific variants (cache-hinted loads, streaming stores, vector atomics)
// stay beside their kernels.
#pragma once

#include <type_traits>

#include "common/macros.h"

namespace fourdrvo {

// float32 accumulation for float16 / bfloat16 / float32 inputs, float64 for float64 (the rule every
// op documents).
template <typename T>
using acc_type_t = std::conditional_t<std::is_same<T, double>::value, double, float>;

// N scalars aligned to their total size, so that one access moves the whole pack.
template <typename T, int N>
struct alignas(sizeof(T) * N) Pack {
  T v[N];
};

// out[e] = p[e] for e < V, converted to acc_t. p must be aligned to sizeof(scalar_t) * V.
template <int V, typename scalar_t, typename acc_t>
FDR_HD void load_vec(const scalar_t* __restrict__ p, acc_t (&out)[V]) {
  const Pack<scalar_t, V> pk = *reinterpret_cast<const Pack<scalar_t, V>*>(p);
  FDR_UNROLL
  for (int e = 0; e < V; ++e) out[e] = static_cast<acc_t>(pk.v[e]);
}

// p[e] = in[e] for e < V, converted to scalar_t, as one store. p must be aligned to sizeof(scalar_t) * V.
template <int V, typename scalar_t, typename acc_t>
FDR_HD void store_vec(scalar_t* p, const acc_t (&in)[V]) {
  Pack<scalar_t, V> pk;
  FDR_UNROLL
  for (int e = 0; e < V; ++e) pk.v[e] = static_cast<scalar_t>(in[e]);
  *reinterpret_cast<Pack<scalar_t, V>*>(p) = pk;
}

}  // namespace fourdrvo
