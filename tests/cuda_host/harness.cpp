// The CUDA correlation kernels and launchers (csrc/correlation_kernels.cu) built by a host C++
// compiler against the shim headers in include/, behind a C interface for ctypes
// (tests/test_correlation_cuda_host.py). Built from the repository root with
//   g++ -std=c++17 -O1 -shared -fPIC -DCOSTFORMER_HOST_EMULATION -Itests/cuda_host/include
//       -Icsrc tests/cuda_host/harness.cpp -o libcorr_host.so
#include "correlation_kernels.cu"

extern "C" {
int cf_corr_forward(int dtype, const void* ref, const void* src, const float* proj, const float* depth,
                    const float* weights, void* out, int B, int C, int H, int W, int Hs, int Ws, int D, int V,
                    int G, int all_groups) {
  return costformer::corr_forward(dtype, ref, src, proj, depth, weights, out, B, C, H, W, Hs, Ws, D, V, G,
                                  all_groups, nullptr);
}
int cf_corr_backward(int dtype, const void* gout, const void* ref, const void* src,
                     const float* proj, const float* depth, const float* weights, void* gref, float* gsrc,
                     float* gw, int B, int C, int H, int W, int Hs, int Ws, int D, int V, int G, int vsplit,
                     int dchunk, int cl) {
  return costformer::corr_backward(dtype, gout, ref, src, proj, depth, weights, gref, gsrc, gw, B, C, H, W,
                                   Hs, Ws, D, V, G, vsplit, dchunk, cl, nullptr);
}
int cf_var_forward(int dtype, const void* ref, const void* src, const float* proj, const float* depth, void* out,
                   int B, int C, int H, int W, int Hs, int Ws, int D, int V) {
  return costformer::var_forward(dtype, ref, src, proj, depth, out, B, C, H, W, Hs, Ws, D, V, nullptr);
}
int cf_var_backward(int dtype, const void* gout, const void* ref, const void* src, const float* proj,
                    const float* depth, void* gref, float* gsrc, int B, int C, int H, int W, int Hs, int Ws,
                    int D, int V, int dchunk, int cl) {
  return costformer::var_backward(dtype, gout, ref, src, proj, depth, gref, gsrc, B, C, H, W, Hs, Ws, D, V,
                                  dchunk, cl, nullptr);
}
}
