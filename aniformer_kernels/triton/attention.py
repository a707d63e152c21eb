"""Triton vertex attention: ``aniformer_kernels::vertex_attention_triton`` (priority 10).

Math: see :mod:`aniformer_kernels.reference.attention`; ``lse[b, i] = log sum_j exp(scale q_i . k_j)``, natural log,
float32. Two algorithms implement it with the same launcher signatures and the same ``lse``, so the backward of
either runs on the forward of either:

* ``_flash``   -- FlashAttention-style fused kernels (online softmax, value dimension split across programs,
  FA2 backward recomputing the scores). No workspace beyond ``B x V`` float32 and aligned copies of inputs whose
  rows are not 16-element aligned.
* ``_chunked`` -- query-chunked GEMM attention with a fused softmax and a bounded workspace.

The forward picks one per call with :func:`.heuristics.forward_algorithm` from (C, Cv, V, dtype), a rule measured
on the H100 (B = 6, bf16, V from 3,889 to 27,554; the current tables are in docs/):

* C == Cv <= 256, half dtypes, sm_80+, V > 1: cuDNN's fused attention through torch, forward and backward (at
  C = 256, V = 6,890 about 4x our flash forward and 6x our chunked backward).
* other C, Cv <= 256 (Cv != C, or no cuDNN): the flash forward, about twice the chunked one there: one value split is
  at most two blocks (its best config splits Cv = 256 in two).
* max(C, Cv) > 256: chunked. The flash forward recomputes the scores once per value split and falls to about half
  the chunked forward at C = 512 and an eighth at C = 1,024.
* float32: chunked (TF32 on CUDA: scaled-half, below).

Without cuDNN the backward is the chunked one, faster than the flash backward at every C (which recomputes the
scores in three kernels and once per channel split; it stays in ``_flash`` as the second implementation of the lse
contract that the tests cross-check).

float32 inputs run on TF32 tensor cores only when ``torch.backends.cuda.matmul.allow_tf32`` is true (torch's
default: false, so true float32); the flag is read at every call (forward and backward must see the same). On
CUDA, TF32 runs as ``"scaled-half"`` (:mod:`._scaled_half`): the chunked attention's fused float16 kernels on q, k,
v (and dO) scaled by powers of two, which keeps TF32's 10-bit mantissa and float32 accumulation at the float16
tensor-core rate, with float32 outputs (at C = 1,024, V = 6,890 about 3.7x the GEMM path's TF32 rate, with errors
within 1.03x of cuBLAS TF32's); true float32 stays on the chunked GEMM path. Inputs of any strides are accepted;
each algorithm copies those it cannot read fast (rows not aligned for wide loads) into aligned buffers, and documents
the memory.
"""

from __future__ import annotations

import contextlib
import warnings
from typing import Optional

import torch

from .. import _dispatch, config
from .._ops import define_attention_op

try:
    from . import _chunked, _flash, _layout_copy, _scaled_half, heuristics
    _IMPORT_ERROR: Optional[str] = None
except ImportError as exc:  # triton missing or broken: the backend reports itself unavailable
    _chunked = _flash = _layout_copy = _scaled_half = heuristics = None
    _IMPORT_ERROR = f"triton cannot be imported ({type(exc).__name__}: {exc})"

_MAX_C = 1024
_MAX_NUMEL = 2**31
#: (shape, dtype) whose forward / backward cuDNN refused in this process; they run our kernels instead.
_CUDNN_REFUSED: set = set()
_CUDNN_REFUSED_BWD: set = set()


def _interpret() -> bool:
    return config.interpret()


def _heads(x: torch.Tensor) -> torch.Tensor:
    """(B, C, V) -> (B, 1, V, C) with the head dim dense, the layout cuDNN's attention reads."""
    return x.transpose(1, 2).unsqueeze(1).contiguous()


def _from_heads(x: torch.Tensor) -> torch.Tensor:
    """(B, 1, V, C) -> the (B, C, V) view of it: channels-last, the layout of channels-last inputs; the op wrapper
    (``_ops.define_attention_op``) copies it to contiguous only for channels-first inputs."""
    return x[:, 0].transpose(1, 2)


