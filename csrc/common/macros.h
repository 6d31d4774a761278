// Portability macros so that the math in common/ compiles for both the host (CPU kernels, where the
// CPU tests exercise it) and the device (CUDA kernels).
#pragma once

#if defined(__CUDACC__)
#define FDR_HD __host__ __device__ __forceinline__
#else
#define FDR_HD inline
#endif
