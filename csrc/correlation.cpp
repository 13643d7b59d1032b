// torch binding of the fused correlation / variance kernels (correlation_kernels.cu).
// Shape checks and allocation happen in Python (costformer/ops/correlation.py); this file
// checks devices, dtypes and contiguity, and passes raw pointers and the caller's stream
// (an integer from torch.cuda.current_stream().cuda_stream), so it needs no CUDA headers.
#include <torch/extension.h>

#include <algorithm>
#include <string>

#include "correlation.h"

namespace {

int dtype_code(const at::Tensor& t) {
  switch (t.scalar_type()) {
    case at::kFloat: return 0;
    case at::kBFloat16: return 1;
    case at::kHalf: return 2;
    default: TORCH_CHECK(false, "costformer cuda correlation: unsupported dtype ", t.scalar_type());
  }
  return -1;
}

void check(const at::Tensor& t, const char* name, const at::Tensor& like, bool feature) {
  TORCH_CHECK(t.is_cuda(), "costformer cuda correlation: ", name, " must be a CUDA tensor");
  TORCH_CHECK(t.is_contiguous(), "costformer cuda correlation: ", name, " must be contiguous");
  TORCH_CHECK(t.device() == like.device(), "costformer cuda correlation: ", name, " is on another device");
  if (feature) {
    TORCH_CHECK(t.scalar_type() == like.scalar_type(), "costformer cuda correlation: ", name,
                " dtype differs from ref_feat");
  } else {
    TORCH_CHECK(t.scalar_type() == at::kFloat, "costformer cuda correlation: ", name, " must be float32");
  }
}

// A split backward accumulates the reference-feature gradient in float32 (correlation.h).
void check_grad_ref(const at::Tensor& gref, const at::Tensor& ref, bool split) {
  if (!split) return check(gref, "grad_ref", ref, true);
  TORCH_CHECK(gref.is_cuda() && gref.is_contiguous() && gref.device() == ref.device(),
              "costformer cuda correlation: grad_ref must be a contiguous CUDA tensor on ref_feat's device");
  TORCH_CHECK(gref.scalar_type() == at::kFloat, "costformer cuda correlation: a split backward needs a float32 grad_ref");
}

// Whether the backward runs in more than one split (the kernels' grid.y, correlation_kernels.cu).
bool is_split(int64_t vsplit, int64_t dchunk, int64_t views, int64_t depth) {
  TORCH_CHECK(vsplit == 0 || vsplit == 1, "costformer cuda correlation: vsplit must be 0 or 1");
  TORCH_CHECK(dchunk >= 1, "costformer cuda correlation: dchunk must be >= 1, got ", dchunk);
  return (vsplit ? views : 1) * std::max<int64_t>(1, (depth + dchunk - 1) / dchunk) > 1;
}

// The kernels read proj in 16-byte loads and address a view's channel planes with 32-bit offsets.
void check_geometry(const at::Tensor& proj, int64_t hs, int64_t ws) {
  TORCH_CHECK(reinterpret_cast<uintptr_t>(proj.data_ptr()) % 16 == 0,
              "costformer cuda correlation: proj must be 16-byte aligned");
  TORCH_CHECK(hs * ws <= costformer::kMaxSourcePlane, "costformer cuda correlation: a source plane of ", hs, "x", ws,
              " pixels exceeds the kernels' ", costformer::kMaxSourcePlane, " (32-bit offsets)");
}

void check_rc(int rc, const char* what) {
  TORCH_CHECK(rc == 0, "costformer cuda correlation: ", what, " failed with CUDA error ", rc);
}

void* stream_ptr(int64_t stream) { return reinterpret_cast<void*>(static_cast<intptr_t>(stream)); }

void corr_forward(const at::Tensor& ref, const at::Tensor& src, const at::Tensor& proj,
                  const at::Tensor& depth, const c10::optional<at::Tensor>& weights,
                  at::Tensor& out, int64_t groups, int64_t all_groups, int64_t stream) {
  check(ref, "ref_feat", ref, true);
  check(src, "src_feats", ref, true);
  check(out, "out", ref, true);
  check(proj, "proj", ref, false);
  check(depth, "depth", ref, false);
  const float* w = nullptr;
  if (weights.has_value()) {
    check(*weights, "view_weights", ref, false);
    w = weights->data_ptr<float>();
  }
  TORCH_CHECK(all_groups == 0 || all_groups == 1, "costformer cuda correlation: all_groups must be 0 or 1");
  TORCH_CHECK(src.dim() == 5 && src.size(2) == ref.size(1),
              "costformer cuda correlation: src_feats must be [B, V, C, Hs, Ws] with ref_feat's C");
  const int64_t hs = src.size(3), ws = src.size(4);
  check_geometry(proj, hs, ws);
  check_rc(costformer::corr_forward(dtype_code(ref), ref.data_ptr(), src.data_ptr(), proj.data_ptr<float>(),
                                    depth.data_ptr<float>(), w, out.data_ptr(), ref.size(0), ref.size(1),
                                    ref.size(2), ref.size(3), hs, ws, depth.size(1),
                                    src.size(1), groups, static_cast<int>(all_groups), stream_ptr(stream)),
           "corr_forward");
}

void corr_backward(const at::Tensor& gout, const at::Tensor& ref, const at::Tensor& src,
                   const at::Tensor& proj, const at::Tensor& depth,
                   const c10::optional<at::Tensor>& weights, at::Tensor& gref, at::Tensor& gsrc,
                   const c10::optional<at::Tensor>& gw, int64_t groups, int64_t vsplit,
                   int64_t dchunk, bool channels_last_grad, int64_t stream) {
  check(gout, "grad_out", ref, true);
  check(ref, "ref_feat", ref, true);
  check(src, "src_feats", ref, true);
  check_grad_ref(gref, ref, is_split(vsplit, dchunk, src.size(1), depth.size(1)));
  check(gsrc, "grad_src", ref, false);
  TORCH_CHECK(gsrc.numel() == src.numel(), "costformer cuda correlation: grad_src must have src_feats' size");
  check(proj, "proj", ref, false);
  check(depth, "depth", ref, false);
  check_geometry(proj, src.size(3), src.size(4));
  const float* w = nullptr;
  float* gwp = nullptr;
  if (weights.has_value()) {
    TORCH_CHECK(gw.has_value(), "costformer cuda correlation: weighted backward needs grad_w");
    check(*weights, "view_weights", ref, false);
    check(*gw, "grad_w", ref, false);
    w = weights->data_ptr<float>();
    gwp = gw->data_ptr<float>();
  }
  check_rc(costformer::corr_backward(dtype_code(ref), gout.data_ptr(), ref.data_ptr(),
                                     src.data_ptr(), proj.data_ptr<float>(), depth.data_ptr<float>(), w,
                                     gref.data_ptr(), gsrc.data_ptr<float>(), gwp, ref.size(0), ref.size(1),
                                     ref.size(2), ref.size(3), src.size(3), src.size(4), depth.size(1),
                                     src.size(1), groups, vsplit, dchunk, channels_last_grad,
                                     stream_ptr(stream)),
           "corr_backward");
}

void var_forward(const at::Tensor& ref, const at::Tensor& src, const at::Tensor& proj,
                 const at::Tensor& depth, at::Tensor& out, int64_t stream) {
  check(ref, "ref_feat", ref, true);
  check(src, "src_feats", ref, true);
  check(out, "out", ref, true);
  check(proj, "proj", ref, false);
  check(depth, "depth", ref, false);
  check_geometry(proj, src.size(3), src.size(4));
  check_rc(costformer::var_forward(dtype_code(ref), ref.data_ptr(), src.data_ptr(), proj.data_ptr<float>(),
                                   depth.data_ptr<float>(), out.data_ptr(), ref.size(0), ref.size(1),
                                   ref.size(2), ref.size(3), src.size(3), src.size(4), depth.size(1),
                                   src.size(1), stream_ptr(stream)),
           "var_forward");
}

void var_backward(const at::Tensor& gout, const at::Tensor& ref, const at::Tensor& src,
                  const at::Tensor& proj, const at::Tensor& depth, at::Tensor& gref,
                  at::Tensor& gsrc, int64_t dchunk, bool channels_last_grad, int64_t stream) {
  check(gout, "grad_out", ref, true);
  check(ref, "ref_feat", ref, true);
  check(src, "src_feats", ref, true);
  check_grad_ref(gref, ref, is_split(0, dchunk, src.size(1), depth.size(1)));
  check(gsrc, "grad_src", ref, false);
  TORCH_CHECK(gsrc.numel() == src.numel(), "costformer cuda correlation: grad_src must have src_feats' size");
  check(proj, "proj", ref, false);
  check(depth, "depth", ref, false);
  check_geometry(proj, src.size(3), src.size(4));
  check_rc(costformer::var_backward(dtype_code(ref), gout.data_ptr(), ref.data_ptr(), src.data_ptr(),
                                    proj.data_ptr<float>(), depth.data_ptr<float>(), gref.data_ptr(),
                                    gsrc.data_ptr<float>(), ref.size(0), ref.size(1), ref.size(2),
                                    ref.size(3), src.size(3), src.size(4), depth.size(1), src.size(1),
                                    dchunk, channels_last_grad, stream_ptr(stream)),
           "var_backward");
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "costformer fused homography warp + group correlation / variance cost (CUDA)";
  m.attr("max_channels_per_group") = pybind11::int_(costformer::kMaxChannelsPerGroup);
  m.def("corr_forward", &corr_forward);
  m.def("corr_backward", &corr_backward);
  m.def("var_forward", &var_forward);
  m.def("var_backward", &var_backward);
}
