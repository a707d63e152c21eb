// Raw-pointer launchers of the fused SPAdaIN kernels (spadain.cu), called by the torch bindings (spadain_bindings.cpp).
// All tensors are contiguous; x, y, g, dx are (B, C, V) in `dtype`; cond (B, cc, V), wg/wb (C, cc), bg/bb (C),
// mean/rstd (B, C), part (B, C, nsets * (2 cc + 2)) and dcond (B, cc, V) are float32. Each returns the launch's
// error code. nsets = 1 is `spadain`; nsets = 2 is `spadain_dual` (two parameter sets modulating one normalisation
// of x: two outputs y, two upstream gradients g, one dx).
#pragma once

#include <cuda_runtime.h>

#include <cstdint>

namespace aniformer {

enum class DType : int { kFloat32 = 0, kFloat16 = 1, kBFloat16 = 2 };

constexpr int kMaxCondChannels = 8;
constexpr int kMaxSets = 2;

// One parameter set: the 1x1 convs of cond giving gamma (wg, bg) and beta (wb, bb).
struct SpadainSet {
  const float* wg;
  const float* bg;
  const float* wb;
  const float* bb;
};

struct SpadainArgs {
  const void* x;
  const float* cond;
  SpadainSet sets[kMaxSets];  // the first `nsets` are used
  int nsets;                  // 1 or 2
  int B, C, V, cc;
  bool relu;
  int rows;    // rows (channels) per block: 0 picks by the heuristic in spadain.cu; the benchmark sweeps it
  int device;  // the CUDA device the tensors are on (and the current one): keys the per-device launch cache
};

// y, g: `a.nsets` pointers each (one output / upstream gradient per parameter set).
cudaError_t spadain_fwd_launch(DType dtype, const SpadainArgs& a, void* const* y, float* mean, float* rstd, float eps,
                               cudaStream_t stream);
cudaError_t spadain_bwd_launch(DType dtype, const SpadainArgs& a, const void* const* g, const float* mean,
                               const float* rstd, void* dx, float* part, cudaStream_t stream);
cudaError_t spadain_dcond_launch(DType dtype, const SpadainArgs& a, const void* const* g, const float* mean,
                                 const float* rstd, float* dcond, cudaStream_t stream);

}  // namespace aniformer
