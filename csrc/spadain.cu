// Fused SPAdaIN (+ReLU) forward and backward: the CUDA C++ backend of aniformer_kernels (module `_C`).
//
// Math (reference/spadain.py is the oracle), per batch b, channel c, vertex v:
//   mean, var = mean_v x, mean_v (x - mean)^2 (biased);  rstd = rsqrt(var + eps);  xhat = (x - mean) * rstd
//   gamma = bg[c] + sum_k wg[c,k] cond[b,k,v];  beta = bb[c] + sum_k wb[c,k] cond[b,k,v]
//   y = xhat * gamma + beta, then max(y, 0) if relu
// Backward, g = dL/dy masked by the recomputed y > 0 when relu, dxhat = g * gamma:
//   dx = rstd * (dxhat - mean_v dxhat - xhat * mean_v(dxhat * xhat))
//   dwg = sum_{b,v} g xhat cond^T, dbg = sum g xhat, dwb = sum g cond^T, dbb = sum g
//   dcond[b,k,v] = sum_c wg[c,k] g xhat + wb[c,k] g
//
// Grid and memory: one block of kThreads threads owns R consecutive channels of one batch item, i.e. R whole rows
// of V vertices (grid (cdiv(C, R), B)). The R rows share each vertex's condition values, which are loaded once
// per vertex and turned into gamma/beta with Cc FMAs (never stored). When the rows fit in shared memory
// (R * V * sizeof(T) bytes for the forward, twice that for the backward, which caches x and g) they are read from
// global memory exactly once: the forward moves x in and y out, the backward x and g in and dx out. Rows too long
// for shared memory are re-read from global memory (L2) in the later passes.
//
// Numerics: float32 throughout. Statistics are two-pass: pass 1 sums (x - x[0]) (the shift keeps the sum exact to
// float32 rounding for large means such as 1e3 with std 1e-2), pass 2 sums (x - mean)^2 exactly. The parameter
// gradients are written as per-(b, c) partials (B, C, 2 Cc + 2) by plain stores and summed over B by the
// launcher: no atomics, deterministic. d cond is a separate kernel (a reduction over C per vertex), run only when
// cond needs a gradient. V = 1 (any constant row) gives var = 0, xhat = 0, y = beta, dx = 0.

// This file holds the kernels and their raw-pointer launchers only (CUDA headers, no torch): the torch bindings,
// argument checks and allocations are in spadain_bindings.cpp, which a host compiler builds in parallel with this file.

#include "spadain.h"

#include <cuda_bf16.h>
#include <cuda_fp16.h>

#include <atomic>

namespace aniformer {
namespace {

constexpr int kThreads = 512;
constexpr int kWarps = kThreads / 32;
constexpr int kMaxCc = kMaxCondChannels;  // handled by the generic (CC = 0) instantiation

template <typename T> __device__ __forceinline__ float to_float(T v) { return static_cast<float>(v); }
template <> __device__ __forceinline__ float to_float<__half>(__half v) { return __half2float(v); }
template <> __device__ __forceinline__ float to_float<__nv_bfloat16>(__nv_bfloat16 v) { return __bfloat162float(v); }
template <typename T> __device__ __forceinline__ T from_float(float v) { return static_cast<T>(v); }
template <> __device__ __forceinline__ __half from_float<__half>(float v) { return __float2half_rn(v); }
template <> __device__ __forceinline__ __nv_bfloat16 from_float<__nv_bfloat16>(float v) { return __float2bfloat16_rn(v); }

// Sums each of the N values over the block; every thread gets the totals. scratch holds kWarps * N floats.
template <int N>
__device__ __forceinline__ void block_allreduce(float (&v)[N], float* scratch) {
  const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5;
#pragma unroll
  for (int i = 0; i < N; ++i) {
#pragma unroll
    for (int off = 16; off > 0; off >>= 1) v[i] += __shfl_xor_sync(0xffffffffu, v[i], off);
  }
  if (lane == 0) {
#pragma unroll
    for (int i = 0; i < N; ++i) scratch[warp * N + i] = v[i];
  }
  __syncthreads();
#pragma unroll
  for (int i = 0; i < N; ++i) {
    float a = 0.f;
#pragma unroll
    for (int w = 0; w < kWarps; ++w) a += scratch[w * N + i];
    v[i] = a;
  }
  __syncthreads();  // scratch is reused by the next reduction
}

// Per-block copy of the R rows' modulation parameters: wg, wb (R x KC) and bg, bb (R).
template <int R, int KC>
struct RowParams {
  float wg[R][KC], wb[R][KC], bg[R], bb[R];

