// Small helpers shared by every kernel file (CPU and CUDA).
#pragma once

#if defined(__CUDACC__) || defined(__HIPCC__)
#define PILLAR_HOST_DEVICE __host__ __device__
#define PILLAR_INLINE __forceinline__
#else
#define PILLAR_HOST_DEVICE
#define PILLAR_INLINE inline
#endif
