"""``pointwise_conv`` / ``Conv1x1``: the 1x1 conv the model uses, a channels-last GEMM on CUDA from 512 channels.

Both code paths against ``F.conv1d`` in float64 on the CPU (the GEMM path forced), the module's state dict equal to
``nn.Conv1d``'s, and on the GPU the dispatch rule and the 2x rule against cuDNN's conv1d in each dtype.
"""

import pytest
import torch
import torch.nn.functional as F
from torch import nn

import aniformer_kernels as ak
from aniformer_kernels import functional
from torch_flags import matmul_tf32

DTYPES = [torch.float32, torch.bfloat16, torch.float16]


@pytest.mark.parametrize("gemm", [False, True])
@pytest.mark.parametrize("V", [1, 7, 37])
def test_matches_conv1d(V, gemm, monkeypatch):
    monkeypatch.setattr(functional, "_pointwise_as_gemm", lambda x, w: gemm)
    g = torch.Generator().manual_seed(V)
    x = torch.randn(3, 24, V, generator=g, dtype=torch.float64)[:, ::2]       # strided input too
    w, b = torch.randn(5, 12, 1, generator=g, dtype=torch.float64), torch.randn(5, generator=g, dtype=torch.float64)
    for weight in (w, w[..., 0]):
        out = ak.pointwise_conv(x, weight, b)
        assert out.is_contiguous() and out.shape == (3, 5, V)
        torch.testing.assert_close(out, F.conv1d(x, w, b), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(ak.pointwise_conv(x, w), F.conv1d(x, w), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("gemm", [False, True])
def test_channels_last_layout(gemm, monkeypatch):
    """The GEMM path keeps a channels-last x channels-last (no copy in or out); values equal conv1d's."""
    monkeypatch.setattr(functional, "_pointwise_as_gemm", lambda x, w: gemm)
    g = torch.Generator().manual_seed(1)
    x = ak.to_channels_last(torch.randn(3, 12, 7, generator=g, dtype=torch.float64))
    assert ak.is_channels_last(x) and ak.to_channels_last(x) is x
    w, b = torch.randn(5, 12, generator=g, dtype=torch.float64), torch.randn(5, generator=g, dtype=torch.float64)
    out = ak.pointwise_conv(x, w, b)
    assert ak.is_channels_last(out) == gemm
    torch.testing.assert_close(out, F.conv1d(x, w[..., None], b), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("shape,want", [((2, 4, 5), True), ((1, 4, 5), True), ((2, 1, 5), False),
                                        ((2, 4, 1), False)])
def test_is_channels_last(shape, want):
    B, C, V = shape
    x = torch.randn(B, V, C).transpose(1, 2)
    assert ak.is_channels_last(x) == want
    assert not ak.is_channels_last(torch.randn(B, V, 2 * C).transpose(1, 2)[:, :C])    # not dense: a view
    y = ak.to_channels_last(torch.randn(shape))
    assert y.shape == shape and (ak.is_channels_last(y) or not want)


def test_gradients_through_the_gemm_path(monkeypatch):
    monkeypatch.setattr(functional, "_pointwise_as_gemm", lambda x, w: True)
    x = torch.randn(2, 6, 9, dtype=torch.float64, requires_grad=True)
    w = torch.randn(4, 6, 1, dtype=torch.float64, requires_grad=True)
    b = torch.randn(4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(ak.pointwise_conv, (x, w, b))


@pytest.mark.parametrize("bias", [True, False])
@pytest.mark.parametrize("layout", ["channels-first", "channels-last"])
@pytest.mark.parametrize("gemm", [False, True])
def test_split_matches_split_of_the_conv_and_its_gradients(gemm, layout, bias, monkeypatch):
    """pointwise_conv_split: the blocks equal pointwise_conv(...).split(...) and its gradients those of autograd
    through split (float64, exact up to rounding), x's gradient in x's layout; gradcheck; an unused block (its
    gradient undefined) is skipped."""
    monkeypatch.setattr(functional, "_pointwise_as_gemm", lambda x, w: gemm)
    g = torch.Generator().manual_seed(3)
    x0 = torch.randn(2, 6, 7, generator=g, dtype=torch.float64)
    x0 = ak.to_channels_last(x0) if layout == "channels-last" else x0
    w0 = torch.randn(9, 6, generator=g, dtype=torch.float64)
    b0 = torch.randn(9, generator=g, dtype=torch.float64) if bias else None
    sizes = (4, 2, 3)
    grads = [torch.randn(2, n, 7, generator=g, dtype=torch.float64) for n in sizes]
    results = []
    for split in (True, False):
        x, w = x0.clone().requires_grad_(), w0.clone().requires_grad_()
        b = b0.clone().requires_grad_() if bias else None
        outs = ak.pointwise_conv_split(x, w, b, sizes) if split else ak.pointwise_conv(x, w, b).split(sizes, 1)
        torch.autograd.backward(outs, grads)
        results.append((outs, x.grad, w.grad, b.grad if bias else None))
        if split:
            assert [o.shape[1] for o in outs] == list(sizes)
            assert ak.is_channels_last(x.grad) == (layout == "channels-last")
    (o1, *g1), (o2, *g2) = results
    for a, c in zip(o1, o2):
        torch.testing.assert_close(a, c, rtol=1e-12, atol=1e-12)
    for a, c in zip(g1, g2):
        if a is not None or c is not None:
            torch.testing.assert_close(a, c, rtol=1e-12, atol=1e-12)
    x, w = x0.clone().requires_grad_(), w0.clone().requires_grad_()
    b = b0.clone().requires_grad_() if bias else None
    torch.autograd.gradcheck(lambda x, w, *b: ak.pointwise_conv_split(x, w, b[0] if b else None, sizes),
                             (x, w) + ((b,) if bias else ()))
    first, _, _ = ak.pointwise_conv_split(x, w, b, sizes)      # the other blocks unused: undefined gradients
    (first * grads[0]).sum().backward()
    torch.testing.assert_close(w.grad[4:], torch.zeros_like(w.grad[4:]))
    torch.testing.assert_close(x.grad, torch.einsum("bov,oc->bcv", grads[0], w0[:4]), rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="sizes"):
        ak.pointwise_conv_split(x, w, b, (4, 4))


def test_split_under_autocast_returns_gradients_in_the_inputs_dtypes():
    """bf16 autocast with float32 x and weight: the blocks come out bf16, the gradients float32 (as through F.linear),
    and equal autograd through split to bf16 rounding."""
    g = torch.Generator().manual_seed(4)
    x0, w0, b0 = torch.randn(2, 8, 5, generator=g), torch.randn(6, 8, generator=g), torch.randn(6, generator=g)
    grads = [torch.randn(2, 3, 5, generator=g) for _ in range(2)]
    results = []
    for split in (True, False):
        x, w, b = (t.clone().requires_grad_() for t in (x0, w0, b0))
        with torch.autocast("cpu", dtype=torch.bfloat16):
            outs = ak.pointwise_conv_split(x, w, b, (3, 3)) if split else ak.pointwise_conv(x, w, b).split(3, 1)
        assert all(o.dtype == torch.bfloat16 for o in outs)
        torch.autograd.backward(outs, [t.bfloat16() for t in grads])
        assert x.grad.dtype == w.grad.dtype == b.grad.dtype == torch.float32
        results.append((x.grad, w.grad, b.grad))
    for a, c in zip(*results):
        torch.testing.assert_close(a, c, rtol=2e-2, atol=2e-2 * c.abs().max().item())


def test_module_is_a_conv1d_with_the_same_state():
    ref = nn.Conv1d(8, 16, 1)
    mod = ak.Conv1x1(8, 16)
    assert isinstance(mod, nn.Conv1d) and mod.state_dict().keys() == ref.state_dict().keys()
    mod.load_state_dict(ref.state_dict())
    x = torch.randn(2, 8, 11)
    torch.testing.assert_close(mod(x), ref(x))


def test_rule_on_cpu():
    assert not functional._pointwise_as_gemm(torch.empty(1, 512, 3), torch.empty(512, 512))   # CPU: conv1d
    x = ak.to_channels_last(torch.empty(1, 512, 3))
    assert not functional._pointwise_as_gemm(x, torch.empty(512, 512))


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16], ids=str)
def test_gpu_channels_last_is_a_gemm_at_any_width(dtype):
    """Channels-last x: the GEMM path from the smallest widths (no copies to amortise), output channels-last."""
    x = ak.to_channels_last(torch.randn(2, 64, 37, device="cuda", dtype=dtype))
    w = torch.randn(3, 64, device="cuda", dtype=dtype)
    assert functional._pointwise_as_gemm(x, w)
    out = ak.pointwise_conv(x, w)
    assert ak.is_channels_last(out)
    want = F.conv1d(x.double(), w.double()[..., None])
    e, ep = ((t.double() - want).abs().max().item() for t in (out, F.conv1d(x, w[..., None])))
    assert e <= 2 * ep + 1e-6, (e, ep)


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("C,V", [(512, 6890), (1024, 37), (256, 6890)])
def test_gpu_error_at_most_twice_conv1d(C, V, dtype):
    g = torch.Generator().manual_seed(C + V)
    x = torch.randn(6, C, V, generator=g).cuda().to(dtype)
    w, b = (torch.randn(C, C, 1, generator=g) / C ** 0.5).cuda().to(dtype), torch.randn(C, generator=g).cuda().to(dtype)
    assert functional._pointwise_as_gemm(x, w[..., 0]) == (C >= 512 and dtype != torch.float32)
    want = F.conv1d(x.double(), w.double(), b.double())
    got, plain = ak.pointwise_conv(x, w, b), F.conv1d(x, w, b)
    if dtype == torch.float32:
        with matmul_tf32(True):     # TF32 matmuls allowed: the GEMM path, held to TF32 conv1d
            assert functional._pointwise_as_gemm(x, w[..., 0]) == (C >= 512)
            got = ak.pointwise_conv(x, w, b)
    assert got.dtype == dtype and got.is_contiguous()
    e, ep = ((t.double() - want).abs().max().item() for t in (got, plain))
    assert e <= 2 * ep + 1e-6, (e, ep)
