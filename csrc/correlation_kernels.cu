// Fused homography warping (eq. 1) + group-wise correlation (eq. 2) and the CasMVSNet variance
// cost, forward and backward. Pure CUDA (no torch headers): compiles standalone with
// `nvcc -c -arch=sm_90 correlation_kernels.cu`. Interface and layouts: correlation.h.
//
// One thread per output element in the forward passes (the warped volume is never written);
// the backward passes give one thread a (batch, group or channel chunk, pixel) and a split of
// the views and hypotheses (grid.y, chosen by the caller), gather the reference-feature and
// view-weight gradients in registers (stored when unsplit, added across splits with float32
// atomicAdd) and scatter the source-feature gradients with float32 atomicAdd.
#include <cuda_bf16.h>
#include <cuda_fp16.h>
#include <cuda_runtime.h>

#include <type_traits>

#include "correlation.h"

namespace costformer {
namespace {

constexpr int kThreads = 256;
constexpr int kVarChunk = 8;  // channels per thread in the variance kernels
constexpr float kMinSourceDepth = 1e-3f;
constexpr float kViewWeightEps = 1e-5f;

__device__ __forceinline__ float ld(const float* p) { return __ldg(p); }
__device__ __forceinline__ float ld(const __nv_bfloat16* p) { return __bfloat162float(__ldg(p)); }
__device__ __forceinline__ float ld(const __half* p) { return __half2float(__ldg(p)); }
__device__ __forceinline__ void st(float* p, float v) { *p = v; }
__device__ __forceinline__ void st(__nv_bfloat16* p, float v) { *p = __float2bfloat16(v); }
__device__ __forceinline__ void st(__half* p, float v) { *p = __float2half(v); }

// p, held in registers as it is: ptxas otherwise splits a loop-invariant pointer back into
// its kernel-argument base and a 64-bit index and adds them again at every load (the backward's
// bilinear samples: 5 instructions a load). Read-only pointers only: the loads through it are
// __ldg's ld.global.nc whatever the compiler knows of its address space.
template <typename T>
__device__ __forceinline__ const T* in_registers(const T* p) {
  uintptr_t u = reinterpret_cast<uintptr_t>(p);
#ifdef __CUDA_ARCH__
  asm("" : "+l"(u));
#endif
  return reinterpret_cast<const T*>(u);
}

struct Corners {
  int i00;          // flat index of the top-left corner
  int i10;          // i00 + Ws: the corner below it
  float w[4];       // bilinear weights: (y0,x0), (y0,x1), (y1,x0), (y1,x1)
  bool m[4];        // corner inside the source image (and the point in front of the camera)
  bool any;
};

// Eq. 1: project reference pixel (px, py) at depth dep with the 3x4 matrix P (float32). The
// perspective division is one approximate reciprocal (MUFU.RCP, ~1 ulp) and two products, as the
// Triton kernel's division (div.full, 2 ulp); IEEE division cost about 20 instructions a view.
__device__ __forceinline__ Corners project(const float* __restrict__ P, float px, float py,
                                           float dep, int Hs, int Ws) {
  const float X = (P[0] * px + P[1] * py + P[2]) * dep + P[3];
  const float Y = (P[4] * px + P[5] * py + P[6]) * dep + P[7];
  const float Z = (P[8] * px + P[9] * py + P[10]) * dep + P[11];
  const bool valid = Z > kMinSourceDepth;
  const float rz = __fdividef(1.f, valid ? Z : 1.f);
  const float x = fminf(fmaxf(X * rz, -2.f), (float)Ws + 1.f);
  const float y = fminf(fmaxf(Y * rz, -2.f), (float)Hs + 1.f);
  const float x0f = floorf(x), y0f = floorf(y);
  const float fx = x - x0f, fy = y - y0f;
  const int x0 = (int)x0f, y0 = (int)y0f;
  const bool vx0 = x0 >= 0 && x0 < Ws, vx1 = x0 >= -1 && x0 < Ws - 1;
  const bool vy0 = valid && y0 >= 0 && y0 < Hs, vy1 = valid && y0 >= -1 && y0 < Hs - 1;
  Corners c;
  c.i00 = y0 * Ws + x0;
  c.i10 = c.i00 + Ws;
  c.w[0] = (1.f - fx) * (1.f - fy);
  c.w[1] = fx * (1.f - fy);
  c.w[2] = (1.f - fx) * fy;
  c.w[3] = fx * fy;
  c.m[0] = vx0 && vy0;
  c.m[1] = vx1 && vy0;
  c.m[2] = vx0 && vy1;
  c.m[3] = vx1 && vy1;
  c.any = c.m[0] || c.m[1] || c.m[2] || c.m[3];
  return c;
}

// A view's 12 projection values in three 16-byte loads (proj is 16-byte aligned, which the
// launchers check, and its rows are 48 bytes).
__device__ __forceinline__ void load_proj(const float* __restrict__ proj, float* P) {
#pragma unroll
  for (int i = 0; i < 3; ++i) {
    const float4 q = __ldg(reinterpret_cast<const float4*>(proj) + i);
    P[4 * i] = q.x;
    P[4 * i + 1] = q.y;
    P[4 * i + 2] = q.z;
    P[4 * i + 3] = q.w;
  }
}

// The bilinear sample of the channel plane at base + off (off: its element offset from base, such
// as k·Hs·Ws for channel k; the launchers keep Hs·Ws at most kMaxSourcePlane, so it fits). Each
// corner row's address is base plus one 32-bit index (one wide multiply-add): ptxas turned the
// 64-bit per-channel index arithmetic of plane pointers into 10-16 instructions a channel.
template <typename T>
__device__ __forceinline__ float sample(const T* __restrict__ base, const Corners& c, int off) {
  const T* p0 = base + (c.i00 + off);
  const T* p1 = base + (c.i10 + off);
  float s = 0.f;
  if (c.m[0]) s += c.w[0] * ld(p0);
  if (c.m[1]) s += c.w[1] * ld(p0 + 1);
  if (c.m[2]) s += c.w[2] * ld(p1);
  if (c.m[3]) s += c.w[3] * ld(p1 + 1);
  return s;
}

__device__ __forceinline__ void scatter(float* __restrict__ base, const Corners& c, int off, float t) {
  float* p0 = base + (c.i00 + off);
  float* p1 = base + (c.i10 + off);
  if (c.m[0]) atomicAdd(p0, t * c.w[0]);
  if (c.m[1]) atomicAdd(p0 + 1, t * c.w[1]);
  if (c.m[2]) atomicAdd(p1, t * c.w[2]);
  if (c.m[3]) atomicAdd(p1 + 1, t * c.w[3]);
}

__device__ __forceinline__ void add4(float* __restrict__ p, float a, float b, float c, float d) {
#if __CUDA_ARCH__ >= 900
  atomicAdd(reinterpret_cast<float4*>(p), make_float4(a, b, c, d));  // one REDG.ADD.F32x4
#else
  atomicAdd(p, a);
  atomicAdd(p + 1, b);
  atomicAdd(p + 2, c);
  atomicAdd(p + 3, d);
#endif
}

// Channels-last bilinear scatter into a float32 gradient [.., Hs, Ws, C]: ``base`` points at
// channel c0 of pixel 0, t[k] goes to channel c0 + k for k < n. n, c0 and C are multiples of 4
// (16-byte alignment), so four channels take one vector atomic (sm_90) instead of four.
template <int kN>
__device__ __forceinline__ void scatter_cl(float* __restrict__ base, const Corners& c, int Ws, int C,
                                           const float (&t)[kN], int n) {
  // the corners' channel c0: one wide multiply-add for the first, a 32-bit step to the others
  float* const q00 = base + (long long)c.i00 * C;
  float* const q10 = q00 + Ws * C;
  float* const qs[4] = {q00, q00 + C, q10, q10 + C};
#pragma unroll
  for (int m = 0; m < 4; ++m) {
    if (!c.m[m]) continue;
    float* q = qs[m];
    const float w = c.w[m];
#pragma unroll
    for (int k = 0; k < kN; k += 4)
      if (k < n) add4(q + k, t[k] * w, t[k + 1] * w, t[k + 2] * w, t[k + 3] * w);
  }
}

// A thread's pending bilinear scatter into one source view's gradient: the four corners of one
// source cell (i00 and the corner masks) and what the hypotheses that fell into that cell add to
// each of their kMaxK channels. PatchmatchNet's hypotheses are sorted by depth, so a pixel's
// consecutive hypotheses often project into the same cell (at the correlations of a 640x512 forward
// of the published weights: 14-63 % of them on the synthetic scenes, 65-92 % on the benchmarks'
// training batch): they are summed in registers and leave in one set of atomics when the cell
// changes, not one set each. Two cells share i00 only across a row's end ((y, Ws - 1) and (y + 1, -1)),
// and their in-image corners differ, so the masks are compared too. (Carrying the shared corners
// into a neighbouring cell as well was slower: docs/performance.md.)
template <int kMaxK>
struct PendingScatter {
  int i00 = 0, i10 = 0, mask = -1;  // mask -1: nothing pending
  float a[4][kMaxK];
};

__device__ __forceinline__ int corner_mask(const Corners& c) {
  return (int)c.m[0] | (int)c.m[1] << 1 | (int)c.m[2] << 2 | (int)c.m[3] << 3;
}

// The pending sums' atomics: channel planes plane apart (NCHW), or channels-last with pixel pitch C
// and four channels a vector atomic (CL; n, the base's channel and C multiples of 4).
template <bool CL, int kMaxK>
__device__ __forceinline__ void flush_scatter(PendingScatter<kMaxK>& q, float* __restrict__ base, int Ws, int C,
                                              int plane, int n) {
  if (q.mask < 0) return;
  if (CL) {
    float* const q00 = base + (long long)q.i00 * C;
    float* const q10 = q00 + Ws * C;
    float* const qs[4] = {q00, q00 + C, q10, q10 + C};
#pragma unroll
    for (int m = 0; m < 4; ++m) {
      if (!(q.mask >> m & 1)) continue;
#pragma unroll
      for (int k = 0; k < kMaxK; k += 4)
        if (k < n) add4(qs[m] + k, q.a[m][k], q.a[m][k + 1], q.a[m][k + 2], q.a[m][k + 3]);
    }
  } else {
    const int offs[4] = {q.i00, q.i00 + 1, q.i10, q.i10 + 1};
#pragma unroll
    for (int m = 0; m < 4; ++m) {
      if (!(q.mask >> m & 1)) continue;
#pragma unroll
      for (int k = 0; k < kMaxK; ++k)
        if (k < n) atomicAdd(base + (offs[m] + k * plane), q.a[m][k]);
    }
  }
  q.mask = -1;
}

// Adds t[k]·w[m] of the cell of c (which must have a corner inside the image) to q, after
// flushing what was pending for another cell.
template <bool CL, int kMaxK>
__device__ __forceinline__ void merge_scatter(PendingScatter<kMaxK>& q, float* __restrict__ base, const Corners& c,
                                              int Ws, int C, int plane, const float (&t)[kMaxK], int n) {
  const int mask = corner_mask(c);
  if (q.mask >= 0 && (q.i00 != c.i00 || q.mask != mask)) flush_scatter<CL>(q, base, Ws, C, plane, n);
  const bool add = q.mask >= 0;  // add to the pending sums, or start them
  q.i00 = c.i00;
  q.i10 = c.i10;
  q.mask = mask;
#pragma unroll
  for (int m = 0; m < 4; ++m)
#pragma unroll
    for (int k = 0; k < kMaxK; ++k) q.a[m][k] = (add ? q.a[m][k] : 0.f) + t[k] * c.w[m];
}

// out[b,g,d,p] = Σ_v w_v S_v / (Σ_v w_v + ε), or S_0 unweighted (eq. 2).
template <typename T, bool WEIGHTED, int kMaxK>
__global__ void __launch_bounds__(kThreads, 1) corr_fwd_kernel(
    const T* __restrict__ ref, const T* __restrict__ src, const float* __restrict__ proj,
    const float* __restrict__ depth, const float* __restrict__ weights, T* __restrict__ out,
    int B, int C, int H, int W, int Hs, int Ws, int D, int V, int G) {
  const long long HW = (long long)H * W, HWs = (long long)Hs * Ws;
  const int HWs32 = Hs * Ws;  // at most kMaxSourcePlane (the launchers check)
  const long long idx = (long long)blockIdx.x * blockDim.x + threadIdx.x;
  if (idx >= (long long)B * G * D * HW) return;
  const int p = (int)(idx % HW);
  long long t = idx / HW;
  const int d = (int)(t % D);
  t /= D;
  const int g = (int)(t % G);
  const int b = (int)(t / G);
  const int cpg = C / G;
  const float inv_cpg = 1.f / (float)cpg;
  const float px = (float)(p % W), py = (float)(p / W);
  float r[kMaxK];
  const T* refp = ref + ((long long)b * C + (long long)g * cpg) * HW + p;
#pragma unroll
  for (int k = 0; k < kMaxK; ++k) r[k] = k < cpg ? ld(refp + k * HW) : 0.f;
  const float dep = __ldg(depth + ((long long)b * D + d) * HW + p);
  // per view: the projection, the group's first source channel plane and the pixel's weight
  const float* pv = proj + (long long)b * V * 12;
  const T* sv = src + ((long long)b * V * C + (long long)g * cpg) * HWs;
  const float* wvp = WEIGHTED ? weights + (long long)b * V * HW + p : nullptr;
  float acc = 0.f, wsum = 0.f;
  for (int v = 0; v < V; ++v, pv += 12, sv += C * HWs) {
    float P[12];
    load_proj(pv, P);
    const Corners cr = project(P, px, py, dep, Hs, Ws);
    float dot = 0.f;
    if (cr.any) {
      const T* sp = in_registers(sv);
#pragma unroll
      for (int k = 0; k < kMaxK; ++k)
        if (k < cpg) dot += r[k] * sample(sp, cr, k * HWs32);
    }
    const float sim = dot * inv_cpg;
    if (WEIGHTED) {
      const float wv = __ldg(wvp + v * HW);
      acc += wv * sim;
      wsum += wv;
    } else {
      acc += sim;
    }
  }
  if (WEIGHTED) acc = acc / (wsum + kViewWeightEps);
  st(out + idx, acc);
}

// The same output with the groups of a pixel and hypothesis in one thread, kGB groups per pass
// (registers: kGB·kCpg reference channels stay live over the views): a view's projection and
// corner weights are computed once per pass, G / kGB times, where the kernel above computes them
// G times, and the pass's kGB dot products are independent work for the thread.
// (A minimum of one block per SM in the launch bounds, as every kernel here has: without it ptxas
// held some instances at 64-128 registers and spilled; with it, 94-158 and no spill.)
template <typename T, bool WEIGHTED, int kCpg, int kGB>
__global__ void __launch_bounds__(kThreads, 1) corr_fwd_allg_kernel(
    const T* __restrict__ ref, const T* __restrict__ src, const float* __restrict__ proj,
    const float* __restrict__ depth, const float* __restrict__ weights, T* __restrict__ out,
    int B, int C, int H, int W, int Hs, int Ws, int D, int V, int G) {
  const long long HW = (long long)H * W, HWs = (long long)Hs * Ws;
  const int HWs32 = Hs * Ws;  // at most kMaxSourcePlane (the launchers check)
  const long long idx = (long long)blockIdx.x * blockDim.x + threadIdx.x;
  if (idx >= (long long)B * D * HW) return;
  const int p = (int)(idx % HW);
  const long long t = idx / HW;
  const int d = (int)(t % D);
  const int b = (int)(t / D);
  constexpr float inv_cpg = 1.f / (float)kCpg;
  const float px = (float)(p % W), py = (float)(p / W);
  const float dep = __ldg(depth + ((long long)b * D + d) * HW + p);
  for (int g0 = 0; g0 < G; g0 += kGB) {
    float r[kGB * kCpg], acc[kGB];
    const T* refp = ref + ((long long)b * C + (long long)g0 * kCpg) * HW + p;
#pragma unroll
    for (int j = 0; j < kGB; ++j) {
      acc[j] = 0.f;
#pragma unroll
      for (int k = 0; k < kCpg; ++k) r[j * kCpg + k] = g0 + j < G ? ld(refp + (j * kCpg + k) * HW) : 0.f;
    }
    float wsum = 0.f;
    // per view: the pass's first channel plane
    const float* pv = proj + (long long)b * V * 12;
    const T* sv = src + ((long long)b * V * C + (long long)g0 * kCpg) * HWs;
    for (int v = 0; v < V; ++v, pv += 12, sv += C * HWs) {
      float P[12];
      load_proj(pv, P);
      const Corners cr = project(P, px, py, dep, Hs, Ws);
      const float wv = WEIGHTED ? __ldg(weights + ((long long)b * V + v) * HW + p) : 1.f;
      wsum += wv;
      if (!cr.any) continue;
      const T* sp = in_registers(sv);
#pragma unroll
      for (int j = 0; j < kGB; ++j) {
        if (g0 + j < G) {
          float dot = 0.f;
#pragma unroll
          for (int k = 0; k < kCpg; ++k) dot += r[j * kCpg + k] * sample(sp, cr, (j * kCpg + k) * HWs32);
          acc[j] += wv * dot * inv_cpg;
        }
      }
    }
    const float norm = WEIGHTED ? 1.f / (wsum + kViewWeightEps) : 1.f;
    T* o = out + (((long long)b * G + g0) * D + d) * HW + p;
#pragma unroll
    for (int j = 0; j < kGB; ++j)
      if (g0 + j < G) st(o + (long long)j * D * HW, acc[j] * norm);
  }
}

// One thread per (b, g, p) and split: blockIdx.y picks the views (all, or one with vsplit) and
// a chunk of dchunk hypotheses. Unsplit (gridDim.y == 1) the thread owns its reference-feature
// gradient and stores it in T (deterministic); split, the splits of a pixel add theirs into a
// zero-initialised float32 buffer with atomicAdd, and so do the view-weight partials when the
// hypotheses are chunked (more than one chunk). The view-weight partial is
// A_v = Σ_d ∂L/∂out_d · S_v,d / (Σ_u w_u + ε); the caller forms ∂L/∂w_v = A_v − Σ_u w̃_u A_u
// (w̃_u = w_u / (Σ w + ε)), which is exact and never subtracts the rounded 16-bit output (where
// the views agree, that subtraction left an error of the output's rounding; the output is not read).
// CL: the source-feature gradient is channels-last, [B, V, Hs, Ws, C], scattered four channels
// per atomic (needs C / G a multiple of 4).
template <typename T, bool WEIGHTED, bool CL, int kMaxK>
__global__ void __launch_bounds__(kThreads, 1) corr_bwd_kernel(
    const T* __restrict__ gout, const T* __restrict__ ref, const T* __restrict__ src,
    const float* __restrict__ proj, const float* __restrict__ depth,
    const float* __restrict__ weights, void* __restrict__ gref_out, float* __restrict__ gsrc,
    float* __restrict__ gw, int B, int C, int H, int W, int Hs, int Ws, int D, int V, int G,
    int vsplit, int dchunk) {
  const long long HW = (long long)H * W, HWs = (long long)Hs * Ws;
  const int HWs32 = Hs * Ws;  // at most kMaxSourcePlane (the launchers check)
  const long long idx = (long long)blockIdx.x * blockDim.x + threadIdx.x;
  if (idx >= (long long)B * G * HW) return;
  const int p = (int)(idx % HW);
  const long long t = idx / HW;
  const int g = (int)(t % G);
  const int b = (int)(t / G);
  const int nchunks = max(1, (D + dchunk - 1) / dchunk);  // D = 0: one empty chunk (zero gradients)
  const int split = (int)blockIdx.y;
  const int chunk = split % nchunks;
  const int v0 = vsplit ? split / nchunks : 0, v1 = vsplit ? v0 + 1 : V;
  const int d0 = chunk * dchunk, d1 = min(D, d0 + dchunk);
  const bool atomic_gref = gridDim.y > 1, atomic_gw = nchunks > 1;
  const int cpg = C / G;
  const float inv_cpg = 1.f / (float)cpg;
  const float px = (float)(p % W), py = (float)(p / W);
  float r[kMaxK], gr[kMaxK];
  const long long cbase = ((long long)b * C + (long long)g * cpg) * HW + p;
#pragma unroll
  for (int k = 0; k < kMaxK; ++k) {
    r[k] = k < cpg ? ld(ref + cbase + k * HW) : 0.f;
    gr[k] = 0.f;
  }
  float inv_den = 1.f;
  if (WEIGHTED) {
    float wsum = 0.f;
    for (int v = 0; v < V; ++v) wsum += __ldg(weights + ((long long)b * V + v) * HW + p);
    inv_den = 1.f / (wsum + kViewWeightEps);
  }
  for (int v = v0; v < v1; ++v) {
    float P[12];
    load_proj(proj + ((long long)b * V + v) * 12, P);
    const float scale =
        (WEIGHTED ? __ldg(weights + ((long long)b * V + v) * HW + p) * inv_den : 1.f) * inv_cpg;
    const long long sbase = (((long long)b * V + v) * C + (long long)g * cpg) * HWs;
    const T* sp = in_registers(src + sbase);
    float* gp = CL ? gsrc + ((long long)b * V + v) * HWs * C + (long long)g * cpg : gsrc + sbase;
    float gwacc = 0.f;
    PendingScatter<kMaxK> pending;
    for (int d = d0; d < d1; ++d) {
      const long long oidx = (((long long)b * G + g) * D + d) * HW + p;
      const float go = ld(gout + oidx);
      const float dep = __ldg(depth + ((long long)b * D + d) * HW + p);
      const Corners cr = project(P, px, py, dep, Hs, Ws);
      float dot = 0.f;
      if (cr.any) {
        const float gs = go * scale;
        float tk[kMaxK];
#pragma unroll
        for (int k = 0; k < kMaxK; ++k) {
          tk[k] = gs * r[k];
          if (k < cpg) {
            const float s = sample(sp, cr, k * HWs32);
            dot += r[k] * s;
            gr[k] += gs * s;
          }
        }
        merge_scatter<CL>(pending, gp, cr, Ws, C, HWs32, tk, cpg);
      }
      if (WEIGHTED) gwacc += go * dot;
    }
    flush_scatter<CL>(pending, gp, Ws, C, HWs32, cpg);
    if (WEIGHTED) {
      float* gwp = gw + (((long long)g * B + b) * V + v) * HW + p;
      if (atomic_gw) atomicAdd(gwp, gwacc * (inv_cpg * inv_den));
      else *gwp = gwacc * (inv_cpg * inv_den);
    }
  }
  if (atomic_gref) {
    float* gref = static_cast<float*>(gref_out);
#pragma unroll
    for (int k = 0; k < kMaxK; ++k)
      if (k < cpg) atomicAdd(gref + cbase + k * HW, gr[k]);
  } else {
    T* gref = static_cast<T*>(gref_out);
#pragma unroll
    for (int k = 0; k < kMaxK; ++k)
      if (k < cpg) st(gref + cbase + k * HW, gr[k]);
  }
}

// Variance: one thread per (b, channel chunk, d, p).
template <typename T>
__global__ void __launch_bounds__(kThreads) var_fwd_kernel(
    const T* __restrict__ ref, const T* __restrict__ src, const float* __restrict__ proj,
    const float* __restrict__ depth, T* __restrict__ out, int B, int C, int H, int W, int Hs,
    int Ws, int D, int V) {
  const long long HW = (long long)H * W, HWs = (long long)Hs * Ws;
  const int HWs32 = Hs * Ws;  // at most kMaxSourcePlane (the launchers check)
  const int ncb = (C + kVarChunk - 1) / kVarChunk;
  const long long idx = (long long)blockIdx.x * blockDim.x + threadIdx.x;
  if (idx >= (long long)B * ncb * D * HW) return;
  const int p = (int)(idx % HW);
  long long t = idx / HW;
  const int d = (int)(t % D);
  t /= D;
  const int cb = (int)(t % ncb);
  const int b = (int)(t / ncb);
  const int c0 = cb * kVarChunk;
  const float inv_n = 1.f / (float)(V + 1);
  const float px = (float)(p % W), py = (float)(p / W);
  float s1[kVarChunk], s2[kVarChunk];
#pragma unroll
  for (int k = 0; k < kVarChunk; ++k) {
    const float r = c0 + k < C ? ld(ref + ((long long)b * C + c0 + k) * HW + p) : 0.f;
    s1[k] = r;
    s2[k] = r * r;
  }
  const float dep = __ldg(depth + ((long long)b * D + d) * HW + p);
  for (int v = 0; v < V; ++v) {
    float P[12];
    load_proj(proj + ((long long)b * V + v) * 12, P);
    const Corners cr = project(P, px, py, dep, Hs, Ws);
    if (!cr.any) continue;
    const T* sp = in_registers(src + (((long long)b * V + v) * C + c0) * HWs);
#pragma unroll
    for (int k = 0; k < kVarChunk; ++k) {
      if (c0 + k < C) {
        const float s = sample(sp, cr, k * HWs32);
        s1[k] += s;
        s2[k] += s * s;
      }
    }
  }
#pragma unroll
  for (int k = 0; k < kVarChunk; ++k) {
    if (c0 + k < C) {
      const float m = s1[k] * inv_n;
      st(out + (((long long)b * C + c0 + k) * D + d) * HW + p, s2[k] * inv_n - m * m);
    }
  }
}

// Variance backward: one thread per (b, channel chunk, p) and chunk of dchunk hypotheses
// (blockIdx.y). With one chunk the thread stores its reference-feature gradient in T; with more,
// the chunks add theirs into a zero-initialised float32 buffer with atomicAdd. CL: the
// source-feature gradient is channels-last, [B, V, Hs, Ws, C] (needs C a multiple of 4).
template <typename T, bool CL>
__global__ void __launch_bounds__(kThreads, 1) var_bwd_kernel(
    const T* __restrict__ gout, const T* __restrict__ ref, const T* __restrict__ src,
    const float* __restrict__ proj, const float* __restrict__ depth, void* __restrict__ gref_out,
    float* __restrict__ gsrc, int B, int C, int H, int W, int Hs, int Ws, int D, int V, int dchunk) {
  const long long HW = (long long)H * W, HWs = (long long)Hs * Ws;
  const int HWs32 = Hs * Ws;  // at most kMaxSourcePlane (the launchers check)
  const int ncb = (C + kVarChunk - 1) / kVarChunk;
  const long long idx = (long long)blockIdx.x * blockDim.x + threadIdx.x;
  if (idx >= (long long)B * ncb * HW) return;
  const int p = (int)(idx % HW);
  const long long t = idx / HW;
  const int cb = (int)(t % ncb);
  const int b = (int)(t / ncb);
  const int c0 = cb * kVarChunk;
  const float inv_n = 1.f / (float)(V + 1);
  const float px = (float)(p % W), py = (float)(p / W);
  float r[kVarChunk], gr[kVarChunk];
#pragma unroll
  for (int k = 0; k < kVarChunk; ++k) {
    r[k] = c0 + k < C ? ld(ref + ((long long)b * C + c0 + k) * HW + p) : 0.f;
    gr[k] = 0.f;
  }
  const int d0 = (int)blockIdx.y * dchunk, d1 = min(D, d0 + dchunk);
  for (int d = d0; d < d1; ++d) {
    const float dep = __ldg(depth + ((long long)b * D + d) * HW + p);
    float kk[kVarChunk], mean[kVarChunk];
#pragma unroll
    for (int k = 0; k < kVarChunk; ++k) {
      kk[k] = c0 + k < C ? ld(gout + (((long long)b * C + c0 + k) * D + d) * HW + p) * 2.f * inv_n : 0.f;
      mean[k] = r[k];
    }
    for (int v = 0; v < V; ++v) {
      float P[12];
      load_proj(proj + ((long long)b * V + v) * 12, P);
      const Corners cr = project(P, px, py, dep, Hs, Ws);
      if (!cr.any) continue;
      const T* sp = in_registers(src + (((long long)b * V + v) * C + c0) * HWs);
#pragma unroll
      for (int k = 0; k < kVarChunk; ++k)
        if (c0 + k < C) mean[k] += sample(sp, cr, k * HWs32);
    }
#pragma unroll
    for (int k = 0; k < kVarChunk; ++k) {
      mean[k] *= inv_n;
      gr[k] += kk[k] * (r[k] - mean[k]);
    }
    for (int v = 0; v < V; ++v) {
      float P[12];
      load_proj(proj + ((long long)b * V + v) * 12, P);
      const Corners cr = project(P, px, py, dep, Hs, Ws);
      if (!cr.any) continue;
      const long long sbase = (((long long)b * V + v) * C + c0) * HWs;
      const T* sp = in_registers(src + sbase);
      float tk[kVarChunk];
#pragma unroll
      for (int k = 0; k < kVarChunk; ++k) {
        tk[k] = 0.f;
        if (c0 + k < C) {
          const float s = sample(sp, cr, k * HWs32);
          tk[k] = kk[k] * (s - mean[k]);
          if (!CL) scatter(gsrc + sbase, cr, k * HWs32, tk[k]);
        }
      }
      if (CL) scatter_cl(gsrc + ((long long)b * V + v) * HWs * C + c0, cr, Ws, C, tk, min(kVarChunk, C - c0));
    }
  }
  if (gridDim.y > 1) {
    float* gref = static_cast<float*>(gref_out);
#pragma unroll
    for (int k = 0; k < kVarChunk; ++k)
      if (c0 + k < C) atomicAdd(gref + ((long long)b * C + c0 + k) * HW + p, gr[k]);
  } else {
    T* gref = static_cast<T*>(gref_out);
#pragma unroll
    for (int k = 0; k < kVarChunk; ++k)
      if (c0 + k < C) st(gref + ((long long)b * C + c0 + k) * HW + p, gr[k]);
  }
}

inline unsigned blocks(long long n) { return (unsigned)((n + kThreads - 1) / kThreads); }

// Every launch: kThreads a block on the caller's stream. With COSTFORMER_HOST_EMULATION (a host
// C++ compiler and the shim headers of tests/cuda_host/) the grid runs as a loop over its blocks
// and threads, so the CPU tests check these kernels and launchers against the references.
template <typename... KArgs, typename... Args>
void launch(void (*kernel)(KArgs...), dim3 grid, cudaStream_t s, Args... args) {
#ifdef COSTFORMER_HOST_EMULATION
  costformer_host::run_grid(grid, kThreads, [&] { kernel(static_cast<KArgs>(args)...); });
#else
  kernel<<<grid, kThreads, 0, s>>>(static_cast<KArgs>(args)...);
#endif
}

// What every launcher needs of its source planes and projections (correlation.h).
inline bool bad_geometry(const float* proj, int Hs, int Ws) {
  return (long long)Hs * Ws > kMaxSourcePlane || reinterpret_cast<uintptr_t>(proj) % 16 != 0;
}

// Channels per group kept in registers: 4, 8 or 16 (the smallest that holds C / G).
#define COSTFORMER_DISPATCH_K(cpg, KERNEL, WEIGHTED, ...)                   \
  if ((cpg) <= 4) launch(KERNEL<T, WEIGHTED, 4>, grid, s, __VA_ARGS__);      \
  else if ((cpg) <= 8) launch(KERNEL<T, WEIGHTED, 8>, grid, s, __VA_ARGS__); \
  else launch(KERNEL<T, WEIGHTED, 16>, grid, s, __VA_ARGS__);

template <typename T, bool WEIGHTED, bool CL, typename... Args>
void launch_corr_bwd(int cpg, dim3 grid, cudaStream_t s, Args... args) {
  if (cpg <= 4) launch(corr_bwd_kernel<T, WEIGHTED, CL, 4>, grid, s, args...);
  else if (cpg <= 8) launch(corr_bwd_kernel<T, WEIGHTED, CL, 8>, grid, s, args...);
  else launch(corr_bwd_kernel<T, WEIGHTED, CL, 16>, grid, s, args...);
}

// The all-groups forward where it has an instance (C / G of 4 or 8: 4 groups per pass).
template <typename T, bool WEIGHTED>
bool launch_corr_fwd_allg(cudaStream_t s, const T* ref, const T* src, const float* proj,
                          const float* depth, const float* weights, T* out, int B, int C, int H,
                          int W, int Hs, int Ws, int D, int V, int G) {
  const int cpg = C / G;
  const unsigned grid = blocks((long long)B * D * H * W);
  if (cpg == 4)
    launch(corr_fwd_allg_kernel<T, WEIGHTED, 4, 4>, grid, s, ref, src, proj, depth, weights, out, B, C, H, W,
           Hs, Ws, D, V, G);
  else if (cpg == 8)
    launch(corr_fwd_allg_kernel<T, WEIGHTED, 8, 4>, grid, s, ref, src, proj, depth, weights, out, B, C, H, W,
           Hs, Ws, D, V, G);
  else
    return false;
  return true;
}

template <typename T>
int corr_forward_t(const void* ref, const void* src, const float* proj, const float* depth,
                   const float* weights, void* out, int B, int C, int H, int W, int Hs, int Ws,
                   int D, int V, int G, int all_groups, cudaStream_t s) {
  const long long n = (long long)B * G * D * H * W;
  if (n == 0) return 0;
  if (all_groups) {
#define COSTFORMER_ALLG_ARGS \
  s, (const T*)ref, (const T*)src, proj, depth, weights, (T*)out, B, C, H, W, Hs, Ws, D, V, G
    const bool done = weights ? launch_corr_fwd_allg<T, true>(COSTFORMER_ALLG_ARGS)
                              : launch_corr_fwd_allg<T, false>(COSTFORMER_ALLG_ARGS);
#undef COSTFORMER_ALLG_ARGS
    if (done) return (int)cudaGetLastError();
  }
  const unsigned grid = blocks(n);
  if (weights) {
    COSTFORMER_DISPATCH_K(C / G, corr_fwd_kernel, true, (const T*)ref, (const T*)src, proj, depth,
                          weights, (T*)out, B, C, H, W, Hs, Ws, D, V, G)
  } else {
    COSTFORMER_DISPATCH_K(C / G, corr_fwd_kernel, false, (const T*)ref, (const T*)src, proj, depth,
                          weights, (T*)out, B, C, H, W, Hs, Ws, D, V, G)
  }
  return (int)cudaGetLastError();
}

template <typename T>
int corr_backward_t(const void* gout, const void* ref, const void* src,
                    const float* proj, const float* depth, const float* weights, void* gref,
                    float* gsrc, float* gw, int B, int C, int H, int W, int Hs, int Ws, int D,
                    int V, int G, int vsplit, int dchunk, int cl, cudaStream_t s) {
  const long long n = (long long)B * G * H * W;
  if (n == 0) return 0;
  const dim3 grid(blocks(n), (vsplit ? V : 1) * max(1, (D + dchunk - 1) / dchunk));
#define COSTFORMER_CORR_BWD_ARGS                                                               \
  (const T*)gout, (const T*)ref, (const T*)src, proj, depth, weights, gref, gsrc, gw, B, C, H, W, \
      Hs, Ws, D, V, G, vsplit, dchunk
  const int cpg = C / G;
  if (weights && cl) launch_corr_bwd<T, true, true>(cpg, grid, s, COSTFORMER_CORR_BWD_ARGS);
  else if (weights) launch_corr_bwd<T, true, false>(cpg, grid, s, COSTFORMER_CORR_BWD_ARGS);
  else if (cl) launch_corr_bwd<T, false, true>(cpg, grid, s, COSTFORMER_CORR_BWD_ARGS);
  else launch_corr_bwd<T, false, false>(cpg, grid, s, COSTFORMER_CORR_BWD_ARGS);
#undef COSTFORMER_CORR_BWD_ARGS
  return (int)cudaGetLastError();
}

template <typename T>
int var_forward_t(const void* ref, const void* src, const float* proj, const float* depth,
                  void* out, int B, int C, int H, int W, int Hs, int Ws, int D, int V,
                  cudaStream_t s) {
  const long long n = (long long)B * ((C + kVarChunk - 1) / kVarChunk) * D * H * W;
  if (n == 0) return 0;
  launch(var_fwd_kernel<T>, blocks(n), s, (const T*)ref, (const T*)src, proj, depth, (T*)out, B, C, H, W, Hs, Ws,
         D, V);
  return (int)cudaGetLastError();
}

template <typename T>
int var_backward_t(const void* gout, const void* ref, const void* src, const float* proj,
                   const float* depth, void* gref, float* gsrc, int B, int C, int H, int W,
                   int Hs, int Ws, int D, int V, int dchunk, int cl, cudaStream_t s) {
  const long long n = (long long)B * ((C + kVarChunk - 1) / kVarChunk) * H * W;
  if (n == 0) return 0;
  const dim3 grid(blocks(n), max(1, (D + dchunk - 1) / dchunk));
  if (cl)
    launch(var_bwd_kernel<T, true>, grid, s, (const T*)gout, (const T*)ref, (const T*)src, proj, depth, gref, gsrc,
           B, C, H, W, Hs, Ws, D, V, dchunk);
  else
    launch(var_bwd_kernel<T, false>, grid, s, (const T*)gout, (const T*)ref, (const T*)src, proj, depth, gref,
           gsrc, B, C, H, W, Hs, Ws, D, V, dchunk);
  return (int)cudaGetLastError();
}

}  // namespace

#define COSTFORMER_DISPATCH(dtype, FN, ...)                   \
  switch (dtype) {                                            \
    case 0: return FN<float>(__VA_ARGS__);                    \
    case 1: return FN<__nv_bfloat16>(__VA_ARGS__);            \
    case 2: return FN<__half>(__VA_ARGS__);                   \
    default: return (int)cudaErrorInvalidValue;               \
  }

int corr_forward(int dtype, const void* ref, const void* src, const float* proj, const float* depth,
                 const float* weights, void* out, int B, int C, int H, int W, int Hs, int Ws, int D,
                 int V, int G, int all_groups, void* stream) {
  if (G <= 0 || C % G || C / G > kMaxChannelsPerGroup || all_groups < 0 || all_groups > 1 ||
      bad_geometry(proj, Hs, Ws))
    return (int)cudaErrorInvalidValue;
  COSTFORMER_DISPATCH(dtype, corr_forward_t, ref, src, proj, depth, weights, out, B, C, H, W, Hs,
                      Ws, D, V, G, all_groups, (cudaStream_t)stream)
}

int corr_backward(int dtype, const void* gout, const void* ref, const void* src,
                  const float* proj, const float* depth, const float* weights, void* gref,
                  float* gsrc, float* gw, int B, int C, int H, int W, int Hs, int Ws, int D,
                  int V, int G, int vsplit, int dchunk, int cl, void* stream) {
  if (G <= 0 || C % G || C / G > kMaxChannelsPerGroup || dchunk <= 0 || bad_geometry(proj, Hs, Ws))
    return (int)cudaErrorInvalidValue;
  if (cl && (C / G) % 4) return (int)cudaErrorInvalidValue;
  COSTFORMER_DISPATCH(dtype, corr_backward_t, gout, ref, src, proj, depth, weights, gref,
                      gsrc, gw, B, C, H, W, Hs, Ws, D, V, G, vsplit, dchunk, cl, (cudaStream_t)stream)
}

int var_forward(int dtype, const void* ref, const void* src, const float* proj, const float* depth,
                void* out, int B, int C, int H, int W, int Hs, int Ws, int D, int V, void* stream) {
  if (bad_geometry(proj, Hs, Ws)) return (int)cudaErrorInvalidValue;
  COSTFORMER_DISPATCH(dtype, var_forward_t, ref, src, proj, depth, out, B, C, H, W, Hs, Ws, D, V,
                      (cudaStream_t)stream)
}

int var_backward(int dtype, const void* gout, const void* ref, const void* src, const float* proj,
                 const float* depth, void* gref, float* gsrc, int B, int C, int H, int W, int Hs,
                 int Ws, int D, int V, int dchunk, int cl, void* stream) {
  if (dchunk <= 0 || (cl && C % 4) || bad_geometry(proj, Hs, Ws)) return (int)cudaErrorInvalidValue;
  COSTFORMER_DISPATCH(dtype, var_backward_t, gout, ref, src, proj, depth, gref, gsrc, B, C, H, W,
                      Hs, Ws, D, V, dchunk, cl, (cudaStream_t)stream)
}

}  // namespace costformer