  // gamma and beta of row r at one vertex, from its condition values: 2 * KC FMAs, never stored.
  __device__ __forceinline__ void modulation(int r, const float (&cv)[KC], float& gamma, float& beta) const {
    gamma = bg[r];
    beta = bb[r];
#pragma unroll
    for (int k = 0; k < KC; ++k) {
      gamma = fmaf(wg[r][k], cv[k], gamma);
      beta = fmaf(wb[r][k], cv[k], beta);
    }
  }
};

// The upstream gradient after a fused ReLU: zero where the recomputed output xhat * gamma + beta was not positive.
__device__ __forceinline__ float relu_grad(float g, float xhat, float gamma, float beta, bool relu) {
  if (relu && !(fmaf(xhat, gamma, beta) > 0.f)) g = 0.f;
  return g;
}

template <int R, int KC>
__device__ __forceinline__ void load_params(RowParams<R, KC>& p, const float* wg, const float* bg, const float* wb,
                                            const float* bb, int c0, int nrows, int cc) {
  for (int i = threadIdx.x; i < R * KC; i += blockDim.x) {
    const int r = i / KC, k = i % KC;
    const bool ok = r < nrows && k < cc;
    p.wg[r][k] = ok ? wg[(c0 + r) * cc + k] : 0.f;
    p.wb[r][k] = ok ? wb[(c0 + r) * cc + k] : 0.f;
  }
  for (int r = threadIdx.x; r < R; r += blockDim.x) {
    p.bg[r] = r < nrows ? bg[c0 + r] : 0.f;
    p.bb[r] = r < nrows ? bb[c0 + r] : 0.f;
  }
}

template <int KC>
__device__ __forceinline__ void load_cond(float (&cv)[KC], const float* cond_b, int64_t V, int v, int cc) {
#pragma unroll
  for (int k = 0; k < KC; ++k) cv[k] = k < cc ? __ldg(cond_b + k * V + v) : 0.f;
}

// CC > 0: that many condition channels, unrolled; CC = 0: any cc <= kMaxCc, given at run time.
template <typename T, int R, int CC>
__global__ void __launch_bounds__(kThreads)
spadain_fwd_kernel(const T* __restrict__ x, const float* __restrict__ cond, const float* __restrict__ wg,
                   const float* __restrict__ bg, const float* __restrict__ wb, const float* __restrict__ bb,
                   T* __restrict__ y, float* __restrict__ mean_out, float* __restrict__ rstd_out, int C, int V,
                   int cc_rt, float eps, bool relu, bool cached) {
  constexpr int KC = CC > 0 ? CC : kMaxCc;
  const int cc = CC > 0 ? CC : cc_rt;
  extern __shared__ __align__(16) unsigned char smem_raw[];
  T* cache = reinterpret_cast<T*>(smem_raw);  // R * V values when `cached`
  __shared__ float scratch[kWarps * R];
  __shared__ RowParams<R, KC> p;

  const int b = blockIdx.y, c0 = blockIdx.x * R;
  const int nrows = min(R, C - c0);
  const T* xb = x + (static_cast<int64_t>(b) * C + c0) * V;
  T* yb = y + (static_cast<int64_t>(b) * C + c0) * V;
  const float* cond_b = cond + static_cast<int64_t>(b) * cc * V;
  load_params<R, KC>(p, wg, bg, wb, bb, c0, nrows, cc);

  // Pass 1: shifted sums (shift = the row's first value), caching the rows.
  float shift[R], s[R];
#pragma unroll
  for (int r = 0; r < R; ++r) {
    shift[r] = r < nrows ? to_float(xb[static_cast<int64_t>(r) * V]) : 0.f;
    s[r] = 0.f;
  }
#pragma unroll
  for (int r = 0; r < R; ++r) {
    if (r < nrows) {
      const T* row = xb + static_cast<int64_t>(r) * V;
#pragma unroll 4
      for (int v = threadIdx.x; v < V; v += kThreads) {
        const T xv = row[v];
        if (cached) cache[r * V + v] = xv;
        s[r] += to_float(xv) - shift[r];
      }
    }
  }
  block_allreduce<R>(s, scratch);
  float mean[R], q[R];
#pragma unroll
  for (int r = 0; r < R; ++r) {
    mean[r] = shift[r] + s[r] / V;
    q[r] = 0.f;
  }
  // Pass 2: exact sum of squared deviations.
#pragma unroll
  for (int r = 0; r < R; ++r) {
    if (r < nrows) {
      const T* row = cached ? cache + r * V : xb + static_cast<int64_t>(r) * V;
#pragma unroll 4
      for (int v = threadIdx.x; v < V; v += kThreads) {
        const float d = to_float(row[v]) - mean[r];
        q[r] += d * d;
      }
    }
  }
  block_allreduce<R>(q, scratch);
  float rstd[R];
#pragma unroll
  for (int r = 0; r < R; ++r) rstd[r] = rsqrtf(q[r] / V + eps);
  if (threadIdx.x < nrows) {
    // Indexing with a run-time r would move the arrays to local memory; select instead.
#pragma unroll
    for (int r = 0; r < R; ++r) {
      if (r == threadIdx.x) {
        mean_out[static_cast<int64_t>(b) * C + c0 + r] = mean[r];
        rstd_out[static_cast<int64_t>(b) * C + c0 + r] = rstd[r];
      }
    }
  }
  // Pass 3: normalise, modulate, activate; one load of the condition values per vertex serves the R rows.
#pragma unroll 2
  for (int v = threadIdx.x; v < V; v += kThreads) {
    float cv[KC];
    load_cond<KC>(cv, cond_b, V, v, cc);
#pragma unroll
    for (int r = 0; r < R; ++r) {
      if (r < nrows) {
        float gamma, beta;
        p.modulation(r, cv, gamma, beta);
        const float xv = to_float(cached ? cache[r * V + v] : xb[static_cast<int64_t>(r) * V + v]);
        float out = fmaf((xv - mean[r]) * rstd[r], gamma, beta);
        if (relu) out = fmaxf(out, 0.f);
        yb[static_cast<int64_t>(r) * V + v] = from_float<T>(out);
      }
    }
  }
}

// Partials per (b, c): [0, cc) dwg, [cc, 2cc) dwb, 2cc dbg, 2cc + 1 dbb, in a (B, C, 2 cc + 2) float32 tensor.
template <typename T, int R, int CC>
__global__ void __launch_bounds__(kThreads)
spadain_bwd_kernel(const T* __restrict__ g, const T* __restrict__ x, const float* __restrict__ cond,
                   const float* __restrict__ wg, const float* __restrict__ bg, const float* __restrict__ wb,
                   const float* __restrict__ bb, const float* __restrict__ mean_in, const float* __restrict__ rstd_in,
                   T* __restrict__ dx, float* __restrict__ part, int C, int V, int cc_rt, bool relu, bool cached) {
  constexpr int KC = CC > 0 ? CC : kMaxCc;
  constexpr int NS = 4 + 2 * KC;  // per row: sum dxhat, sum dxhat*xhat, sum g*xhat, sum g, then the cond products
  const int cc = CC > 0 ? CC : cc_rt;
  extern __shared__ __align__(16) unsigned char smem_raw[];
  T* xcache = reinterpret_cast<T*>(smem_raw);  // R * V
  T* gcache = xcache + R * V;                   // R * V
  __shared__ float scratch[kWarps * R * NS];
  __shared__ RowParams<R, KC> p;

  const int b = blockIdx.y, c0 = blockIdx.x * R;
  const int nrows = min(R, C - c0);
  const int64_t off = (static_cast<int64_t>(b) * C + c0) * V;
  const T* xb = x + off;
  const T* gb = g + off;
  T* dxb = dx + off;
  const float* cond_b = cond + static_cast<int64_t>(b) * cc * V;
  load_params<R, KC>(p, wg, bg, wb, bb, c0, nrows, cc);
  float mean[R], rstd[R];
#pragma unroll
  for (int r = 0; r < R; ++r) {
    mean[r] = r < nrows ? mean_in[static_cast<int64_t>(b) * C + c0 + r] : 0.f;
    rstd[r] = r < nrows ? rstd_in[static_cast<int64_t>(b) * C + c0 + r] : 0.f;
  }
  __syncthreads();  // p

  float acc[R * NS];
#pragma unroll
  for (int i = 0; i < R * NS; ++i) acc[i] = 0.f;
  // Pass 1: the row sums and the parameter-gradient partials, caching x and g.
#pragma unroll 2
  for (int v = threadIdx.x; v < V; v += kThreads) {
    float cv[KC];
    load_cond<KC>(cv, cond_b, V, v, cc);
#pragma unroll
    for (int r = 0; r < R; ++r) {
      if (r < nrows) {
        const T xr = xb[static_cast<int64_t>(r) * V + v];
        const T gr = gb[static_cast<int64_t>(r) * V + v];
        if (cached) {
          xcache[r * V + v] = xr;
          gcache[r * V + v] = gr;
        }
        float gamma, beta;
        p.modulation(r, cv, gamma, beta);
        const float xhat = (to_float(xr) - mean[r]) * rstd[r];
        const float gv = relu_grad(to_float(gr), xhat, gamma, beta, relu);
        const float dxhat = gv * gamma, gx = gv * xhat;
        float* a = acc + r * NS;
        a[0] += dxhat;
        a[1] += dxhat * xhat;
        a[2] += gx;
        a[3] += gv;
#pragma unroll
        for (int k = 0; k < KC; ++k) {
          a[4 + k] = fmaf(gx, cv[k], a[4 + k]);
          a[4 + KC + k] = fmaf(gv, cv[k], a[4 + KC + k]);
        }
      }
    }
  }
  block_allreduce<R * NS>(acc, scratch);
  if (threadIdx.x == 0) {
    // Compile-time indices only (guarded), so that acc stays in registers.
#pragma unroll
    for (int r = 0; r < R; ++r) {
      if (r < nrows) {
        float* pr = part + (static_cast<int64_t>(b) * C + c0 + r) * (2 * cc + 2);
        const float* a = acc + r * NS;
#pragma unroll
        for (int k = 0; k < KC; ++k) {
          if (k < cc) {
            pr[k] = a[4 + k];
            pr[cc + k] = a[4 + KC + k];
          }
        }
        pr[2 * cc] = a[2];
        pr[2 * cc + 1] = a[3];
      }
    }
  }
  float m1[R], m2[R];
#pragma unroll
  for (int r = 0; r < R; ++r) {
    m1[r] = acc[r * NS] / V;
    m2[r] = acc[r * NS + 1] / V;
  }
  // Pass 2: dx.
#pragma unroll 2
  for (int v = threadIdx.x; v < V; v += kThreads) {
    float cv[KC];
    load_cond<KC>(cv, cond_b, V, v, cc);
#pragma unroll
    for (int r = 0; r < R; ++r) {
      if (r < nrows) {
        const int64_t i = static_cast<int64_t>(r) * V + v;
        const T xr = cached ? xcache[r * V + v] : xb[i];
        const T gr = cached ? gcache[r * V + v] : gb[i];
        float gamma, beta;
        p.modulation(r, cv, gamma, beta);
        const float xhat = (to_float(xr) - mean[r]) * rstd[r];
        const float gv = relu_grad(to_float(gr), xhat, gamma, beta, relu);
        dxb[i] = from_float<T>(rstd[r] * (gv * gamma - m1[r] - xhat * m2[r]));
      }
    }
  }
}

// dcond: one thread per vertex, walking all C channels (coalesced along v). Grid (cdiv(V, kDcondThreads), B).
constexpr int kDcondThreads = 256;

template <typename T, int CC>
__global__ void __launch_bounds__(kDcondThreads)
spadain_dcond_kernel(const T* __restrict__ g, const T* __restrict__ x, const float* __restrict__ cond,
                     const float* __restrict__ wg, const float* __restrict__ bg, const float* __restrict__ wb,
                     const float* __restrict__ bb, const float* __restrict__ mean_in,
                     const float* __restrict__ rstd_in, float* __restrict__ dcond, int C, int V, int cc_rt,
                     bool relu) {
  constexpr int KC = CC > 0 ? CC : kMaxCc;
  const int cc = CC > 0 ? CC : cc_rt;
  const int b = blockIdx.y;
  const int v = blockIdx.x * kDcondThreads + threadIdx.x;
  if (v >= V) return;
  const float* cond_b = cond + static_cast<int64_t>(b) * cc * V;
  float cv[KC], acc[KC];
  load_cond<KC>(cv, cond_b, V, v, cc);
#pragma unroll
  for (int k = 0; k < KC; ++k) acc[k] = 0.f;
  const int64_t base = static_cast<int64_t>(b) * C * V + v;
  const float* mb = mean_in + static_cast<int64_t>(b) * C;
  const float* rb = rstd_in + static_cast<int64_t>(b) * C;
#pragma unroll 4
  for (int c = 0; c < C; ++c) {
    float gamma = __ldg(bg + c), beta = __ldg(bb + c);
    float wgc[KC], wbc[KC];
#pragma unroll
    for (int k = 0; k < KC; ++k) {
      wgc[k] = k < cc ? __ldg(wg + c * cc + k) : 0.f;
      wbc[k] = k < cc ? __ldg(wb + c * cc + k) : 0.f;
      gamma = fmaf(wgc[k], cv[k], gamma);
      beta = fmaf(wbc[k], cv[k], beta);
    }
    const float xhat = (to_float(x[base + static_cast<int64_t>(c) * V]) - __ldg(mb + c)) * __ldg(rb + c);
    const float gv = relu_grad(to_float(g[base + static_cast<int64_t>(c) * V]), xhat, gamma, beta, relu);
    const float gx = gv * xhat;
#pragma unroll
    for (int k = 0; k < KC; ++k) acc[k] = fmaf(wgc[k], gx, fmaf(wbc[k], gv, acc[k]));
  }
#pragma unroll
  for (int k = 0; k < KC; ++k) {
    if (k < cc) dcond[(static_cast<int64_t>(b) * cc + k) * V + v] = acc[k];
  }
}

// ---------------------------------------------------------------------------------------------------------------
// Launchers.

constexpr int kMaxDevices = 64;  // devices past this are served uncached (the queries below on every launch)

// Per kernel instantiation (a function-local static of each launcher): the largest dynamic shared memory it may
// launch with, per device, or -1 until first asked.
struct RowCacheLimit {
  std::atomic<int> max_bytes[kMaxDevices];
  RowCacheLimit() {
    for (auto& m : max_bytes) m.store(-1, std::memory_order_relaxed);
  }
};

// The largest row cache (dynamic shared memory) `kernel` can launch with on `device`, the current device: the
// device's opt-in limit per block less the kernel's static shared memory (reduction scratch, parameters). The
// kernel is opted in to all of it on first use, so later launches make no attribute queries (each is a driver call,
// and the launch path runs on every eager op call, whose fixed host cost was measured at ~0.15 ms). Opting in to
// more than a launch uses costs nothing: occupancy follows the bytes each launch asks for. Threads racing on the
// first use do the same idempotent work and store the same value.
template <typename Kernel>
cudaError_t max_row_cache_bytes(Kernel kernel, RowCacheLimit& cache, int device, size_t& out) {
  const bool cacheable = device >= 0 && device < kMaxDevices;
  if (cacheable) {
    const int known = cache.max_bytes[device].load(std::memory_order_acquire);
    if (known >= 0) {
      out = static_cast<size_t>(known);
      return cudaSuccess;
    }
  }
  int limit = 0;
  cudaError_t err = cudaDeviceGetAttribute(&limit, cudaDevAttrMaxSharedMemoryPerBlockOptin, device);
  if (err != cudaSuccess) return err;
  cudaFuncAttributes attr;
  err = cudaFuncGetAttributes(&attr, kernel);
  if (err != cudaSuccess) return err;
  const int bytes = limit > static_cast<int>(attr.sharedSizeBytes) ? limit - static_cast<int>(attr.sharedSizeBytes) : 0;
  // The default dynamic limit is 48 KB minus the kernel's static shared memory, not 48 KB: opt in past it.
  if (bytes > attr.maxDynamicSharedSizeBytes) {
    err = cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, bytes);
    if (err != cudaSuccess) return err;
  }
  if (cacheable) cache.max_bytes[device].store(bytes, std::memory_order_release);
  out = static_cast<size_t>(bytes);
  return cudaSuccess;
}

// Dynamic shared memory for a row cache of `bytes`, or 0 when it does not fit next to the kernel's static shared
// memory: then the kernel re-reads its rows from global memory.
template <typename Kernel>
size_t row_cache_bytes(Kernel kernel, RowCacheLimit& cache, int device, size_t bytes, cudaError_t& err) {
  size_t max_bytes = 0;
  err = max_row_cache_bytes(kernel, cache, device, max_bytes);
  return err == cudaSuccess && bytes <= max_bytes ? bytes : 0;
}

// Rows per block: more rows share the condition loads, fewer keep more blocks resident per SM. The cached rows of
// one block stay under 64 KB so that three blocks fit an SM's shared memory.
int rows_per_block(int C, int64_t row_bytes, int max_rows) {
  int r = 1;
  while (r * 2 <= max_rows && r * 2 <= C && row_bytes * r * 2 <= 64 * 1024) r *= 2;
  return r;
}

template <typename T, int R, int CC>
cudaError_t launch_fwd(const SpadainArgs& a, void* y, float* mean, float* rstd, float eps, cudaStream_t stream) {
  auto kernel = spadain_fwd_kernel<T, R, CC>;
  static RowCacheLimit cache;
  cudaError_t err = cudaSuccess;
  const size_t dyn = row_cache_bytes(kernel, cache, a.device, static_cast<size_t>(R) * a.V * sizeof(T), err);
  if (err != cudaSuccess) return err;
  const dim3 grid(static_cast<unsigned>((a.C + R - 1) / R), static_cast<unsigned>(a.B));
  kernel<<<grid, kThreads, dyn, stream>>>(static_cast<const T*>(a.x), a.cond, a.wg, a.bg, a.wb, a.bb,
                                          static_cast<T*>(y), mean, rstd, a.C, a.V, a.cc, eps, a.relu, dyn > 0);
  return cudaGetLastError();
}

template <typename T, int R, int CC>
cudaError_t launch_bwd(const SpadainArgs& a, const void* g, const float* mean, const float* rstd, void* dx,
                       float* part, cudaStream_t stream) {
  auto kernel = spadain_bwd_kernel<T, R, CC>;
  static RowCacheLimit cache;
  cudaError_t err = cudaSuccess;
  const size_t dyn = row_cache_bytes(kernel, cache, a.device, 2 * static_cast<size_t>(R) * a.V * sizeof(T), err);
  if (err != cudaSuccess) return err;
  const dim3 grid(static_cast<unsigned>((a.C + R - 1) / R), static_cast<unsigned>(a.B));
  kernel<<<grid, kThreads, dyn, stream>>>(static_cast<const T*>(g), static_cast<const T*>(a.x), a.cond, a.wg, a.bg,
                                          a.wb, a.bb, mean, rstd, static_cast<T*>(dx), part, a.C, a.V, a.cc, a.relu,
                                          dyn > 0);
  return cudaGetLastError();
}

template <typename T>
cudaError_t dispatch_fwd(const SpadainArgs& a, void* y, float* mean, float* rstd, float eps, cudaStream_t s) {
  const int R = a.rows > 0 ? a.rows : rows_per_block(a.C, static_cast<int64_t>(a.V) * sizeof(T), 4);
  if (a.cc == 3) {
    if (R == 4) return launch_fwd<T, 4, 3>(a, y, mean, rstd, eps, s);
    if (R == 2) return launch_fwd<T, 2, 3>(a, y, mean, rstd, eps, s);
    return launch_fwd<T, 1, 3>(a, y, mean, rstd, eps, s);
  }
  if (R == 4) return launch_fwd<T, 4, 0>(a, y, mean, rstd, eps, s);
  if (R == 2) return launch_fwd<T, 2, 0>(a, y, mean, rstd, eps, s);
  return launch_fwd<T, 1, 0>(a, y, mean, rstd, eps, s);
}

template <typename T>
cudaError_t dispatch_bwd(const SpadainArgs& a, const void* g, const float* mean, const float* rstd, void* dx,
                         float* part, cudaStream_t s) {
  // Two rows at most: each row keeps 4 + 2 Cc float accumulators per thread.
  const int R = a.rows > 0 ? a.rows : rows_per_block(a.C, 2 * static_cast<int64_t>(a.V) * sizeof(T), 2);
  if (a.cc == 3) {
    if (R == 2) return launch_bwd<T, 2, 3>(a, g, mean, rstd, dx, part, s);
    return launch_bwd<T, 1, 3>(a, g, mean, rstd, dx, part, s);
  }
  if (R == 2) return launch_bwd<T, 2, 0>(a, g, mean, rstd, dx, part, s);
  return launch_bwd<T, 1, 0>(a, g, mean, rstd, dx, part, s);
}

template <typename T>
cudaError_t dispatch_dcond(const SpadainArgs& a, const void* g, const float* mean, const float* rstd, float* dcond,
                           cudaStream_t s) {
  auto kernel = a.cc == 3 ? spadain_dcond_kernel<T, 3> : spadain_dcond_kernel<T, 0>;
  const dim3 grid(static_cast<unsigned>((a.V + kDcondThreads - 1) / kDcondThreads), static_cast<unsigned>(a.B));
  kernel<<<grid, kDcondThreads, 0, s>>>(static_cast<const T*>(g), static_cast<const T*>(a.x), a.cond, a.wg, a.bg,
                                        a.wb, a.bb, mean, rstd, dcond, a.C, a.V, a.cc, a.relu);
  return cudaGetLastError();
}

}  // namespace

