// Fused SPAdaIN (+ReLU) forward and backward: the CUDA C++ backend of aniformer_kernels (module `_C`).
//
// Every kernel takes NSETS = 1 or 2 parameter sets (a template parameter): NSETS = 1 is `spadain`; NSETS = 2 is
// `spadain_dual`, two SPAdaINs of the same x sharing one instance normalisation (the residual block's spadain1 and
// spadain_res), so the statistics, the reads of x and dx are done once for both.
//
// Math (reference/spadain.py is the oracle), per batch b, channel c, vertex v, parameter set s:
//   mean, var = mean_v x, mean_v (x - mean)^2 (biased);  rstd = rsqrt(var + eps);  xhat = (x - mean) * rstd
//   gamma_s = bg_s[c] + sum_k wg_s[c,k] cond[b,k,v];  beta_s = bb_s[c] + sum_k wb_s[c,k] cond[b,k,v]
//   y_s = xhat * gamma_s + beta_s, then max(y_s, 0) if relu
// Backward, g_s = dL/dy_s masked by its own recomputed y_s > 0 when relu, dxhat = sum_s g_s * gamma_s (dx is
// linear in dxhat, and both sets normalise the same x, so one dx serves both):
//   dx = rstd * (dxhat - mean_v dxhat - xhat * mean_v(dxhat * xhat))
//   dwg_s = sum_{b,v} g_s xhat cond^T, dbg_s = sum g_s xhat, dwb_s = sum g_s cond^T, dbb_s = sum g_s
//   dcond[b,k,v] = sum_s sum_c wg_s[c,k] g_s xhat + wb_s[c,k] g_s
//
// Grid and memory: one block of kThreads threads owns R consecutive channels of one batch item, i.e. R whole rows
// of V vertices (grid (cdiv(C, R), B)). The R rows share each vertex's condition values, which are loaded once
// per vertex and turned into each set's gamma/beta with Cc FMAs (never stored). When the rows fit in shared memory
// (R * V * sizeof(T) bytes for the forward, which caches x; (1 + NSETS) times that for the backward, which caches
// x and every g_s) they are read from global memory exactly once: the forward moves x in and the NSETS outputs out,
// the backward x and the g_s in and dx out. Rows too long for shared memory are re-read from global memory (L2) in
// the later passes.
//
// Numerics: float32 throughout. Statistics are two-pass: pass 1 sums (x - x[0]) (the shift keeps the sum exact to
// float32 rounding for large means such as 1e3 with std 1e-2), pass 2 sums (x - mean)^2 exactly. The parameter
// gradients are written as per-(b, c) partials (B, C, NSETS (2 Cc + 2)) by plain stores and summed over B by the
// launcher: no atomics, deterministic. d cond is a separate kernel (a reduction over C per vertex), run only when
// cond needs a gradient. V = 1 (any constant row) gives var = 0, xhat = 0, y_s = beta_s, dx = 0. With NSETS = 1
// every kernel computes exactly what it computed before the set count was a parameter (same operations, same
// order); the second set's arguments are then null and never read.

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

// Per-block copy of the R rows' modulation parameters of one set: wg, wb (R x KC) and bg, bb (R).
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

