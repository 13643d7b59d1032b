// Host-emulation shim of the CUDA runtime names that csrc/correlation_kernels.cu uses, so a host
// C++ compiler builds it (-DCOSTFORMER_HOST_EMULATION) and the CPU tests run its kernels and
// launchers (tests/test_correlation_cuda_host.py). A grid runs as a loop over its blocks and
// threads, one at a time: the kernels use no shared memory and no barriers, so this is one valid
// schedule, and atomics are plain read-modify-writes.
#pragma once
#include <algorithm>
#include <cmath>
#include <cstdint>

#define __global__
#define __device__
#define __host__
#define __forceinline__ inline
#define __launch_bounds__(...)

using std::max;
using std::min;

struct dim3 {
  unsigned x, y, z;
  dim3(unsigned x_ = 1, unsigned y_ = 1, unsigned z_ = 1) : x(x_), y(y_), z(z_) {}
};
inline thread_local dim3 blockIdx, threadIdx, blockDim, gridDim;

struct float2 { float x, y; };
struct alignas(16) float4 { float x, y, z, w; };
struct alignas(8) uint2 { unsigned x, y; };
struct alignas(16) uint4 { unsigned x, y, z, w; };
inline float4 make_float4(float x, float y, float z, float w) { return {x, y, z, w}; }

using cudaStream_t = void*;
enum cudaError_t { cudaSuccess = 0, cudaErrorInvalidValue = 1 };
inline cudaError_t cudaGetLastError() { return cudaSuccess; }

template <typename T>
inline T __ldg(const T* p) { return *p; }
inline float atomicAdd(float* p, float v) { const float old = *p; *p = old + v; return old; }
inline float __fdividef(float a, float b) { return a / b; }

namespace costformer_host {
template <typename F>
void run_grid(dim3 grid, unsigned block, F&& thread) {
  gridDim = grid;
  blockDim = dim3(block);
  for (unsigned z = 0; z < grid.z; ++z)
    for (unsigned y = 0; y < grid.y; ++y)
      for (unsigned x = 0; x < grid.x; ++x) {
        blockIdx = dim3(x, y, z);
        for (unsigned t = 0; t < block; ++t) {
          threadIdx = dim3(t);
          thread();
        }
      }
}
}  // namespace costformer_host
