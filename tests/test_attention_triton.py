"""Triton vertex attention: the fused (flash) kernels and the ``triton`` op that dispatches between algorithms.

CPU (CI): the kernels run under TRITON_INTERPRET=1 (conftest) at small shapes against the float64 reference,
forward and all three gradients. GPU (marked ``gpu``): real sizes, with the rule "error vs float64 at most twice the
error of plain PyTorch (bmm -> softmax -> bmm) in the same dtype, plus a tiny absolute slack".
"""

import math
import os

import pytest
import torch

import aniformer_kernels as ak
from aniformer_kernels.reference import attention as ref
from aniformer_kernels.triton import _chunked, _flash, heuristics
from aniformer_kernels.triton import attention as tri_attn
from torch_flags import matmul_tf32

DEV = "cuda" if torch.cuda.is_available() else "cpu"


def _inputs(B, C, Cv, V, dtype, *, logit_std=2.0, device=DEV, seed=0):
    """q, k with logits of about ``logit_std`` standard deviation (so the softmax is neither flat nor one-hot)."""
    g = torch.Generator(device="cpu").manual_seed(seed)
    amp = (logit_std / C ** 0.5) ** 0.5
    q = (torch.randn(B, C, V, generator=g) * amp).to(device, dtype)
    k = (torch.randn(B, C, V, generator=g) * amp).to(device, dtype)
    v = torch.randn(B, Cv, V, generator=g).to(device, dtype)
    do = torch.randn(B, Cv, V, generator=g).to(device, dtype)
    return q, k, v, do


def _reference64(q, k, v, do, scale):
    q64, k64, v64, do64 = (t.detach().double() for t in (q, k, v, do))
    out, lse = ref._fwd(q64, k64, v64, scale)
    return (out, lse) + tuple(ref._bwd(do64, q64, k64, v64, out, lse, scale))


def _max_err(a, b):
    return (a.double() - b.double()).abs().max().item()


@pytest.fixture
def poisoned_alloc(monkeypatch):
    """Every torch.empty / empty_like in the launchers returns NaN-filled memory: an element a kernel forgets to
    write shows up as NaN."""
    real_empty, real_empty_like = torch.empty, torch.empty_like

    def fill(t):
        if t.is_floating_point():
            t.fill_(float("nan"))
        return t

    monkeypatch.setattr(torch, "empty", lambda *a, **kw: fill(real_empty(*a, **kw)))
    monkeypatch.setattr(torch, "empty_like", lambda *a, **kw: fill(real_empty_like(*a, **kw)))


# (B, C, Cv, V): every V of the issue, C of one chunk (resident query tile) and of several, Cv above, below and
# not a multiple of the value block.
CPU_CASES = [(2, 16, 48, 7), (1, 64, 32, 37), (1, 32, 16, 130), (2, 16, 16, 1), (1, 32, 40, 37)]


@pytest.mark.parametrize("B,C,Cv,V", CPU_CASES)
def test_flash_matches_float64_reference(B, C, Cv, V, poisoned_alloc):
    q, k, v, do = _inputs(B, C, Cv, V, torch.float32)
    scale = 0.7
    out, lse = _flash.flash_forward(q, k, v, scale)
    dq, dk, dv = _flash.flash_backward(do, q, k, v, out, lse, scale)
    r_out, r_lse, r_dq, r_dk, r_dv = _reference64(q, k, v, do, scale)
    for name, got, want in (("out", out, r_out), ("lse", lse, r_lse), ("dq", dq, r_dq), ("dk", dk, r_dk),
                            ("dv", dv, r_dv)):
        assert not torch.isnan(got).any(), f"{name}: unwritten (NaN-poisoned) elements remain"
        torch.testing.assert_close(got.double(), want.double(), rtol=1e-4, atol=1e-5,
                                   msg=lambda m: f"{name} for {(B, C, Cv, V)}: {m}")


_INTERPRET = os.environ.get("TRITON_INTERPRET") == "1"
HALF_DTYPES = [torch.float16, pytest.param(torch.bfloat16, marks=pytest.mark.skipif(
    _INTERPRET, reason="triton's interpreter computes bfloat16 tl.dot wrongly (seen with triton 3.9)"))]


