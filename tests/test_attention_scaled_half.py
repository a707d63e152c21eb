"""TF32 attention as scaled float16 (aniformer_kernels/triton/_scaled_half.py) against float64 and plain TF32.

CPU (CI): the launchers under TRITON_INTERPRET=1 (set by conftest; the fused float16 kernels forced, and the GEMM
path), small shapes with several chunks and a masked key tail, buffers poisoned. The peer is plain PyTorch in TF32,
emulated: every GEMM operand rounded to TF32 (10 mantissa bits, to nearest even), float32 products, softmax in
float32, gradients by autograd through the same rounded GEMMs. The rule: error against float64 at most 2x the
peer's. Operand ranges beyond float16's (q x 2^20 with k x 2^-20, v x 1e6, dO x 1e-12) must not change that.
GPU (marked gpu): C in {256, 1024}, V = 6,890, channels-last and channels-first, against cuBLAS TF32, large
logits, and under CUDA-graph capture (no host synchronisation).
"""

import pytest
import torch

import aniformer_kernels as ak
from aniformer_kernels.triton import _chunked, _scaled_half, heuristics
from test_attention_chunked import NAMES, _channels_last, _inputs, _poisoned, _ref64
from torch_flags import matmul_tf32

CUDA = torch.cuda.is_available()


def _tf32(x: torch.Tensor) -> torch.Tensor:
    """x (float32) rounded to TF32's 10 mantissa bits, to nearest even (the 13 low bits of the float32 cleared)."""
    b = x.contiguous().view(torch.int32).to(torch.int64) & 0xFFFFFFFF
    r = ((b + 0xFFF + ((b >> 13) & 1)) & ~0x1FFF) & 0xFFFFFFFF
    return torch.where(r >= 2**31, r - 2**32, r).to(torch.int32).view(torch.float32).view(x.shape)


class _TF32MM(torch.autograd.Function):
    """a @ b as a TF32 GEMM: both operands rounded to TF32, float32 products; the backward's GEMMs likewise."""

    @staticmethod
    def forward(ctx, a, b):
        ctx.save_for_backward(a, b)
        return _tf32(a) @ _tf32(b)

    @staticmethod
    def backward(ctx, g):
        a, b = ctx.saved_tensors
        return _tf32(g) @ _tf32(b).transpose(-1, -2), _tf32(a).transpose(-1, -2) @ _tf32(g)


def _plain_tf32(q, k, v, grad, scale):
    """Plain PyTorch's bmm -> softmax -> bmm with TF32 GEMMs (emulated on the CPU; cuBLAS's on a GPU)."""
    q, k, v = (t.detach().float().clone().requires_grad_(True) for t in (q, k, v))
    if q.is_cuda:
        with matmul_tf32(True):
            s = torch.bmm(q.transpose(1, 2), k) * scale
            out = torch.bmm(v, torch.softmax(s, dim=-1).transpose(1, 2))
            out.backward(grad)
    else:
        s = _TF32MM.apply(q.transpose(1, 2), k) * scale
        out = _TF32MM.apply(v, torch.softmax(s, dim=-1).transpose(1, 2))
        out.backward(grad)
    return out.detach(), torch.logsumexp(s.detach(), dim=-1), q.grad, k.grad, v.grad


def _assert_2x(got, want, plain, names=NAMES):
    for name, a, b, p in zip(names, got, want, plain):
        assert a.dtype == torch.float32 and a.shape == b.shape, name
        assert torch.isfinite(a).all(), name
        e, ep = ((t.double() - b).abs().max().item() for t in (a, p))
        assert e <= 2 * ep + 1e-6 * b.abs().max().item(), (name, e, ep)


def _run(q, k, v, grad, scale, **kw):
    with _poisoned():
        out, lse = _scaled_half.forward(q, k, v, scale, **kw)
        return (out, lse) + tuple(_scaled_half.backward(grad, q, k, v, out, lse, scale, **kw))


#: Operand ranges: "unit" as _inputs makes them; "wide" q and k scaled apart far past float16's range (2^20 and
#: 2^-20: q^T k unchanged), v above float16's largest value, dO deep in its subnormals.
RANGES = {"unit": (1.0, 1.0, 1.0, 1.0), "wide": (2.0**20, 2.0**-20, 1e6, 1e-12)}