// dxhat after set s's term g * gamma: the sets' terms add up (s is a compile-time index once the loops unroll).
// One set gives g * gamma, exactly the single op's value.
__device__ __forceinline__ float add_dxhat(int s, float dxhat, float g, float gamma) {
  return s == 0 ? g * gamma : fmaf(g, gamma, dxhat);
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

// The kernels take the second set's pointers (wg2, bg2, wb2, bb2; y2 or g2) as separate __restrict__ parameters,
// not in a struct argument (restrict qualifies parameters, not the members of one), so that the compiler keeps
// the freedom to reorder the loads of x and g around the stores of the outputs; with NSETS = 1 they are null and
// never read.

// CC > 0: that many condition channels, unrolled; CC = 0: any cc <= kMaxCc, given at run time.
template <typename T, int R, int CC, int NSETS>
__global__ void __launch_bounds__(kThreads)
spadain_fwd_kernel(const T* __restrict__ x, const float* __restrict__ cond, const float* __restrict__ wg,
                   const float* __restrict__ bg, const float* __restrict__ wb, const float* __restrict__ bb,
                   const float* __restrict__ wg2, const float* __restrict__ bg2, const float* __restrict__ wb2,
                   const float* __restrict__ bb2, T* __restrict__ y, T* __restrict__ y2,
                   float* __restrict__ mean_out, float* __restrict__ rstd_out, int C, int V, int cc_rt, float eps,
                   bool relu, bool cached) {
  static_assert(NSETS == 1 || NSETS == 2, "one or two parameter sets");
  constexpr int KC = CC > 0 ? CC : kMaxCc;
  const int cc = CC > 0 ? CC : cc_rt;
  extern __shared__ __align__(16) unsigned char smem_raw[];
  T* cache = reinterpret_cast<T*>(smem_raw);  // R * V values when `cached`
  __shared__ float scratch[kWarps * R];
  __shared__ RowParams<R, KC> p[NSETS];

  const int b = blockIdx.y, c0 = blockIdx.x * R;
  const int nrows = min(R, C - c0);
  const int64_t off = (static_cast<int64_t>(b) * C + c0) * V;
  const T* xb = x + off;
  T* yb[NSETS];
  yb[0] = y + off;
  if constexpr (NSETS == 2) yb[1] = y2 + off;
  const float* cond_b = cond + static_cast<int64_t>(b) * cc * V;
  load_params<R, KC>(p[0], wg, bg, wb, bb, c0, nrows, cc);
  if constexpr (NSETS == 2) load_params<R, KC>(p[1], wg2, bg2, wb2, bb2, c0, nrows, cc);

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
  // Pass 3: normalise, then modulate and activate once per set; one load of the condition values per vertex serves
  // the R rows and the sets, one load of x serves the sets.
#pragma unroll 2
  for (int v = threadIdx.x; v < V; v += kThreads) {
    float cv[KC];
    load_cond<KC>(cv, cond_b, V, v, cc);
#pragma unroll
    for (int r = 0; r < R; ++r) {
      if (r < nrows) {
        float gamma[NSETS], beta[NSETS];
#pragma unroll
        for (int t = 0; t < NSETS; ++t) p[t].modulation(r, cv, gamma[t], beta[t]);
        const float xv = to_float(cached ? cache[r * V + v] : xb[static_cast<int64_t>(r) * V + v]);
        const float xhat = (xv - mean[r]) * rstd[r];
#pragma unroll
        for (int t = 0; t < NSETS; ++t) {
          float out = fmaf(xhat, gamma[t], beta[t]);
          if (relu) out = fmaxf(out, 0.f);
          yb[t][static_cast<int64_t>(r) * V + v] = from_float<T>(out);
        }
      }
    }
  }
}

// Accumulators per row and thread (NS): [0] sum dxhat, [1] sum dxhat * xhat (dxhat summed over the sets), then set
// t's NSET = 2 + 2 KC from 2 + t * NSET: sum g xhat, sum g, KC x sum g xhat cond_k, KC x sum g cond_k.
// Partials per (b, c): a row of NSETS * (2 cc + 2) float32, set t's from t * (2 cc + 2): [0, cc) dwg, [cc, 2cc)
// dwb, 2cc dbg, 2cc + 1 dbb; the tensor is (B, C, NSETS * (2 cc + 2)).
template <typename T, int R, int CC, int NSETS>
__global__ void __launch_bounds__(kThreads)
spadain_bwd_kernel(const T* __restrict__ g, const T* __restrict__ g2, const T* __restrict__ x,
                   const float* __restrict__ cond, const float* __restrict__ wg, const float* __restrict__ bg,
                   const float* __restrict__ wb, const float* __restrict__ bb, const float* __restrict__ wg2,
                   const float* __restrict__ bg2, const float* __restrict__ wb2, const float* __restrict__ bb2,
                   const float* __restrict__ mean_in, const float* __restrict__ rstd_in, T* __restrict__ dx,
                   float* __restrict__ part, int C, int V, int cc_rt, bool relu, bool cached) {
  static_assert(NSETS == 1 || NSETS == 2, "one or two parameter sets");
  constexpr int KC = CC > 0 ? CC : kMaxCc;
  constexpr int NSET = 2 + 2 * KC;     // accumulators of one set
  constexpr int NS = 2 + NSETS * NSET;  // per row
  const int cc = CC > 0 ? CC : cc_rt;
  extern __shared__ __align__(16) unsigned char smem_raw[];
  T* xcache = reinterpret_cast<T*>(smem_raw);  // R * V of x, then R * V of each set's g (gcache(t))
  const auto gcache = [&](int t) { return xcache + (1 + t) * R * V; };
  __shared__ float scratch[kWarps * R * NS];
  __shared__ RowParams<R, KC> p[NSETS];

  const int b = blockIdx.y, c0 = blockIdx.x * R;
  const int nrows = min(R, C - c0);
  const int64_t off = (static_cast<int64_t>(b) * C + c0) * V;
  const T* xb = x + off;
  const T* gb[NSETS];
  gb[0] = g + off;
  if constexpr (NSETS == 2) gb[1] = g2 + off;
  T* dxb = dx + off;
  const float* cond_b = cond + static_cast<int64_t>(b) * cc * V;
  load_params<R, KC>(p[0], wg, bg, wb, bb, c0, nrows, cc);
  if constexpr (NSETS == 2) load_params<R, KC>(p[1], wg2, bg2, wb2, bb2, c0, nrows, cc);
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
  // Pass 1: the row sums and the parameter-gradient partials, caching x and the g's.
#pragma unroll 2
  for (int v = threadIdx.x; v < V; v += kThreads) {
    float cv[KC];
    load_cond<KC>(cv, cond_b, V, v, cc);
#pragma unroll
    for (int r = 0; r < R; ++r) {
      if (r < nrows) {
        const T xr = xb[static_cast<int64_t>(r) * V + v];
        T gr[NSETS];
#pragma unroll
        for (int t = 0; t < NSETS; ++t) gr[t] = gb[t][static_cast<int64_t>(r) * V + v];
        if (cached) {
          xcache[r * V + v] = xr;
#pragma unroll
          for (int t = 0; t < NSETS; ++t) gcache(t)[r * V + v] = gr[t];
        }
        float gamma[NSETS], beta[NSETS];
#pragma unroll
        for (int t = 0; t < NSETS; ++t) p[t].modulation(r, cv, gamma[t], beta[t]);
        const float xhat = (to_float(xr) - mean[r]) * rstd[r];
        float gv[NSETS], dxhat = 0.f;
#pragma unroll
        for (int t = 0; t < NSETS; ++t) {
          gv[t] = relu_grad(to_float(gr[t]), xhat, gamma[t], beta[t], relu);
          dxhat = add_dxhat(t, dxhat, gv[t], gamma[t]);
        }
        float* a = acc + r * NS;
        a[0] += dxhat;
        a[1] += dxhat * xhat;
#pragma unroll
        for (int t = 0; t < NSETS; ++t) {
          const float gx = gv[t] * xhat;
          float* at = a + 2 + t * NSET;
          at[0] += gx;
          at[1] += gv[t];
#pragma unroll
          for (int k = 0; k < KC; ++k) {
            at[2 + k] = fmaf(gx, cv[k], at[2 + k]);
            at[2 + KC + k] = fmaf(gv[t], cv[k], at[2 + KC + k]);
          }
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
        float* pr = part + (static_cast<int64_t>(b) * C + c0 + r) * (NSETS * (2 * cc + 2));
#pragma unroll
        for (int t = 0; t < NSETS; ++t) {
          float* pt = pr + t * (2 * cc + 2);
          const float* at = acc + r * NS + 2 + t * NSET;
#pragma unroll
          for (int k = 0; k < KC; ++k) {
            if (k < cc) {
              pt[k] = at[2 + k];
              pt[cc + k] = at[2 + KC + k];
            }
          }
          pt[2 * cc] = at[0];
          pt[2 * cc + 1] = at[1];
        }
      }
    }
  }
  float m1[R], m2[R];
#pragma unroll
  for (int r = 0; r < R; ++r) {
    m1[r] = acc[r * NS] / V;
    m2[r] = acc[r * NS + 1] / V;
  }
  // Pass 2: dx, from the same dxhat (each set's g re-masked by its own recomputed output).
#pragma unroll 2
  for (int v = threadIdx.x; v < V; v += kThreads) {
    float cv[KC];
    load_cond<KC>(cv, cond_b, V, v, cc);
#pragma unroll
    for (int r = 0; r < R; ++r) {
      if (r < nrows) {
        const int64_t i = static_cast<int64_t>(r) * V + v;
        const T xr = cached ? xcache[r * V + v] : xb[i];
        T gr[NSETS];
#pragma unroll
        for (int t = 0; t < NSETS; ++t) gr[t] = cached ? gcache(t)[r * V + v] : gb[t][i];
        float gamma[NSETS], beta[NSETS];
#pragma unroll
        for (int t = 0; t < NSETS; ++t) p[t].modulation(r, cv, gamma[t], beta[t]);
        const float xhat = (to_float(xr) - mean[r]) * rstd[r];
        float dxhat = 0.f;
#pragma unroll
        for (int t = 0; t < NSETS; ++t) {
          const float gv = relu_grad(to_float(gr[t]), xhat, gamma[t], beta[t], relu);
          dxhat = add_dxhat(t, dxhat, gv, gamma[t]);
        }
        dxb[i] = from_float<T>(rstd[r] * (dxhat - m1[r] - xhat * m2[r]));
      }
    }
  }
}

// dcond: one thread per vertex, walking all C channels (coalesced along v); the sets' terms add into one sum.
// Grid (cdiv(V, kDcondThreads), B).
constexpr int kDcondThreads = 256;

template <typename T, int CC, int NSETS>
__global__ void __launch_bounds__(kDcondThreads)
spadain_dcond_kernel(const T* __restrict__ g, const T* __restrict__ g2, const T* __restrict__ x,
                     const float* __restrict__ cond, const float* __restrict__ wg, const float* __restrict__ bg,
                     const float* __restrict__ wb, const float* __restrict__ bb, const float* __restrict__ wg2,
                     const float* __restrict__ bg2, const float* __restrict__ wb2, const float* __restrict__ bb2,
                     const float* __restrict__ mean_in, const float* __restrict__ rstd_in,
                     float* __restrict__ dcond, int C, int V, int cc_rt, bool relu) {
  static_assert(NSETS == 1 || NSETS == 2, "one or two parameter sets");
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
    float gamma[NSETS], beta[NSETS], wgc[NSETS][KC], wbc[NSETS][KC];
#pragma unroll
    for (int t = 0; t < NSETS; ++t) {
      const float* wgt = t == 0 ? wg : wg2;
      const float* wbt = t == 0 ? wb : wb2;
      gamma[t] = __ldg((t == 0 ? bg : bg2) + c);
      beta[t] = __ldg((t == 0 ? bb : bb2) + c);
#pragma unroll
      for (int k = 0; k < KC; ++k) {
        wgc[t][k] = k < cc ? __ldg(wgt + c * cc + k) : 0.f;
        wbc[t][k] = k < cc ? __ldg(wbt + c * cc + k) : 0.f;
        gamma[t] = fmaf(wgc[t][k], cv[k], gamma[t]);
        beta[t] = fmaf(wbc[t][k], cv[k], beta[t]);
      }
    }
    const float xhat = (to_float(x[base + static_cast<int64_t>(c) * V]) - __ldg(mb + c)) * __ldg(rb + c);
#pragma unroll
    for (int t = 0; t < NSETS; ++t) {
      const T* gt = t == 0 ? g : g2;
      const float gv =
          relu_grad(to_float(gt[base + static_cast<int64_t>(c) * V]), xhat, gamma[t], beta[t], relu);
      const float gx = gv * xhat;
#pragma unroll
      for (int k = 0; k < KC; ++k) acc[k] = fmaf(wgc[t][k], gx, fmaf(wbc[t][k], gv, acc[k]));
    }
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

// The kernels' second parameter set: null pointers for NSETS = 1 (never read).
template <int NSETS>
SpadainSet second_set(const SpadainArgs& a) {
  return NSETS == 2 ? a.sets[1] : SpadainSet{nullptr, nullptr, nullptr, nullptr};
}

template <typename T, int R, int CC, int NSETS>
cudaError_t launch_fwd(const SpadainArgs& a, void* const* y, float* mean, float* rstd, float eps,
                       cudaStream_t stream) {
  auto kernel = spadain_fwd_kernel<T, R, CC, NSETS>;
  static RowCacheLimit cache;
  cudaError_t err = cudaSuccess;
  const size_t dyn = row_cache_bytes(kernel, cache, a.device, static_cast<size_t>(R) * a.V * sizeof(T), err);
  if (err != cudaSuccess) return err;
  const dim3 grid(static_cast<unsigned>((a.C + R - 1) / R), static_cast<unsigned>(a.B));
  const SpadainSet& s1 = a.sets[0];
  const SpadainSet s2 = second_set<NSETS>(a);
  kernel<<<grid, kThreads, dyn, stream>>>(static_cast<const T*>(a.x), a.cond, s1.wg, s1.bg, s1.wb, s1.bb, s2.wg,
                                          s2.bg, s2.wb, s2.bb, static_cast<T*>(y[0]),
                                          NSETS == 2 ? static_cast<T*>(y[1]) : nullptr, mean, rstd, a.C, a.V, a.cc,
                                          eps, a.relu, dyn > 0);
  return cudaGetLastError();
}

template <typename T, int R, int CC, int NSETS>
cudaError_t launch_bwd(const SpadainArgs& a, const void* const* g, const float* mean, const float* rstd, void* dx,
                       float* part, cudaStream_t stream) {
  auto kernel = spadain_bwd_kernel<T, R, CC, NSETS>;
  static RowCacheLimit cache;
  cudaError_t err = cudaSuccess;
  // Caches x and every set's g.
  const size_t dyn =
      row_cache_bytes(kernel, cache, a.device, (1 + NSETS) * static_cast<size_t>(R) * a.V * sizeof(T), err);
  if (err != cudaSuccess) return err;
  const dim3 grid(static_cast<unsigned>((a.C + R - 1) / R), static_cast<unsigned>(a.B));
  const SpadainSet& s1 = a.sets[0];
  const SpadainSet s2 = second_set<NSETS>(a);
  kernel<<<grid, kThreads, dyn, stream>>>(static_cast<const T*>(g[0]),
                                          NSETS == 2 ? static_cast<const T*>(g[1]) : nullptr,
                                          static_cast<const T*>(a.x), a.cond, s1.wg, s1.bg, s1.wb, s1.bb, s2.wg,
                                          s2.bg, s2.wb, s2.bb, mean, rstd, static_cast<T*>(dx), part, a.C, a.V,
                                          a.cc, a.relu, dyn > 0);
  return cudaGetLastError();
}

template <typename T, int NSETS>
cudaError_t dispatch_fwd(const SpadainArgs& a, void* const* y, float* mean, float* rstd, float eps,
                         cudaStream_t s) {
  // The forward caches x alone, whatever NSETS: the same rows per block for both.
  const int R = a.rows > 0 ? a.rows : rows_per_block(a.C, static_cast<int64_t>(a.V) * sizeof(T), 4);
  if (a.cc == 3) {
    if (R == 4) return launch_fwd<T, 4, 3, NSETS>(a, y, mean, rstd, eps, s);
    if (R == 2) return launch_fwd<T, 2, 3, NSETS>(a, y, mean, rstd, eps, s);
    return launch_fwd<T, 1, 3, NSETS>(a, y, mean, rstd, eps, s);
  }
  if (R == 4) return launch_fwd<T, 4, 0, NSETS>(a, y, mean, rstd, eps, s);
  if (R == 2) return launch_fwd<T, 2, 0, NSETS>(a, y, mean, rstd, eps, s);
  return launch_fwd<T, 1, 0, NSETS>(a, y, mean, rstd, eps, s);
}

template <typename T, int NSETS>
cudaError_t dispatch_bwd(const SpadainArgs& a, const void* const* g, const float* mean, const float* rstd, void* dx,
                         float* part, cudaStream_t s) {
  // Two rows at most: each row keeps 2 + NSETS (2 + 2 Cc) float accumulators per thread. Two sets of the generic
  // Cc (8 unrolled channels, 38 accumulators a row) take one row: two rows hit the 128-register cap of 512 threads
  // and spill (ptxas, sm_90); Cc = 3 (18 a row) keeps two.
  const int max_rows = NSETS == 2 && a.cc != 3 ? 1 : 2;
  const int R = a.rows > 0 ? a.rows
                           : rows_per_block(a.C, (1 + NSETS) * static_cast<int64_t>(a.V) * sizeof(T), max_rows);
  if (a.cc == 3) {
    if (R == 2) return launch_bwd<T, 2, 3, NSETS>(a, g, mean, rstd, dx, part, s);
    return launch_bwd<T, 1, 3, NSETS>(a, g, mean, rstd, dx, part, s);
  }
  if (R == 2) return launch_bwd<T, 2, 0, NSETS>(a, g, mean, rstd, dx, part, s);
  return launch_bwd<T, 1, 0, NSETS>(a, g, mean, rstd, dx, part, s);
}

template <typename T, int NSETS>
cudaError_t dispatch_dcond(const SpadainArgs& a, const void* const* g, const float* mean, const float* rstd,
                           float* dcond, cudaStream_t s) {
  auto kernel = a.cc == 3 ? spadain_dcond_kernel<T, 3, NSETS> : spadain_dcond_kernel<T, 0, NSETS>;
  const dim3 grid(static_cast<unsigned>((a.V + kDcondThreads - 1) / kDcondThreads), static_cast<unsigned>(a.B));
  const SpadainSet& s1 = a.sets[0];
  const SpadainSet s2 = second_set<NSETS>(a);
  kernel<<<grid, kDcondThreads, 0, s>>>(static_cast<const T*>(g[0]),
                                        NSETS == 2 ? static_cast<const T*>(g[1]) : nullptr,
                                        static_cast<const T*>(a.x), a.cond, s1.wg, s1.bg, s1.wb, s1.bb, s2.wg, s2.bg,
                                        s2.wb, s2.bb, mean, rstd, dcond, a.C, a.V, a.cc, a.relu);
  return cudaGetLastError();
}

// The set count as a template argument: 1 (spadain) or 2 (spadain_dual); anything else is invalid.
template <typename T>
cudaError_t fwd_for(const SpadainArgs& a, void* const* y, float* mean, float* rstd, float eps, cudaStream_t s) {
  if (a.nsets == 1) return dispatch_fwd<T, 1>(a, y, mean, rstd, eps, s);
  if (a.nsets == 2) return dispatch_fwd<T, 2>(a, y, mean, rstd, eps, s);
  return cudaErrorInvalidValue;
}

template <typename T>
cudaError_t bwd_for(const SpadainArgs& a, const void* const* g, const float* mean, const float* rstd, void* dx,
                    float* part, cudaStream_t s) {
  if (a.nsets == 1) return dispatch_bwd<T, 1>(a, g, mean, rstd, dx, part, s);
  if (a.nsets == 2) return dispatch_bwd<T, 2>(a, g, mean, rstd, dx, part, s);
  return cudaErrorInvalidValue;
}

template <typename T>
cudaError_t dcond_for(const SpadainArgs& a, const void* const* g, const float* mean, const float* rstd, float* dcond,
                      cudaStream_t s) {
  if (a.nsets == 1) return dispatch_dcond<T, 1>(a, g, mean, rstd, dcond, s);
  if (a.nsets == 2) return dispatch_dcond<T, 2>(a, g, mean, rstd, dcond, s);
  return cudaErrorInvalidValue;
}

}  // namespace

cudaError_t spadain_fwd_launch(DType dtype, const SpadainArgs& a, void* const* y, float* mean, float* rstd, float eps,
                               cudaStream_t stream) {
  switch (dtype) {
    case DType::kFloat32: return fwd_for<float>(a, y, mean, rstd, eps, stream);
    case DType::kFloat16: return fwd_for<__half>(a, y, mean, rstd, eps, stream);
    case DType::kBFloat16: return fwd_for<__nv_bfloat16>(a, y, mean, rstd, eps, stream);
  }
  return cudaErrorInvalidValue;
}

cudaError_t spadain_bwd_launch(DType dtype, const SpadainArgs& a, const void* const* g, const float* mean,
                               const float* rstd, void* dx, float* part, cudaStream_t stream) {
  switch (dtype) {
    case DType::kFloat32: return bwd_for<float>(a, g, mean, rstd, dx, part, stream);
    case DType::kFloat16: return bwd_for<__half>(a, g, mean, rstd, dx, part, stream);
    case DType::kBFloat16: return bwd_for<__nv_bfloat16>(a, g, mean, rstd, dx, part, stream);
  }
  return cudaErrorInvalidValue;
}

cudaError_t spadain_dcond_launch(DType dtype, const SpadainArgs& a, const void* const* g, const float* mean,
                                 const float* rstd, float* dcond, cudaStream_t stream) {
  switch (dtype) {
    case DType::kFloat32: return dcond_for<float>(a, g, mean, rstd, dcond, stream);
    case DType::kFloat16: return dcond_for<__half>(a, g, mean, rstd, dcond, stream);
    case DType::kBFloat16: return dcond_for<__nv_bfloat16>(a, g, mean, rstd, dcond, stream);
  }
  return cudaErrorInvalidValue;
}

}  // namespace aniformer
