// Torch bindings of the fused SPAdaIN kernels (module aniformer_kernels._C): argument checks, allocations and the
// calls into the raw-pointer launchers of spadain.cu. The Python launcher (aniformer_kernels/cuda/spadain.py) makes
// x and grad_y contiguous and converts cond and the parameters to contiguous float32 before calling these.

#include <torch/extension.h>

#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>

#include "spadain.h"

namespace {

using aniformer::DType;
using aniformer::SpadainArgs;

DType dtype_of(const torch::Tensor& x) {
  switch (x.scalar_type()) {
    case at::kFloat: return DType::kFloat32;
    case at::kHalf: return DType::kFloat16;
    case at::kBFloat16: return DType::kBFloat16;
    default: TORCH_CHECK(false, "spadain (cuda): x must be float32, float16 or bfloat16, got ", x.scalar_type());
  }
}

void check_float_param(const char* name, const torch::Tensor& t, const torch::Tensor& x,
                       std::initializer_list<int64_t> shape) {
  TORCH_CHECK(t.device() == x.device(), "spadain (cuda): ", name, " is on ", t.device(), " but x is on ", x.device());
  TORCH_CHECK(t.scalar_type() == at::kFloat && t.is_contiguous(), "spadain (cuda): ", name,
              " must be contiguous float32 (the Python launcher converts it)");
  TORCH_CHECK(t.sizes() == c10::IntArrayRef(shape), "spadain (cuda): ", name, " must have shape ",
              c10::IntArrayRef(shape), ", got ", t.sizes());
}

SpadainArgs make_args(const torch::Tensor& x, const torch::Tensor& cond, const torch::Tensor& wg,
                      const torch::Tensor& bg, const torch::Tensor& wb, const torch::Tensor& bb, bool relu,
                      int64_t rows, int64_t max_rows) {
  TORCH_CHECK(rows == 0 || (rows >= 1 && rows <= max_rows && (rows & (rows - 1)) == 0),
              "spadain (cuda): rows must be 0 (automatic) or a power of two up to ", max_rows, ", got ", rows);
  TORCH_CHECK(x.is_cuda(), "spadain (cuda): x must be a CUDA tensor, got ", x.device());
  TORCH_CHECK(x.dim() == 3, "spadain (cuda): x must be (B, C, V), got ", x.sizes());
  TORCH_CHECK(x.numel() > 0, "spadain (cuda): x is empty (", x.sizes(), "); B, C and V must be at least 1");
  TORCH_CHECK(x.is_contiguous(), "spadain (cuda): x must be contiguous");
  TORCH_CHECK(x.numel() < (int64_t(1) << 31), "spadain (cuda): x must have fewer than 2**31 elements");
  const int64_t B = x.size(0), C = x.size(1), V = x.size(2);
  TORCH_CHECK(B <= 65535, "spadain (cuda): batch size ", B, " exceeds the grid's y limit of 65535");
  TORCH_CHECK(cond.dim() == 3 && cond.size(0) == B && cond.size(2) == V, "spadain (cuda): cond must be (B, Cc, V) = (",
              B, ", Cc, ", V, "), got ", cond.sizes());
  const int64_t cc = cond.size(1);
  TORCH_CHECK(cc >= 1 && cc <= aniformer::kMaxCondChannels, "spadain (cuda): cond has ", cc,
              " channels; 1 to ", aniformer::kMaxCondChannels, " are supported");
  check_float_param("cond", cond, x, {B, cc, V});
  check_float_param("weight_gamma", wg, x, {C, cc});
  check_float_param("bias_gamma", bg, x, {C});
  check_float_param("weight_beta", wb, x, {C, cc});
  check_float_param("bias_beta", bb, x, {C});
  (void)dtype_of(x);
  return SpadainArgs{x.data_ptr(), cond.data_ptr<float>(), wg.data_ptr<float>(), bg.data_ptr<float>(),
                     wb.data_ptr<float>(), bb.data_ptr<float>(), static_cast<int>(B), static_cast<int>(C),
                     static_cast<int>(V), static_cast<int>(cc), relu, static_cast<int>(rows), x.get_device()};
}

void check_backward(const torch::Tensor& g, const torch::Tensor& x, const torch::Tensor& mean,
                    const torch::Tensor& rstd) {
  TORCH_CHECK(g.device() == x.device() && g.sizes() == x.sizes() && g.scalar_type() == x.scalar_type(),
              "spadain (cuda): grad_y must match x (", x.sizes(), ", ", x.scalar_type(), "), got ", g.sizes(), ", ",
              g.scalar_type());
  TORCH_CHECK(g.is_contiguous(), "spadain (cuda): grad_y must be contiguous");
  check_float_param("mean", mean, x, {x.size(0), x.size(1)});
  check_float_param("rstd", rstd, x, {x.size(0), x.size(1)});
}

}  // namespace