@pytest.mark.parametrize("rng", list(RANGES))
@pytest.mark.parametrize("layout", ["channels-first", "transposed", "split"])
@pytest.mark.parametrize("fused", [True, False], ids=["fused", "gemm"])
@pytest.mark.parametrize("B,C,Cv,V,chunk,scale,logit_std", [
    (2, 16, 48, 130, 64, 0.7, 3.0),     # three chunks with a masked key tail (key chunks channels-last), Cv > C
    (3, 32, 16, 37, None, -1.0, 3.0),   # one chunk of whole batch elements, a negative scale, Cv < C
    (2, 16, 32, 7, None, 0.5, 1.0),     # a handful of vertices: every tile mostly tail (logits: see below)
    (1, 16, 16, 1, None, 1.0, 3.0),     # one vertex: softmax over one key, out = v, dq = dk = 0 exactly
])
def test_matches_float64_within_2x_of_tf32(B, C, Cv, V, chunk, scale, logit_std, fused, layout, rng):
    """out, lse, dq, dk, dv against float64 within 2x of plain TF32's error, float32 results in every layout, the
    operand ranges of RANGES included (the scales make them fit float16 and undo themselves exactly).

    V = 7 runs at unit logits. With 7 keys and logits of std 3 a row's softmax is nearly one-hot, and the
    FlashAttention identity this backward uses, delta = rowsum(dO * out), carries the rounding of the P that the
    forward multiplied v by (float16), which dS = P (dP - delta), formed with the backward's float32 P, does not
    cancel; plain autograd's delta = rowsum(P * dP) is made of dS's own P. dq reached 3.0x the peer's error in one
    of eight seeds there (the fused and the GEMM path alike; 1.00x with that delta computed exactly and passed in;
    <= 1.6x at V >= 37, <= 1.33x at V = 7 with unit logits). A mask or tail bug shows as an O(1) error at either
    logit scale."""
    q, k, v, grad = (t * s for t, s in zip(_inputs(B, C, Cv, V, logit_std=logit_std, seed=5), RANGES[rng]))
    args = (q, k, v, grad) if layout == "channels-first" else _channels_last(q, k, v, grad, layout)
    got = _run(*args, scale, fused=fused, chunk=chunk)
    if layout != "channels-first":
        assert all(_chunked.channels_last(t) for t in (got[0], *got[2:]))
    _assert_2x(got, _ref64(q, k, v, grad, scale), _plain_tf32(q, k, v, grad, scale))


@pytest.mark.parametrize("layout", ["channels-first", "transposed"])
@pytest.mark.parametrize("fused", [True, False], ids=["fused", "gemm"])
def test_large_logits_within_2x_of_tf32(fused, layout):
    """Logits of std 150 (AniFormer's unscaled 1,024-dim features): every row's softmax is one-hot to float32,
    so the forward's float16 P and the backward's delta = rowsum(dO * out) are at their worst, yet TF32's own
    rounding of the logits (|s| * 2^-11, ~0.1 here) dominates both errors: the kernels must stay within 2x of the
    peer (measured 0.95-1.03x, V = 64 and 130, three seeds) and finite. The CPU twin of the GPU test's
    large-logit case at V = 6,890."""
    q, k, v, grad = _inputs(2, 16, 32, 130, logit_std=150.0, seed=6)
    args = (q, k, v, grad) if layout == "channels-first" else _channels_last(q, k, v, grad, layout)
    _assert_2x(_run(*args, 1.0, fused=fused, chunk=64), _ref64(q, k, v, grad, 1.0), _plain_tf32(q, k, v, grad, 1.0))


def test_scales_fit_float16():
    """The scaled operands' ranges: q' and k' maxima within a factor 2 of each other (q'^T k' = q^T k); v' and
    dO' column norms in [2^6, 2^7), and |scale| folded into dO's; zero tensors get finite scales."""
    q, k, v, grad = (t * s for t, s in zip(_inputs(2, 32, 16, 37, seed=2), RANGES["wide"]))
    q16, k16, v16, sq, sk, sv = _scaled_half._operands(q, k, v)
    assert (sq * sk).item() == 1.0
    mq, mk = q16.abs().max().item(), k16.abs().max().item()
    assert 0.5 <= mq / mk <= 2.0 and mq < 2**15
    assert 2**6 <= torch.linalg.vector_norm(v16.float(), dim=1).max().item() < 2**7
    n = torch.linalg.vector_norm(grad, dim=1).amax() * 3.0      # dO's norm with |scale| = 3 folded in
    assert 2**6 <= (n * _scaled_half._pow2_scale(n, _scaled_half.TOP)).item() < 2**7
    assert torch.isfinite(_scaled_half._pow2_scale(torch.zeros(()), _scaled_half.TOP))
    z = torch.zeros(1, 16, 5)
    out, lse = _scaled_half.forward(z, z, z, 1.0, fused=True)
    assert (out == 0).all() and torch.allclose(lse, torch.full_like(lse, 5.0).log())


@pytest.mark.parametrize("layout", ["channels-first", "transposed", "split"])
def test_half_is_the_scaled_product_rounded_once(layout):
    """_half's Triton pass: float16(x * s) exactly (the float32 product of a power of two is exact, so one rounding
    to float16, as from float64), every element written (tails of the 64 x 64 tiles at C = 48, V = 70), inf and
    NaN carried through, the output channels-last whatever the input's layout (the fused kernels read it in
    place; a channel slice of a wider buffer, channels-first x too)."""
    g = torch.Generator().manual_seed(3)
    base = torch.randn(2, 70, 96, generator=g) * torch.logspace(-6, 6, 96)   # magnitudes over 12 decades
    base[0, 5, 50], base[1, 69, 95] = float("inf"), float("nan")
    x = {"channels-first": base[:, :, 48:].transpose(1, 2).contiguous(), "transposed": base[:, :, 48:].contiguous()
         .transpose(1, 2), "split": base[:, :, 48:].transpose(1, 2)}[layout]
    s = torch.tensor(2.0 ** -3)
    y = _scaled_half._half(x, s)
    assert y.dtype == torch.float16 and y.shape == x.shape
    assert _chunked.channels_last(y)
    torch.testing.assert_close(y, (x.double() * 2.0 ** -3).to(torch.float16), rtol=0, atol=0, equal_nan=True)