@pytest.mark.parametrize("dtype", HALF_DTYPES, ids=str)
def test_flash_half_within_twice_plain_torch(dtype):
    q, k, v, do = _inputs(1, 32, 32, 37, dtype)
    r_out, _, r_dq, r_dk, r_dv = _reference64(q, k, v, do, 1.0)
    out, lse = _flash.flash_forward(q, k, v, 1.0)
    grads = _flash.flash_backward(do, q, k, v, out, lse, 1.0)
    plain = _plain_torch(q, k, v, do, 1.0)
    for name, got, p, want in zip(("out", "dq", "dk", "dv"), (out,) + grads, plain, (r_out, r_dq, r_dk, r_dv)):
        assert got.dtype == dtype
        assert _max_err(got, want) <= 2 * _max_err(p, want) + 1e-3, name


@pytest.mark.parametrize("fwd_alg,bwd_alg", [("flash", "chunked"), ("chunked", "flash")])
def test_algorithms_share_lse(fwd_alg, bwd_alg):
    """The op picks the forward and the backward algorithm separately: each backward must run on either forward."""
    fwd = {"flash": _flash.flash_forward, "chunked": _chunked.chunked_forward}[fwd_alg]
    bwd = {"flash": _flash.flash_backward, "chunked": _chunked.chunked_backward}[bwd_alg]
    q, k, v, do = _inputs(2, 32, 48, 37, torch.float32)
    out, lse = fwd(q, k, v, 1.0)
    grads = bwd(do, q, k, v, out, lse, 1.0)
    want = _reference64(q, k, v, do, 1.0)
    for got, w in zip((out, lse) + tuple(grads), want):
        torch.testing.assert_close(got.double(), w.double(), rtol=1e-4, atol=1e-5)


def test_non_contiguous_inputs_read_through_strides():
    B, C, Cv, V = 2, 32, 16, 37
    # (B, V, C) storage seen as (B, C, V): the vertex stride is C, not 1; v is every other vertex of a longer one.
    q = torch.randn(B, V, C, device=DEV).transpose(1, 2)
    k = torch.randn(B, V, C, device=DEV).transpose(1, 2) * 0.3
    v = torch.randn(B, Cv, 2 * V, device=DEV)[:, :, ::2]
    do = torch.randn(B, V, Cv, device=DEV).transpose(1, 2)
    assert not (q.is_contiguous() or k.is_contiguous() or v.is_contiguous() or do.is_contiguous())
    out, lse = _flash.flash_forward(q, k, v, 1.0)
    dq, dk, dv = _flash.flash_backward(do, q, k, v, out, lse, 1.0)
    want = _reference64(q, k, v, do, 1.0)
    for got, w in zip((out, lse, dq, dk, dv), want):
        torch.testing.assert_close(got.double(), w.double(), rtol=1e-4, atol=1e-5)


def test_large_logits_stay_finite():
    # |q.k| in the hundreds, as with unscaled 1024-dim features: the online softmax must not overflow.
    q, k, v, do = _inputs(1, 64, 16, 37, torch.float32, logit_std=300.0)
    out, lse = _flash.flash_forward(q, k, v, 1.0)
    grads = _flash.flash_backward(do, q, k, v, out, lse, 1.0)
    assert lse.abs().max() > 100
    want = _reference64(q, k, v, do, 1.0)
    for got, w in zip((out, lse) + grads, want):
        assert torch.isfinite(got).all()
        torch.testing.assert_close(got.double(), w.double(), rtol=1e-4, atol=1e-3)


def test_public_op_autograd_matches_reference():
    q, k, v, do = _inputs(2, 32, 48, 37, torch.float32)
    leaves = [t.clone().requires_grad_() for t in (q, k, v)]
    out = ak.vertex_attention(*leaves, scale=1.0, backend="triton")
    grads = torch.autograd.grad(out, leaves, do)
    r_out, _, r_dq, r_dk, r_dv = _reference64(q, k, v, do, 1.0)
    for got, want in zip((out,) + grads, (r_out, r_dq, r_dk, r_dv)):
        torch.testing.assert_close(got.double(), want, rtol=1e-4, atol=1e-5)