cudaError_t spadain_fwd_launch(DType dtype, const SpadainArgs& a, void* y, float* mean, float* rstd, float eps,
                               cudaStream_t stream) {
  switch (dtype) {
    case DType::kFloat32: return dispatch_fwd<float>(a, y, mean, rstd, eps, stream);
    case DType::kFloat16: return dispatch_fwd<__half>(a, y, mean, rstd, eps, stream);
    case DType::kBFloat16: return dispatch_fwd<__nv_bfloat16>(a, y, mean, rstd, eps, stream);
  }
  return cudaErrorInvalidValue;
}

cudaError_t spadain_bwd_launch(DType dtype, const SpadainArgs& a, const void* g, const float* mean, const float* rstd,
                               void* dx, float* part, cudaStream_t stream) {
  switch (dtype) {
    case DType::kFloat32: return dispatch_bwd<float>(a, g, mean, rstd, dx, part, stream);
    case DType::kFloat16: return dispatch_bwd<__half>(a, g, mean, rstd, dx, part, stream);
    case DType::kBFloat16: return dispatch_bwd<__nv_bfloat16>(a, g, mean, rstd, dx, part, stream);
  }
  return cudaErrorInvalidValue;
}

cudaError_t spadain_dcond_launch(DType dtype, const SpadainArgs& a, const void* g, const float* mean,
                                 const float* rstd, float* dcond, cudaStream_t stream) {
  switch (dtype) {
    case DType::kFloat32: return dispatch_dcond<float>(a, g, mean, rstd, dcond, stream);
    case DType::kFloat16: return dispatch_dcond<__half>(a, g, mean, rstd, dcond, stream);
    case DType::kBFloat16: return dispatch_dcond<__nv_bfloat16>(a, g, mean, rstd, dcond, stream);
  }
  return cudaErrorInvalidValue;
}

}  // namespace aniformer
