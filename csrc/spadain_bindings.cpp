// Torch bindings of the fused SPAdaIN kernels (module aniformer_kernels._C): argument checks, allocations and the
// calls into the raw-pointer launchers of spadain.cu. The Python launcher (aniformer_kernels/cuda/spadain.py) makes
// x and the upstream gradients contiguous and converts cond and the parameters to contiguous float32 before calling
// these. Each op has a single-set form (spadain_*) and a two-set form (spadain_dual_*: two parameter sets on one
// normalisation of x), sharing the checks and the launch code; errors name the op and the argument (in the dual,
// the per-set arguments end in 1 or 2: weight_gamma2, grad_y1).

#include <torch/extension.h>

#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>

#include <initializer_list>

#include "spadain.h"

namespace {

using aniformer::DType;
using aniformer::SpadainArgs;
using aniformer::SpadainSet;

constexpr const char* kSingle = "spadain (cuda)";
constexpr const char* kDual = "spadain_dual (cuda)";

DType dtype_of(const char* op, const torch::Tensor& x) {
  switch (x.scalar_type()) {
    case at::kFloat: return DType::kFloat32;
    case at::kHalf: return DType::kFloat16;
    case at::kBFloat16: return DType::kBFloat16;
    default: TORCH_CHECK(false, op, ": x must be float32, float16 or bfloat16, got ", x.scalar_type());
  }
}

// `name` then `suffix` ("" or a set's number) in the messages, joined only when a check fails.
void check_float_param(const char* op, const char* name, const char* suffix, const torch::Tensor& t,
                       const torch::Tensor& x, std::initializer_list<int64_t> shape) {
  TORCH_CHECK(t.device() == x.device(), op, ": ", name, suffix, " is on ", t.device(), " but x is on ", x.device());
  TORCH_CHECK(t.scalar_type() == at::kFloat && t.is_contiguous(), op, ": ", name, suffix,
              " must be contiguous float32 (the Python launcher converts it)");
  TORCH_CHECK(t.sizes() == c10::IntArrayRef(shape), op, ": ", name, suffix, " must have shape ",
              c10::IntArrayRef(shape), ", got ", t.sizes());
}

// One parameter set's tensors, as the ops take them.
struct SetTensors {
  const torch::Tensor& wg;
  const torch::Tensor& bg;
  const torch::Tensor& wb;
  const torch::Tensor& bb;
};

// The argument-name suffix of set i of n: none for a single set, "1", "2" for two.
const char* set_suffix(size_t i, size_t n) {
  static const char* const kSuffixes[aniformer::kMaxSets] = {"1", "2"};
  return n == 1 ? "" : kSuffixes[i];
}

SpadainArgs make_args(const char* op, const torch::Tensor& x, const torch::Tensor& cond,
                      std::initializer_list<SetTensors> sets, bool relu, int64_t rows, int64_t max_rows) {
  TORCH_INTERNAL_ASSERT(sets.size() >= 1 && sets.size() <= static_cast<size_t>(aniformer::kMaxSets));
  TORCH_CHECK(rows == 0 || (rows >= 1 && rows <= max_rows && (rows & (rows - 1)) == 0),
              op, ": rows must be 0 (automatic) or a power of two up to ", max_rows, ", got ", rows);
  TORCH_CHECK(x.is_cuda(), op, ": x must be a CUDA tensor, got ", x.device());
  TORCH_CHECK(x.dim() == 3, op, ": x must be (B, C, V), got ", x.sizes());
  TORCH_CHECK(x.numel() > 0, op, ": x is empty (", x.sizes(), "); B, C and V must be at least 1");
  TORCH_CHECK(x.is_contiguous(), op, ": x must be contiguous");
  TORCH_CHECK(x.numel() < (int64_t(1) << 31), op, ": x must have fewer than 2**31 elements");
  const int64_t B = x.size(0), C = x.size(1), V = x.size(2);
  TORCH_CHECK(B <= 65535, op, ": batch size ", B, " exceeds the grid's y limit of 65535");
  TORCH_CHECK(cond.dim() == 3 && cond.size(0) == B && cond.size(2) == V, op, ": cond must be (B, Cc, V) = (", B,
              ", Cc, ", V, "), got ", cond.sizes());
  const int64_t cc = cond.size(1);
  TORCH_CHECK(cc >= 1 && cc <= aniformer::kMaxCondChannels, op, ": cond has ", cc, " channels; 1 to ",
              aniformer::kMaxCondChannels, " are supported");
  check_float_param(op, "cond", "", cond, x, {B, cc, V});
  SpadainArgs a{};
  size_t i = 0;
  for (const SetTensors& s : sets) {
    const char* suffix = set_suffix(i, sets.size());
    check_float_param(op, "weight_gamma", suffix, s.wg, x, {C, cc});
    check_float_param(op, "bias_gamma", suffix, s.bg, x, {C});
    check_float_param(op, "weight_beta", suffix, s.wb, x, {C, cc});
    check_float_param(op, "bias_beta", suffix, s.bb, x, {C});
    a.sets[i++] = SpadainSet{s.wg.data_ptr<float>(), s.bg.data_ptr<float>(), s.wb.data_ptr<float>(),
                             s.bb.data_ptr<float>()};
  }
  (void)dtype_of(op, x);
  a.x = x.data_ptr();
  a.cond = cond.data_ptr<float>();
  a.nsets = static_cast<int>(sets.size());
  a.B = static_cast<int>(B);
  a.C = static_cast<int>(C);
  a.V = static_cast<int>(V);
  a.cc = static_cast<int>(cc);
  a.relu = relu;
  a.rows = static_cast<int>(rows);
  a.device = x.get_device();
  return a;
}

// The upstream gradients (grad_y, or grad_y1 and grad_y2), one per set, and the saved statistics.
void check_backward(const char* op, std::initializer_list<torch::Tensor> grads, const torch::Tensor& x,
                    const torch::Tensor& mean, const torch::Tensor& rstd) {
  size_t i = 0;
  for (const torch::Tensor& g : grads) {
    const char* suffix = set_suffix(i++, grads.size());
    TORCH_CHECK(g.device() == x.device() && g.sizes() == x.sizes() && g.scalar_type() == x.scalar_type(), op,
                ": grad_y", suffix, " must match x (", x.sizes(), ", ", x.scalar_type(), "), got ", g.sizes(), ", ",
                g.scalar_type());
    TORCH_CHECK(g.is_contiguous(), op, ": grad_y", suffix, " must be contiguous");
  }
  check_float_param(op, "mean", "", mean, x, {x.size(0), x.size(1)});
  check_float_param(op, "rstd", "", rstd, x, {x.size(0), x.size(1)});
}

// (y per set..., mean, rstd).
std::vector<torch::Tensor> fwd_impl(const char* op, const torch::Tensor& x, const torch::Tensor& cond,
                                    std::initializer_list<SetTensors> sets, double eps, bool relu, int64_t rows) {
  const SpadainArgs a = make_args(op, x, cond, sets, relu, rows, 4);
  const c10::cuda::CUDAGuard guard(x.device());
  std::vector<torch::Tensor> out;
  void* y[aniformer::kMaxSets] = {};
  for (int s = 0; s < a.nsets; ++s) {
    out.push_back(torch::empty_like(x));
    y[s] = out.back().data_ptr();
  }
  auto mean = torch::empty({x.size(0), x.size(1)}, x.options().dtype(torch::kFloat));
  auto rstd = torch::empty_like(mean);
  C10_CUDA_CHECK(aniformer::spadain_fwd_launch(dtype_of(op, x), a, y, mean.data_ptr<float>(), rstd.data_ptr<float>(),
                                               static_cast<float>(eps), c10::cuda::getCurrentCUDAStream()));
  out.push_back(mean);
  out.push_back(rstd);
  return out;
}

// (dx, partials (B, C, nsets (2 Cc + 2))).
std::vector<torch::Tensor> bwd_impl(const char* op, std::initializer_list<torch::Tensor> grads,
                                    const torch::Tensor& x, const torch::Tensor& cond,
                                    std::initializer_list<SetTensors> sets, const torch::Tensor& mean,
                                    const torch::Tensor& rstd, bool relu, int64_t rows) {
  const SpadainArgs a = make_args(op, x, cond, sets, relu, rows, 2);
  check_backward(op, grads, x, mean, rstd);
  const c10::cuda::CUDAGuard guard(x.device());
  const void* g[aniformer::kMaxSets] = {};
  int s = 0;
  for (const torch::Tensor& t : grads) g[s++] = t.data_ptr();
  auto dx = torch::empty_like(x);
  auto part = torch::empty({x.size(0), x.size(1), a.nsets * (2 * cond.size(1) + 2)}, x.options().dtype(torch::kFloat));
  C10_CUDA_CHECK(aniformer::spadain_bwd_launch(dtype_of(op, x), a, g, mean.data_ptr<float>(), rstd.data_ptr<float>(),
                                               dx.data_ptr(), part.data_ptr<float>(),
                                               c10::cuda::getCurrentCUDAStream()));
  return {dx, part};
}

torch::Tensor dcond_impl(const char* op, std::initializer_list<torch::Tensor> grads, const torch::Tensor& x,
                         const torch::Tensor& cond, std::initializer_list<SetTensors> sets,
                         const torch::Tensor& mean, const torch::Tensor& rstd, bool relu) {
  const SpadainArgs a = make_args(op, x, cond, sets, relu, 0, 1);
  check_backward(op, grads, x, mean, rstd);
  const c10::cuda::CUDAGuard guard(x.device());
  const void* g[aniformer::kMaxSets] = {};
  int s = 0;
  for (const torch::Tensor& t : grads) g[s++] = t.data_ptr();
  auto dcond = torch::empty(cond.sizes(), x.options().dtype(torch::kFloat));
  C10_CUDA_CHECK(aniformer::spadain_dcond_launch(dtype_of(op, x), a, g, mean.data_ptr<float>(),
                                                 rstd.data_ptr<float>(), dcond.data_ptr<float>(),
                                                 c10::cuda::getCurrentCUDAStream()));
  return dcond;
}

}  // namespace