def test_public_op_half_within_twice_plain_torch():
    q, k, v, do = _inputs(1, 32, 32, 37, torch.float16)
    leaves = [t.clone().requires_grad_() for t in (q, k, v)]
    out = ak.vertex_attention(*leaves, scale=1.0, backend="triton")
    grads = torch.autograd.grad(out, leaves, do)
    _check_against_plain((out,) + grads, q, k, v, do, 1.0)


def test_opcheck():
    q, k, v, _ = _inputs(1, 16, 16, 7, torch.float32)
    args = tuple(t.requires_grad_() for t in (q, k, v)) + (1.0,)
    torch.library.opcheck(tri_attn.vertex_attention_triton, args)


def test_bad_inputs_give_clear_errors():
    q, k, v, _ = _inputs(1, 32, 16, 7, torch.float32)
    with pytest.raises(ak.BackendUnavailableError, match="float64"):
        ak.vertex_attention(q.double(), k.double(), v.double(), backend="triton")
    q24 = torch.randn(1, 24, 7, device=DEV)
    with pytest.raises(ak.BackendUnavailableError, match="multiple of 16"):
        ak.vertex_attention(q24, q24, v, backend="triton")
    with pytest.raises(ValueError, match="vertex count"):
        ak.vertex_attention(q, k[:, :, :5], v, backend="triton")
    with pytest.raises(TypeError, match="dtype"):
        ak.vertex_attention(q, k.half(), v, backend="triton")
    with pytest.raises(ValueError, match="meta"):
        ak.vertex_attention(q, k.to("meta"), v, backend="triton")


def test_supports_names_the_reason():
    q = torch.randn(1, 16, 7, device=DEV)
    assert tri_attn.supports(q, q, q) is None
    wide = torch.empty(1, 1040, 1, device=DEV)
    assert "1024" in tri_attn.supports(wide, wide, wide)
    long = torch.empty(1, 16, 1, device=DEV).expand(1, 16, 2**27)  # 2**31 elements, no memory
    assert "32-bit" in tri_attn.supports(long, long, long)
    # A CPU tensor without the interpreter is refused with a reason, never run.
    with pytest.MonkeyPatch.context() as mp:
        mp.delenv("TRITON_INTERPRET", raising=False)
        q = q.cpu()
        assert "TRITON_INTERPRET" in tri_attn.supports(q, q, q)


# ---------------------------------------------------------------------------------------------------------- GPU


def _plain_torch(q, k, v, do, scale):
    """bmm -> softmax -> bmm in the inputs' dtype, and its autograd gradients: the error yardstick."""
    leaves = [t.detach().clone().requires_grad_() for t in (q, k, v)]
    s = torch.bmm(leaves[0].transpose(1, 2), leaves[1]) * scale
    out = torch.bmm(leaves[2], torch.softmax(s, dim=-1).transpose(1, 2))
    return (out.detach(),) + torch.autograd.grad(out, leaves, do)


def _ds_noise(q, k, v, do, scale, lse):
    """Float32 rounding noise of the backward's dS = P (dP - delta) carried into dq and dk: dP = dO^T v and delta =
    rowsum(dO * O) are float32 sums over C whose difference is ~0 where P is ~1, and no kernel that does not sum in
    plain PyTorch's order cancels them exactly (at V = 1, dq = dk = 0, which plain PyTorch's softmax backward
    returns exactly). Both are bounded by R = max_i |dO_i| max_j |v_j| (norms over C), so dS_ij carries noise of
    about u log2(2C) R P_ij (u = 2^-24), and dq_i = scale sum_j dS_ij k_j about that times max|k| times
    sqrt(sum_j P_ij^2) (independent roundings; 1 at V = 1, small where the softmax is spread), with
    sum_j P_ij^2 = exp(lse(2 scale S) - 2 lse(scale S)) (``lse``: the float64 reference's lse(scale S); one more
    float64 forward gives the other). dk_j sums a column of dS against q: the same bound with max|q| (a column of P
    sums to 1 at V = 1)."""
    q64, k64, v64 = (t.detach().double() for t in (q, k, v))
    r = do.double().norm(dim=1).max().item() * v64.norm(dim=1).max().item()
    spread = torch.exp(0.5 * (ref._fwd(q64, k64, v64, 2 * scale)[1] - 2 * lse.double()))
    per_ds = 2.0 ** -24 * math.log2(2 * q.shape[1]) * r * abs(scale) * spread.max().item()
    return {"dq": per_ds * k64.abs().max().item(), "dk": per_ds * q64.abs().max().item()}