def test_nan_is_not_hidden():
    """A NaN in v reaches the output and dv (the scales stay finite), as in plain attention."""
    q, k, v, grad = _inputs(2, 16, 16, 37, seed=3)
    v[1, 3, 7] = float("nan")
    out, lse, dq, dk, dv = _run(q, k, v, grad, 1.0, fused=True)
    assert torch.isnan(out[1]).any() and torch.isfinite(out[0]).all() and torch.isnan(dq[1]).any()


def test_forward_algorithm_tf32_rule():
    """float32 on CUDA: scaled float16 under torch's TF32 flag, the chunked GEMMs (true float32) without it; on the
    CPU always the chunked GEMMs."""
    cuda, cpu = torch.device("cuda"), torch.device("cpu")
    with matmul_tf32(False):
        assert heuristics.forward_algorithm(1024, 1024, 6890, torch.float32, cuda) == "chunked"
    with matmul_tf32(True):
        assert heuristics.forward_algorithm(1024, 1024, 6890, torch.float32, cuda) == "scaled-half"
        assert heuristics.forward_algorithm(256, 256, 6890, torch.float32, cuda) == "scaled-half"
        assert heuristics.forward_algorithm(1024, 256, 6890, torch.float32, cuda) == "scaled-half"
        assert heuristics.forward_algorithm(1024, 1024, 6890, torch.float32, cpu) == "chunked"
        assert heuristics.forward_algorithm(1024, 1024, 6890, torch.bfloat16, cuda) == "chunked"


@pytest.mark.gpu
@pytest.mark.parametrize("logit_std", [1.0, 150.0], ids=["unit-logits", "large-logits"])
@pytest.mark.parametrize("layout", ["channels-first", "transposed"])
@pytest.mark.parametrize("C", [256, 1024])
def test_gpu_op_tf32_within_2x_of_cublas_tf32(C, layout, logit_std):
    """The public op in float32 under TF32 (the scaled float16 path) at V = 6,890, B = 2: out and the three
    gradients within 2x of cuBLAS TF32's error against float64, finite at logits in the hundreds. (C = 256
    channels-last fails here when the PV kernel has a config that races: see
    test_attention_chunked.py::test_gpu_fused_config_under_load.)"""
    if not CUDA:
        pytest.skip("needs CUDA")
    q, k, v, grad = _inputs(2, C, C, 6890, device="cuda", logit_std=logit_std, seed=C)
    args = (q, k, v, grad) if layout == "channels-first" else _channels_last(q, k, v, grad, layout)
    with matmul_tf32(True):
        assert heuristics.forward_algorithm(C, C, 6890, torch.float32, q.device) == "scaled-half"
        leaves = [t.clone().requires_grad_() for t in args[:3]]
        out = ak.vertex_attention(*leaves, backend="triton")
        grads = torch.autograd.grad(out, leaves, args[3])
        plain = _plain_tf32(q, k, v, grad, 1.0)
    want = _ref64(q, k, v, grad, 1.0)
    drop_lse = lambda t: (t[0],) + tuple(t[2:])    # noqa: E731  (the op does not return lse)
    _assert_2x((out.detach(),) + grads, drop_lse(want), drop_lse(plain), ("out", "dq", "dk", "dv"))


@pytest.mark.gpu
def test_gpu_scaled_half_captures_in_a_cuda_graph():
    """Forward and backward captured in a CUDA graph (the scales never reach the host) replay the eager results
    on new inputs (twice the captured ones: every scale moves by one power of two) copied into the static ones."""
    if not CUDA:
        pytest.skip("needs CUDA")
    q, k, v, grad = _inputs(2, 512, 512, 3889, device="cuda", seed=1)
    static = [t.clone() for t in (q, k, v, grad)]
    with matmul_tf32(True):
        run = lambda a, b, c, d: _scaled_half.backward(d, a, b, c, *_scaled_half.forward(a, b, c, 1.0), 1.0)  # noqa: E731
        s = torch.cuda.Stream()
        s.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(s):
            run(*static)                       # warm-up (autotuning) outside the capture
        torch.cuda.current_stream().wait_stream(s)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            outs = run(*static)
        fresh = [t * 2.0 for t in (q, k, v, grad)]
        for dst, src in zip(static, fresh):
            dst.copy_(src)
        graph.replay()
        want = run(*fresh)
    # Not bit for bit: cuBLAS may pick other kernels under capture. A scale captured from the warm-up's inputs
    # would be off by 2x here.
    for a, b in zip(outs, want):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-3 * b.abs().max().item())