// Returns (y in x's dtype, mean (B, C) float32, rstd (B, C) float32). rows: channels per block, 1, 2 or 4, or 0 for
// the heuristic (the launcher passes 0; bench/spadain_gpu.py sweeps the others).
std::vector<torch::Tensor> spadain_fwd(const torch::Tensor& x, const torch::Tensor& cond, const torch::Tensor& wg,
                                       const torch::Tensor& bg, const torch::Tensor& wb, const torch::Tensor& bb,
                                       double eps, bool relu, int64_t rows) {
  const SpadainArgs a = make_args(x, cond, wg, bg, wb, bb, relu, rows, 4);
  const c10::cuda::CUDAGuard guard(x.device());
  auto y = torch::empty_like(x);
  auto mean = torch::empty({x.size(0), x.size(1)}, x.options().dtype(torch::kFloat));
  auto rstd = torch::empty_like(mean);
  C10_CUDA_CHECK(aniformer::spadain_fwd_launch(dtype_of(x), a, y.data_ptr(), mean.data_ptr<float>(),
                                               rstd.data_ptr<float>(), static_cast<float>(eps),
                                               c10::cuda::getCurrentCUDAStream()));
  return {y, mean, rstd};
}

// Returns (dx in x's dtype, partials (B, C, 2 Cc + 2) float32: dwg | dwb | dbg | dbb per (b, c)). rows: 1, 2 or 0.
std::vector<torch::Tensor> spadain_bwd(const torch::Tensor& g, const torch::Tensor& x, const torch::Tensor& cond,
                                       const torch::Tensor& wg, const torch::Tensor& bg, const torch::Tensor& wb,
                                       const torch::Tensor& bb, const torch::Tensor& mean, const torch::Tensor& rstd,
                                       bool relu, int64_t rows) {
  const SpadainArgs a = make_args(x, cond, wg, bg, wb, bb, relu, rows, 2);
  check_backward(g, x, mean, rstd);
  const c10::cuda::CUDAGuard guard(x.device());
  auto dx = torch::empty_like(x);
  auto part = torch::empty({x.size(0), x.size(1), 2 * cond.size(1) + 2}, x.options().dtype(torch::kFloat));
  C10_CUDA_CHECK(aniformer::spadain_bwd_launch(dtype_of(x), a, g.data_ptr(), mean.data_ptr<float>(),
                                               rstd.data_ptr<float>(), dx.data_ptr(), part.data_ptr<float>(),
                                               c10::cuda::getCurrentCUDAStream()));
  return {dx, part};
}

// Returns dcond (B, Cc, V) float32.
torch::Tensor spadain_dcond(const torch::Tensor& g, const torch::Tensor& x, const torch::Tensor& cond,
                            const torch::Tensor& wg, const torch::Tensor& bg, const torch::Tensor& wb,
                            const torch::Tensor& bb, const torch::Tensor& mean, const torch::Tensor& rstd,
                            bool relu) {
  const SpadainArgs a = make_args(x, cond, wg, bg, wb, bb, relu, 0, 1);
  check_backward(g, x, mean, rstd);
  const c10::cuda::CUDAGuard guard(x.device());
  auto dcond = torch::empty(cond.sizes(), x.options().dtype(torch::kFloat));
  C10_CUDA_CHECK(aniformer::spadain_dcond_launch(dtype_of(x), a, g.data_ptr(), mean.data_ptr<float>(),
                                                 rstd.data_ptr<float>(), dcond.data_ptr<float>(),
                                                 c10::cuda::getCurrentCUDAStream()));
  return dcond;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "aniformer_kernels CUDA extension: fused SPAdaIN (+ReLU) forward and backward";
  m.def("spadain_fwd", &spadain_fwd, "SPAdaIN forward -> (y, mean, rstd)");
  m.def("spadain_bwd", &spadain_bwd, "SPAdaIN backward -> (dx, parameter-gradient partials (B, C, 2Cc+2))");
  m.def("spadain_dcond", &spadain_dcond, "SPAdaIN d cond -> (B, Cc, V) float32");
}