def _check_against_plain(got, q, k, v, do, scale):
    """Each of out, dq, dk, dv: max error vs float64 at most 2x plain PyTorch's + 1e-5 * max(|reference|, 1). Where
    the exact dq or dk is zero to within the float32 noise of dS (:func:`_ds_noise`; V = 1), plain PyTorch's
    error is exactly 0 and the rule says nothing: that noise is allowed there, and only there."""
    want = _reference64(q, k, v, do, scale)
    plain = _plain_torch(q, k, v, do, scale)
    noise = _ds_noise(q, k, v, do, scale, want[1])
    for name, g, p, w in zip(("out", "dq", "dk", "dv"), got, plain, (want[0],) + want[2:]):
        assert torch.isfinite(g).all(), name
        e, ep = _max_err(g, w), _max_err(p, w)
        zero = w.abs().max().item() <= noise.get(name, 0.0)
        tol = 2 * ep + 1e-5 * max(w.abs().max().item(), 1.0) + (noise[name] if zero else 0.0)
        assert e <= tol, f"{name}: error {e:.3g} vs plain torch {ep:.3g} (slack {tol - 2 * ep:.3g})"


GPU_DTYPES = [torch.float32, torch.bfloat16, torch.float16]


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", GPU_DTYPES, ids=str)
@pytest.mark.parametrize("C", [256, 512, 1024])
@pytest.mark.parametrize("V", [1, 37, 3889, 6890])
def test_gpu_flash_error_at_most_twice_plain_torch(V, C, dtype):
    B = 2 if V < 1000 else 1
    q, k, v, do = _inputs(B, C, C, V, dtype)
    out, lse = _flash.flash_forward(q, k, v, 1.0)
    grads = _flash.flash_backward(do, q, k, v, out, lse, 1.0)
    _check_against_plain((out,) + grads, q, k, v, do, 1.0)


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", GPU_DTYPES, ids=str)
@pytest.mark.parametrize("C", [256, 512, 1024])
def test_gpu_public_op_error_at_most_twice_plain_torch(C, dtype):
    q, k, v, do = _inputs(2, C, C, 3889, dtype)
    leaves = [t.clone().requires_grad_() for t in (q, k, v)]
    out = ak.vertex_attention(*leaves, backend="triton")
    grads = torch.autograd.grad(out, leaves, do)
    _check_against_plain((out,) + grads, q, k, v, do, 1.0)


def test_cudnn_refusal_falls_back_to_our_kernels_once(monkeypatch):
    """When cuDNN raises for a shape, that shape runs our flash forward / chunked backward from then on, with one
    warning each."""
    import warnings
    q, k, v, do = _inputs(1, 16, 16, 37, torch.float32, device="cpu")
    calls = []

    def refuse(*args):
        calls.append(1)
        raise RuntimeError("cuDNN Frontend error: No valid execution plans built.")
    monkeypatch.setattr(heuristics, "forward_algorithm", lambda *a: "cudnn")
    monkeypatch.setattr(tri_attn, "_cudnn_forward", refuse)
    monkeypatch.setattr(tri_attn, "_cudnn_backward", refuse)
    monkeypatch.setattr(tri_attn, "_CUDNN_REFUSED", set())
    monkeypatch.setattr(tri_attn, "_CUDNN_REFUSED_BWD", set())
    with pytest.warns(UserWarning, match="cuDNN refused the forward"):
        out, lse = tri_attn._fwd(q, k, v, 1.0)
    want_out, want_lse = _flash.flash_forward(q, k, v, 1.0)
    torch.testing.assert_close(out, want_out)
    torch.testing.assert_close(lse, want_lse)
    with pytest.warns(UserWarning, match="cuDNN refused the backward"):
        grads = tri_attn._bwd(do, q, k, v, out, lse, 1.0)
    for g, w in zip(grads, _chunked.chunked_backward(do, q, k, v, out, lse, 1.0)):
        torch.testing.assert_close(g, w)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tri_attn._fwd(q, k, v, 1.0)          # remembered: no second attempt, no second warning
        tri_attn._bwd(do, q, k, v, out, lse, 1.0)
    assert len(calls) == 2