// Returns (y in x's dtype, mean (B, C) float32, rstd (B, C) float32). rows: channels per block, 1, 2 or 4, or 0 for
// the heuristic (the launcher passes 0; bench/spadain_gpu.py sweeps the others).
std::vector<torch::Tensor> spadain_fwd(const torch::Tensor& x, const torch::Tensor& cond, const torch::Tensor& wg,
                                       const torch::Tensor& bg, const torch::Tensor& wb, const torch::Tensor& bb,
                                       double eps, bool relu, int64_t rows) {
  return fwd_impl(kSingle, x, cond, {{wg, bg, wb, bb}}, eps, relu, rows);
}

// Returns (y1, y2 in x's dtype, mean, rstd (B, C) float32): both sets from one normalisation of x. rows as above.
std::vector<torch::Tensor> spadain_dual_fwd(const torch::Tensor& x, const torch::Tensor& cond,
                                            const torch::Tensor& wg1, const torch::Tensor& bg1,
                                            const torch::Tensor& wb1, const torch::Tensor& bb1,
                                            const torch::Tensor& wg2, const torch::Tensor& bg2,
                                            const torch::Tensor& wb2, const torch::Tensor& bb2, double eps, bool relu,
                                            int64_t rows) {
  return fwd_impl(kDual, x, cond, {{wg1, bg1, wb1, bb1}, {wg2, bg2, wb2, bb2}}, eps, relu, rows);
}

