// Fused homography warping (eq. 1) + group-wise correlation (eq. 2) and the CasMVSNet
// variance cost: launchers of the kernels in correlation_kernels.cu. Pure C++ / CUDA runtime
// interface (raw pointers, no torch), so the kernels compile standalone with nvcc.
//
// Layouts (contiguous): ref [B,C,H,W], src [B,V,C,Hs,Ws] in the feature dtype; proj [B,V,12]
// float32 (rows of (src_proj @ inv(ref_proj))[:3,:4]), 16-byte aligned; depth [B,D,H,W], weights [B,V,H,W]
// float32; out [B,G,D,H,W] (correlation) or [B,C,D,H,W] (variance) in the feature dtype.
// Gradients: gsrc float32 (zero-initialised by the caller, accumulated with atomicAdd), gw
// partials float32 [G,B,V,H,W]: Σ_d ∂L/∂out·S_v / (Σ w + ε), from which the caller forms ∂L/∂w
// (correlation_kernels.cu). The backward passes run in splits (grid.y): the views one by one
// (vsplit, correlation only) and chunks of dchunk hypotheses. With one split gref is in the
// feature dtype and stored (deterministic); with more, gref is float32, zero-initialised by the
// caller and accumulated with atomicAdd, and so is gw when there is more than one chunk. With cl
// gsrc is channels-last, [B,V,Hs,Ws,C], and four channels take one atomic (C / G, or C for the
// variance, a multiple of 4).
#pragma once
#include <cstdint>

namespace costformer {

// dtype codes: 0 = float32, 1 = bfloat16, 2 = float16
// all_groups: 1: one thread computes the groups of an output pixel and hypothesis, 4 at a time
// (a view's projection G / 4 times instead of G), where an instance exists (C / G of 4 or 8); else
// one thread per group. 0: one thread per group.
int corr_forward(int dtype, const void* ref, const void* src, const float* proj, const float* depth,
                 const float* weights, void* out, int B, int C, int H, int W, int Hs, int Ws, int D,
                 int V, int G, int all_groups, void* stream);

int corr_backward(int dtype, const void* gout, const void* ref, const void* src,
                  const float* proj, const float* depth, const float* weights, void* gref,
                  float* gsrc, float* gw, int B, int C, int H, int W, int Hs, int Ws, int D,
                  int V, int G, int vsplit, int dchunk, int cl, void* stream);

int var_forward(int dtype, const void* ref, const void* src, const float* proj, const float* depth,
                void* out, int B, int C, int H, int W, int Hs, int Ws, int D, int V, void* stream);

int var_backward(int dtype, const void* gout, const void* ref, const void* src, const float* proj,
                 const float* depth, void* gref, float* gsrc, int B, int C, int H, int W, int Hs,
                 int Ws, int D, int V, int dchunk, int cl, void* stream);

// Largest channels-per-group the correlation kernels keep in registers.
constexpr int kMaxChannelsPerGroup = 16;

// Largest source plane Hs·Ws: the kernels address up to 32 channel planes of a view from one
// pointer with 32-bit offsets (the all-groups forward: 4 groups of 8), plus a corner index of up to
// one more plane and row: 64 planes of headroom. Larger, or proj not 16-byte aligned:
// cudaErrorInvalidValue.
constexpr long long kMaxSourcePlane = (1LL << 31) / 64;

}  // namespace costformer