def _check_op_quietly(q, k, v, do):
    """The triton op's output and gradients by the 2x rule, with any warning (a cuDNN refusal) an error."""
    import warnings
    leaves = [t.clone().requires_grad_() for t in (q, k, v)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = ak.vertex_attention(*leaves, backend="triton")
        grads = torch.autograd.grad(out, leaves, do)
    _check_against_plain((out,) + grads, q, k, v, do, 1.0)


@pytest.mark.gpu
def test_gpu_one_vertex_skips_cudnn():
    """V = 1 at C = 256 in half precision runs the flash forward: cuDNN's frontend refuses s_q = s_kv = 1 (H200,
    torch 2.11), and a refusal would warn. The op by the 2x rule, with no warning."""
    q, k, v, do = _inputs(2, 256, 256, 1, torch.bfloat16)
    assert heuristics.forward_algorithm(256, 256, 1, torch.bfloat16, q.device) == "flash"
    assert heuristics.forward_algorithm(256, 256, 2, torch.bfloat16, q.device) == "cudnn"
    _check_op_quietly(q, k, v, do)


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16], ids=str)
@pytest.mark.parametrize("V", [37, 6890])
def test_gpu_cudnn_forward_and_its_lse(V, dtype):
    """C <= 256 in half precision goes to cuDNN, forward and backward: the forward's log-sum-exp (natural log, which
    every backward consumes) against float64; cuDNN's backward on our flash forward's lse (the contract) against
    float64 by the 2x rule; the op's output and gradients by the 2x rule, with no refusal warning."""
    q, k, v, do = _inputs(2, 256, 256, V, dtype)
    assert heuristics.forward_algorithm(256, 256, V, dtype, q.device) == "cudnn"
    out, lse = tri_attn._cudnn_forward(q, k, v, 1.0)
    want = _reference64(q, k, v, do, 1.0)
    # out is the (B, C, V) view of cuDNN's (B, 1, V, C) result: channels-last (see _from_heads)
    assert out.shape == q.shape and out.transpose(1, 2).is_contiguous()
    assert lse.shape == (2, V) and lse.dtype == torch.float32
    assert _max_err(lse, want[1]) <= 1e-2 * max(1.0, want[1].abs().max().item())
    f_out, f_lse = _flash.flash_forward(q, k, v, 1.0)
    _check_against_plain((f_out,) + tri_attn._cudnn_backward(do, q, k, v, f_out, f_lse, 1.0), q, k, v, do, 1.0)
    _check_op_quietly(q, k, v, do)


