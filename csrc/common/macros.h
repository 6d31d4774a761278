// Portability macros so that the math in common/ compiles for both the host (CPU kernels, where the
// CPU tests exercise it) and the device (CUDA kernels).
#pragma once

#if defined(__CUDACC__)
#define FDR_HD __host__ __device__ __forceinline__
#define FDR_UNROLL _Pragma("unroll")
#else
#define FDR_HD inline
#define FDR_UNROLL  // GCC does not know #pragma unroll (a warning); no CPU kernel uses these loops in a hot path
#endif

// Host-side cache prefetch hint (read: rw=0, write: rw=1); a no-op where the compiler has none.
#if defined(__GNUC__) || defined(__clang__)
#define FDR_PREFETCH(ptr, rw) __builtin_prefetch((ptr), (rw))
#else
#define FDR_PREFETCH(ptr, rw) ((void)0)
#endif