def _cudnn_forward(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float):
    """cuDNN's fused attention (through torch) on one head: q, k, v as (B, 1, V, C) (copies, except for dense
    channels-last inputs, which are that already), out as the (B, C, V) view of its (B, 1, V, C) result. Its
    log-sum-exp is natural-log float32 per query row (cuDNN's "stats"; checked against float64 on the H100), the
    contract every backward here consumes. Extra memory: the copies and the output."""
    B, C, V = q.shape
    out, lse = torch.ops.aten._scaled_dot_product_cudnn_attention(_heads(q), _heads(k), _heads(v), None, True, 0.0,
                                                                  False, False, scale=scale)[:2]
    return _from_heads(out), lse.reshape(B, V).float()


def _cudnn_backward(grad_out, q, k, v, out, lse, scale: float):
    """cuDNN's fused attention backward on the (B, 1, V, C) copies of dO, q, k, v, out and the (B, 1, V, 1) view of lse
    (cuDNN's stats layout: torch 2.11 refused (B, 1, V) with "The dim for input_names::Stats is invalid"); dq,
    dk, dv as (B, C, V) views of cuDNN's (B, 1, V, C) results. No dropout: the philox seed/offset are never read,
    so they are placeholders.
    Extra memory: eight (B, V, C) copies plus cuDNN's own workspace (at most three (B, V, C) float32 buffers in
    the bound the GPU test checks, :func:`cudnn_backward_bytes`)."""
    B, C, V = q.shape
    unused = torch.empty((), dtype=torch.int64, device=q.device)
    grads = torch.ops.aten._scaled_dot_product_cudnn_attention_backward(
        _heads(grad_out.to(q.dtype)), _heads(q), _heads(k), _heads(v), _heads(out), lse.reshape(B, 1, V, 1).float(),
        unused, unused, None, None, None, V, V, 0.0, False, scale=scale)
    return tuple(_from_heads(g) for g in grads)


def cudnn_backward_bytes(B: int, C: int, V: int, dtype: torch.dtype) -> int:
    """Bound on what the cuDNN backward allocates beyond its inputs, dq, dk and dv: eight (B, V, C) copies in
    ``dtype`` and up to three float32 (B, V, C) buffers of cuDNN's workspace (its dq accumulator and row sums)."""
    return B * V * C * (8 * heuristics.elt(dtype) + 3 * 4)


def _with_cudnn(kind: str, refused: set, key, run, fallback):
    """``run()``, or ``fallback()`` once cuDNN has refused ``key`` for this ``kind`` ("forward"/"backward"): cuDNN's
    support depends on its version and the card ("no valid execution plan"), so a refusal is remembered and said
    once."""
    if key not in refused:
        try:
            return run()
        except torch.cuda.OutOfMemoryError:
            raise                          # not a refusal: the caller's memory, not cuDNN's support
        except RuntimeError as exc:
            refused.add(key)
            warnings.warn(f"vertex_attention (triton): cuDNN refused the {kind} of {tuple(key[0])} {key[1]} "
                          f"({str(exc).splitlines()[0][:200]}); using the Triton kernels for it")
    return fallback()


def _on_device(x: torch.Tensor):
    # Triton launches on torch.cuda.current_device()'s current stream, not on x's device: make x's device current
    # (else tensors on another GPU are read from the wrong device, unordered with the torch ops around the kernel).
    return torch.cuda.device(x.device) if x.is_cuda else contextlib.nullcontext()


def _fwd(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float):
    with _on_device(q):
        alg = heuristics.forward_algorithm(q.shape[1], v.shape[1], q.shape[2], q.dtype, q.device)
        if alg == "cudnn":
            return _with_cudnn("forward", _CUDNN_REFUSED, (q.shape, q.dtype),
                               lambda: _cudnn_forward(q, k, v, scale), lambda: _flash.flash_forward(q, k, v, scale))
        if alg == "flash":
            return _flash.flash_forward(q, k, v, scale)
        if alg == "scaled-half":
            return _scaled_half.forward(q, k, v, scale)
        return _chunked.chunked_forward(q, k, v, scale)


def _bwd(grad_out, q, k, v, out, lse, scale: float):
    # Where the forward rule picks cuDNN (C = Cv <= 256, half dtypes) the backward is cuDNN's too; elsewhere the
    # chunked backward (see the module docstring). Each runs on the lse of any forward.
    with _on_device(q):
        chunked = lambda: _chunked.chunked_backward(grad_out, q, k, v, out, lse, scale)  # noqa: E731
        alg = heuristics.forward_algorithm(q.shape[1], v.shape[1], q.shape[2], q.dtype, q.device)
        if alg == "cudnn":
            return _with_cudnn("backward", _CUDNN_REFUSED_BWD, (q.shape, q.dtype),
                               lambda: _cudnn_backward(grad_out, q, k, v, out, lse, scale), chunked)
        if alg == "scaled-half":
            return _scaled_half.backward(grad_out, q, k, v, out, lse, scale)
        return chunked()