// Returns (dx in x's dtype, partials (B, C, 2 Cc + 2) float32: dwg | dwb | dbg | dbb per (b, c)). rows: 1, 2 or 0.
std::vector<torch::Tensor> spadain_bwd(const torch::Tensor& g, const torch::Tensor& x, const torch::Tensor& cond,
                                       const torch::Tensor& wg, const torch::Tensor& bg, const torch::Tensor& wb,
                                       const torch::Tensor& bb, const torch::Tensor& mean, const torch::Tensor& rstd,
                                       bool relu, int64_t rows) {
  return bwd_impl(kSingle, {g}, x, cond, {{wg, bg, wb, bb}}, mean, rstd, relu, rows);
}

// Returns (dx in x's dtype, partials (B, C, 2 (2 Cc + 2)) float32: set 1's dwg | dwb | dbg | dbb, then set 2's, per
// (b, c)). dx is the one gradient of x through both outputs. rows: 1, 2 or 0.
std::vector<torch::Tensor> spadain_dual_bwd(const torch::Tensor& g1, const torch::Tensor& g2, const torch::Tensor& x,
                                            const torch::Tensor& cond, const torch::Tensor& wg1,
                                            const torch::Tensor& bg1, const torch::Tensor& wb1,
                                            const torch::Tensor& bb1, const torch::Tensor& wg2,
                                            const torch::Tensor& bg2, const torch::Tensor& wb2,
                                            const torch::Tensor& bb2, const torch::Tensor& mean,
                                            const torch::Tensor& rstd, bool relu, int64_t rows) {
  return bwd_impl(kDual, {g1, g2}, x, cond, {{wg1, bg1, wb1, bb1}, {wg2, bg2, wb2, bb2}}, mean, rstd, relu, rows);
}