@pytest.mark.gpu
def test_gpu_tf32_follows_torch_flag():
    """float32 runs as true float32 by default and as TF32 once torch's flag allows it: the TF32 error is orders of
    magnitude above the float32 one. The flash TF32 forward is not held to 2x plain TF32: measured on the H100
    (C = 1024, V = 6890, B = 6) its error was 3.4x that of cuBLAS TF32 (0.0060 vs 0.0018), which is why the op
    sends float32 to the chunked (cuBLAS) algorithm; the public op is held to the 2x rule."""
    q, k, v, do = _inputs(1, 1024, 1024, 3889, torch.float32)
    want = _reference64(q, k, v, do, 1.0)[0]
    assert not torch.backends.cuda.matmul.allow_tf32 and _flash.precision(torch.float32) == "ieee"
    e_ieee = _max_err(_flash.flash_forward(q, k, v, 1.0)[0], want)
    with matmul_tf32(True):
        assert _flash.precision(torch.float32) == "tf32"
        e_tf32 = _max_err(_flash.flash_forward(q, k, v, 1.0)[0], want)
        assert e_tf32 > 10 * e_ieee
        leaves = [t.clone().requires_grad_() for t in (q, k, v)]
        out = ak.vertex_attention(*leaves, backend="triton")
        grads = torch.autograd.grad(out, leaves, do)
        _check_against_plain((out,) + grads, q, k, v, do, 1.0)


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32], ids=str)
def test_gpu_large_logits_no_nan(dtype):
    q, k, v, do = _inputs(1, 1024, 1024, 3889, dtype, logit_std=150.0)
    out, lse = _flash.flash_forward(q, k, v, 1.0)
    grads = _flash.flash_backward(do, q, k, v, out, lse, 1.0)
    assert lse.abs().max() > 100
    for t in (out, lse) + grads:
        assert torch.isfinite(t).all()
    _check_against_plain((out,) + grads, q, k, v, do, 1.0)


@pytest.mark.gpu
@pytest.mark.parametrize("C", [256, 1024])
def test_gpu_long_sequence_memory_bound(C):
    """V = 27,554, B = 2: besides inputs, outputs, gradients and the O(B*V) statistics, the flash launchers allocate
    only the aligned copies of their inputs (V % 16 != 0 here); the public op adds at most that or the chunked
    algorithm's documented workspace. Plain PyTorch would need 2 x B x V^2 x 2 bytes = 6 GB for P alone."""
    B, V = 2, 27554
    q, k, v, do = _inputs(B, C, C, V, torch.bfloat16)
    one = q.numel() * q.element_size()
    stats = 2 * B * V * 4                                       # lse and delta
    outputs = 4 * one                                           # out, dq, dk, dv
    # The caching allocator counts a large block whole when the rest of its 2 MiB-rounded segment is <= 1 MiB (at
    # C = 1024 each of the ~8 live 108 MiB blocks counts 0.3-0.4 MiB more than requested): 8 MiB, as in
    # test_attention_chunked.py.
    slack = 8 * 2**20
    # Tune first: the autotuner's benchmarking allocates an L2-flush buffer that is no part of the op's memory.
    out, lse = _flash.flash_forward(q, k, v, 1.0)
    _flash.flash_backward(do, q, k, v, out, lse, 1.0)
    del out, lse
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    base = torch.cuda.memory_allocated()
    out, lse = _flash.flash_forward(q, k, v, 1.0)
    grads = _flash.flash_backward(do, q, k, v, out, lse, 1.0)
    torch.cuda.synchronize()
    assert torch.cuda.max_memory_allocated() - base <= outputs + stats + 4 * one + slack  # + copies of q, k, v, dO
    assert all(torch.isfinite(t).all() for t in (out,) + grads)
    del out, lse, grads
    leaves = [t.clone().requires_grad_() for t in (q, k, v)]
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    base = torch.cuda.memory_allocated()
    out = ak.vertex_attention(*leaves, backend="triton")
    torch.autograd.grad(out, leaves, do)
    torch.cuda.synchronize()
    workspace = max(4 * one, *(heuristics.workspace_bytes(B, C, C, V, torch.bfloat16, backward=bw) for bw in (0, 1)))
    if heuristics.forward_algorithm(C, C, V, torch.bfloat16, q.device) == "cudnn":
        workspace = max(workspace, tri_attn.cudnn_backward_bytes(B, C, V, torch.bfloat16))
    assert torch.cuda.max_memory_allocated() - base <= outputs + stats + workspace + slack


@pytest.mark.skipif(not _INTERPRET, reason="only the CPU interpreter declines bfloat16")
def test_auto_sends_bfloat16_cpu_to_the_reference():
    q = torch.randn(1, 16, 9, dtype=torch.bfloat16)
    assert "bfloat16 under TRITON_INTERPRET" in (tri_attn.supports(q, q, q) or "")
    out = ak.vertex_attention(q, q, q)
    ref = ak.vertex_attention(q, q, q, backend="reference")
    torch.testing.assert_close(out, ref)