def available() -> Optional[str]:
    if _IMPORT_ERROR is not None:
        return _IMPORT_ERROR
    if not _interpret() and not torch.cuda.is_available():
        return "no CUDA device (set TRITON_INTERPRET=1 to run the Triton kernels on CPU)"
    return None


def supports(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> Optional[str]:
    if q.device.type != "cuda" and not (_interpret() and q.device.type == "cpu"):
        return f"tensors on {q.device} (needs CUDA, or CPU with TRITON_INTERPRET=1)"
    if q.dtype not in (torch.float16, torch.bfloat16, torch.float32):
        return f"dtype {q.dtype} (supported: float16, bfloat16, float32)"
    if q.device.type == "cpu" and q.dtype == torch.bfloat16:
        # Seen with triton 3.9: the interpreter's bfloat16 tl.dot is wrong by orders of magnitude, so auto must not
        # send bfloat16 CPU tensors here (the reference runs them).
        return "bfloat16 under TRITON_INTERPRET (the interpreter's bfloat16 tl.dot gives wrong results)"
    C = q.shape[1]
    if C % 16 or C > _MAX_C:
        return f"C = {C} (must be a multiple of 16, at most {_MAX_C})"
    B, V = q.shape[0], q.shape[2]
    padded = B * max(C, v.shape[1]) * (-(-V // 64) * 64)  # the largest aligned copy either algorithm makes
    if padded >= _MAX_NUMEL:
        return f"B * max(C, Cv) * V = {padded} (padded) elements (the kernels use 32-bit offsets: < 2**31)"
    return None


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")


def describe(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> str:
    """What the forward and backward of these inputs run: the algorithm and, for the chunked attention, its chunks
    (each a score kernel and one to three GEMM or PV launches: the launches an eager call waits on), the chunk
    buffers' bound and whether the operands are read in place or copied."""
    B, C, V = q.shape
    Cv = v.shape[1]
    alg = heuristics.forward_algorithm(C, Cv, V, q.dtype, q.device)
    if alg == "cudnn":
        return "cuDNN's fused attention, forward and backward"
    if alg == "flash":
        return "the flash forward (online softmax); the chunked backward"
    half = alg == "scaled-half"      # the chunked kernels run on channels-last float16 copies
    dtype = torch.float16 if half else q.dtype
    fused = half or heuristics.fused_scores(q.dtype, q.device)
    in_place = half or all(_chunked.channels_last(t) for t in (q, k, v))
    if fused:
        g, n = heuristics.forward_rows(B, C, Cv, V, dtype, None, in_place)
        R = heuristics.round_up(V, heuristics.ROW_BLOCK.value)
        sms = heuristics.sm_count(q.device)
        forward = sum(len(heuristics.forward_chunks(min(g, B - b0) * R, n, Cv, sms)) for b0 in range(0, B, g))
    else:
        g, n = heuristics.plan(B, C, Cv, V, dtype, False)
        forward = -(-B // g) * -(-V // n)
    g, n = heuristics.plan(B, C, Cv, V, dtype, True, None, fused)
    Vp = heuristics.round_up(V, heuristics.PAD)
    if fused and n < Vp:
        backward = f"{-(-V // n)} key chunks per element ({B * -(-V // n)} in all)"
    else:
        backward = _count(-(-B // g) * -(-V // n), "chunk")
    operands = ("scaled into channels-last float16 copies" if half else
                "read in place (channels-last)" if in_place else
                "copied channels-last" if fused else "copied, zero-padded, channels-first")
    name = "chunked, TF32 as scaled float16" if alg == "scaled-half" else (
        "chunked, fused scores" if fused else "chunked, GEMM scores")
    return (f"{name}: forward {_count(forward, 'chunk')}, backward {backward}; chunk buffers <= "
            f"{heuristics.chunk_workspace() / 2**20:g} MiB ({config.WORKSPACE_ENV}); operands {operands}")


# The fused path writes channels-last: outputs and gradients go back to the inputs' layout by the tile copy, not by
# torch's strided copy_ (see _layout_copy).
vertex_attention_triton = define_attention_op("triton", _fwd, _bwd,
                                              copy=lambda dst, src: _layout_copy.copy_into(dst, src))

_dispatch.register("vertex_attention", "triton", vertex_attention_triton, priority=10,
                   available=available, supports=supports, describe=describe)