// Returns dcond (B, Cc, V) float32.
torch::Tensor spadain_dcond(const torch::Tensor& g, const torch::Tensor& x, const torch::Tensor& cond,
                            const torch::Tensor& wg, const torch::Tensor& bg, const torch::Tensor& wb,
                            const torch::Tensor& bb, const torch::Tensor& mean, const torch::Tensor& rstd,
                            bool relu) {
  return dcond_impl(kSingle, {g}, x, cond, {{wg, bg, wb, bb}}, mean, rstd, relu);
}

// Returns dcond (B, Cc, V) float32: the two sets' terms summed.
torch::Tensor spadain_dual_dcond(const torch::Tensor& g1, const torch::Tensor& g2, const torch::Tensor& x,
                                 const torch::Tensor& cond, const torch::Tensor& wg1, const torch::Tensor& bg1,
                                 const torch::Tensor& wb1, const torch::Tensor& bb1, const torch::Tensor& wg2,
                                 const torch::Tensor& bg2, const torch::Tensor& wb2, const torch::Tensor& bb2,
                                 const torch::Tensor& mean, const torch::Tensor& rstd, bool relu) {
  return dcond_impl(kDual, {g1, g2}, x, cond, {{wg1, bg1, wb1, bb1}, {wg2, bg2, wb2, bb2}}, mean, rstd, relu);
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "aniformer_kernels CUDA extension: fused SPAdaIN (+ReLU) forward and backward, one or two parameter sets";
  m.def("spadain_fwd", &spadain_fwd, "SPAdaIN forward -> (y, mean, rstd)");
  m.def("spadain_bwd", &spadain_bwd, "SPAdaIN backward -> (dx, parameter-gradient partials (B, C, 2Cc+2))");
  m.def("spadain_dcond", &spadain_dcond, "SPAdaIN d cond -> (B, Cc, V) float32");
  m.def("spadain_dual_fwd", &spadain_dual_fwd, "two SPAdaINs of one x -> (y1, y2, mean, rstd)");
  m.def("spadain_dual_bwd", &spadain_dual_bwd,
        "dual SPAdaIN backward -> (dx, parameter-gradient partials (B, C, 2 (2Cc+2)): set 1's, then set 2's)");
  m.def("spadain_dual_dcond", &spadain_dual_dcond, "dual SPAdaIN d cond -> (B, Cc, V) float32, both sets summed");
}
