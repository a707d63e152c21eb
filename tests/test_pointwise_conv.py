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
from aniformer_kernels.layout import is_channels_last, pointwise_conv_split, to_channels_first, to_channels_last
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
    x = to_channels_last(torch.randn(3, 12, 7, generator=g, dtype=torch.float64))
    assert is_channels_last(x) and to_channels_last(x) is x
    w, b = torch.randn(5, 12, generator=g, dtype=torch.float64), torch.randn(5, generator=g, dtype=torch.float64)
    out = ak.pointwise_conv(x, w, b)
    assert is_channels_last(out) == gemm
    torch.testing.assert_close(out, F.conv1d(x, w[..., None], b), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("shape,want", [((2, 4, 5), True), ((1, 4, 5), True), ((2, 1, 5), False),
                                        ((2, 4, 1), False)])
def test_is_channels_last(shape, want):
    B, C, V = shape
    x = torch.randn(B, V, C).transpose(1, 2)
    assert is_channels_last(x) == want
    assert not is_channels_last(torch.randn(B, V, 2 * C).transpose(1, 2)[:, :C])    # not dense: a view
    y = to_channels_last(torch.randn(shape))
    assert y.shape == shape and (is_channels_last(y) or not want)


@pytest.mark.parametrize("shape", [(1, 1, 1), (2, 7, 37), (3, 80, 130)])
@pytest.mark.parametrize("source", ["channels-first", "channels-last", "strided"])
def test_relayout_copies_exactly_and_returns_gradients_in_the_input_layout(source, shape):
    """The tile-copy layout change (Triton interpreter here; the 1x1 convs' and modules' layout changes on CUDA):
    exact values in float64 in both directions, tile tails included, and the gradient back in the input's layout."""
    from aniformer_kernels.triton import _layout_copy
    B, C, V = shape
    base = torch.randn(B, V, 2 * C, dtype=torch.float64)
    x = {"channels-first": base[:, :, :C].permute(0, 2, 1).contiguous(),
         "channels-last": base[:, :, :C].contiguous().transpose(1, 2),
         "strided": base.transpose(1, 2)[:, ::2]}[source].requires_grad_()
    for channels_last in (True, False):
        y = _layout_copy.relayout(x, channels_last)
        assert torch.equal(y, x) and y.shape == shape
        assert (y.transpose(1, 2).is_contiguous() if channels_last else y.is_contiguous())
        g = torch.randn(B, C, V, dtype=torch.float64)
        g = g.transpose(1, 2).contiguous().transpose(1, 2) if not channels_last else g
        (dx,) = torch.autograd.grad(y, x, g)
        assert torch.equal(dx, g)
        if source == "channels-last" and C > 1 and V > 1:
            assert is_channels_last(dx)
        else:
            assert dx.is_contiguous()
    small = x[:1, :3, :5].detach().requires_grad_()     # numerical Jacobians: a few elements of the same strides
    assert torch.autograd.gradgradcheck(lambda t: _layout_copy.relayout(t, True), (small,))


def test_gradients_through_the_gemm_path(monkeypatch):
    monkeypatch.setattr(functional, "_pointwise_as_gemm", lambda x, w: True)
    x = torch.randn(2, 6, 9, dtype=torch.float64, requires_grad=True)
    w = torch.randn(4, 6, 1, dtype=torch.float64, requires_grad=True)
    b = torch.randn(4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(ak.pointwise_conv, (x, w, b))


@pytest.mark.parametrize("bias", [True, False])
@pytest.mark.parametrize("layouts", [("channels-last", "channels-last"), ("channels-last", "channels-first"),
                                     ("channels-first", "channels-last"), ("channels-first", "channels-first")])
@pytest.mark.parametrize("gemm", [False, True])
def test_residual_equals_conv_plus_residual_and_its_gradients(gemm, layouts, bias, monkeypatch):
    """``residual=r``: the value and every gradient (x, weight, bias, r) of conv1d(x) + r in float64, whichever
    layouts x and r have (both channels-last on the GEMM path: the add inside ``addmm``; the others an add after);
    the output keeps x's layout on the GEMM path; gradcheck through each path."""
    monkeypatch.setattr(functional, "_pointwise_as_gemm", lambda x, w: gemm)
    g = torch.Generator().manual_seed(len(layouts[0]) + 2 * bias + gemm)
    make = {"channels-last": to_channels_last, "channels-first": lambda t: t.contiguous()}
    x = make[layouts[0]](torch.randn(3, 6, 11, generator=g, dtype=torch.float64)).requires_grad_()
    r = make[layouts[1]](torch.randn(3, 4, 11, generator=g, dtype=torch.float64)).requires_grad_()
    w = torch.randn(4, 6, 1, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.randn(4, generator=g, dtype=torch.float64, requires_grad=True) if bias else None
    out = ak.pointwise_conv(x, w, b, residual=r)
    want = F.conv1d(x, w, b) + r
    torch.testing.assert_close(out, want, rtol=1e-12, atol=1e-12)
    if gemm:
        assert is_channels_last(out) == (layouts[0] == "channels-last")
    leaves = [t for t in (x, w, b, r) if t is not None]
    dy = torch.randn(out.shape, generator=g, dtype=torch.float64)
    for got, ref in zip(torch.autograd.grad(out, leaves, dy), torch.autograd.grad(want, leaves, dy)):
        torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-12)
    assert torch.autograd.gradcheck(lambda x, w, r: ak.pointwise_conv(x, w, b, residual=r), (x, w, r))


@pytest.mark.parametrize("bad, kwargs, err, match", [
    ("x", dict(x=torch.randn(6, 5)), ValueError, r"x must have shape \(B, Cin, V\)"),
    ("x", dict(x=torch.ones(2, 6, 5, dtype=torch.int32)), TypeError, "x must be a floating tensor"),
    ("x", dict(x=[[1.0]]), TypeError, "x must be a torch.Tensor"),
    ("weight", dict(weight=torch.randn(4, 7)), ValueError, "weight: input channel count Cin is 7 but must be 6"),
    ("weight", dict(weight=torch.randn(4, 6, 3)), ValueError, r"weight must have shape \(Cout, Cin\) or"),
    ("weight", dict(weight=torch.randn(4)), ValueError, r"weight must have shape \(Cout, Cin\) or"),
    ("bias", dict(bias=torch.randn(5)), ValueError, "bias: length is 5 but must be 4"),
    ("bias", dict(bias=torch.randn(4, 1)), ValueError, r"bias must have shape \(Cout,\)"),
    ("residual", dict(residual=torch.randn(2, 4)), ValueError, r"residual must have shape \(B, Cout, V\)"),
    ("weight", dict(weight=torch.randn(4, 6, device="meta")), ValueError, "weight is on meta but x is on cpu"),
    ("bias", dict(bias=torch.randn(4, device="meta")), ValueError, "bias is on meta but x is on cpu"),
])
def test_bad_arguments_are_errors_naming_them(bad, kwargs, err, match):
    """pointwise_conv and pointwise_conv_split check their arguments before any compute: each error names the
    argument and what was expected (a weight with the wrong Cin would otherwise reach the GEMM's own message)."""
    args = dict(x=torch.randn(2, 6, 5), weight=torch.randn(4, 6), bias=torch.randn(4), residual=None)
    args.update(kwargs)
    with pytest.raises(err, match=match):
        ak.pointwise_conv(args["x"], args["weight"], args["bias"], residual=args["residual"])
    if bad != "residual":
        with pytest.raises(err, match=match):
            pointwise_conv_split(args["x"], args["weight"], args["bias"], (2, 2))


def test_mixed_dtypes_stay_allowed_for_autocast():
    """The checks leave dtypes to the op (autocast casts a float32 weight for bf16 activations)."""
    x = torch.randn(2, 6, 5, dtype=torch.bfloat16)
    w, b = torch.randn(4, 6), torch.randn(4)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = ak.pointwise_conv(x, w, b)
    ref = torch.einsum("oc,bcv->bov", w.double(), x.double()) + b.double()[:, None]
    torch.testing.assert_close(out.double(), ref, rtol=2e-2, atol=5e-2)


def test_residual_of_the_wrong_shape_is_an_error_naming_it():
    x, w = torch.randn(2, 6, 5), torch.randn(4, 6)
    for bad in (torch.randn(2, 6, 5), torch.randn(2, 4, 4), torch.randn(4, 5)):
        with pytest.raises(ValueError, match="residual"):
            ak.pointwise_conv(x, w, residual=bad)


def test_residual_block_adds_inside_conv2_with_the_same_result(monkeypatch):
    """SPAdaINResBlock's final add runs as conv2's residual (conv2's bias moved into conv_res): its output and
    gradients equal the block's written-out formula, conv2(h2) + conv_res(res), in float64 (reference ops)."""
    monkeypatch.setattr(functional, "_pointwise_as_gemm", lambda x, w: True)
    torch.manual_seed(0)
    block = ak.SPAdaINResBlock(3, 8, backend="reference").double()
    x = to_channels_last(torch.randn(2, 8, 13, dtype=torch.float64))
    cond = torch.randn(2, 3, 13, dtype=torch.float64)
    calls = []
    # Dynamo keys its table of torch functions by the objects found when it is first imported: imported under the
    # spy below (by the ops' first call), it would hold the spy, and a later torch.compile in this process would
    # refuse the real torch.addmm.
    import torch._dynamo as _dynamo  # noqa: F401
    monkeypatch.setattr(torch, "addmm", lambda *a, **k: calls.append(1) or torch.ops.aten.addmm(*a, **k))
    out = block(x, cond)
    assert calls, "conv2's GEMM took the residual"
    h, res = (ak.spadain(x, cond, *m.params(), relu=True, backend="reference") for m in (block.spadain1,
                                                                                         block.spadain_res))
    h2 = ak.spadain(F.conv1d(h, block.conv1.weight, block.conv1.bias), cond, *block.spadain2.params(), relu=True,
                    backend="reference")
    want = F.conv1d(h2, block.conv2.weight, block.conv2.bias) + F.conv1d(res, block.conv_res.weight,
                                                                        block.conv_res.bias)
    torch.testing.assert_close(out, want, rtol=1e-10, atol=1e-10)
    params = list(block.parameters())
    for got, ref in zip(torch.autograd.grad(out.sum(), params), torch.autograd.grad(want.sum(), params)):
        torch.testing.assert_close(got, ref, rtol=1e-10, atol=1e-10)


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
    x0 = to_channels_last(x0) if layout == "channels-last" else x0
    w0 = torch.randn(9, 6, generator=g, dtype=torch.float64)
    b0 = torch.randn(9, generator=g, dtype=torch.float64) if bias else None
    sizes = (4, 2, 3)
    grads = [torch.randn(2, n, 7, generator=g, dtype=torch.float64) for n in sizes]
    results = []
    for split in (True, False):
        x, w = x0.clone().requires_grad_(), w0.clone().requires_grad_()
        b = b0.clone().requires_grad_() if bias else None
        outs = pointwise_conv_split(x, w, b, sizes) if split else ak.pointwise_conv(x, w, b).split(sizes, 1)
        torch.autograd.backward(outs, grads)
        results.append((outs, x.grad, w.grad, b.grad if bias else None))
        if split:
            assert [o.shape[1] for o in outs] == list(sizes)
            assert is_channels_last(x.grad) == (layout == "channels-last")
    (o1, *g1), (o2, *g2) = results
    for a, c in zip(o1, o2):
        torch.testing.assert_close(a, c, rtol=1e-12, atol=1e-12)
    for a, c in zip(g1, g2):
        if a is not None or c is not None:
            torch.testing.assert_close(a, c, rtol=1e-12, atol=1e-12)
    x, w = x0.clone().requires_grad_(), w0.clone().requires_grad_()
    b = b0.clone().requires_grad_() if bias else None
    torch.autograd.gradcheck(lambda x, w, *b: pointwise_conv_split(x, w, b[0] if b else None, sizes),
                             (x, w) + ((b,) if bias else ()))
    first, _, _ = pointwise_conv_split(x, w, b, sizes)      # the other blocks unused: undefined gradients
    (first * grads[0]).sum().backward()
    torch.testing.assert_close(w.grad[4:], torch.zeros_like(w.grad[4:]))
    torch.testing.assert_close(x.grad, torch.einsum("bov,oc->bcv", grads[0], w0[:4]), rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="sizes"):
        pointwise_conv_split(x, w, b, (4, 4))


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
            outs = pointwise_conv_split(x, w, b, (3, 3)) if split else ak.pointwise_conv(x, w, b).split(3, 1)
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
    x = to_channels_last(torch.empty(1, 512, 3))
    assert not functional._pointwise_as_gemm(x, torch.empty(512, 512))
    assert not functional._pointwise_as_gemm(torch.empty(1, 3, 7), torch.empty(64, 3))


def test_coordinate_input_through_the_gemm_path_matches_conv1d_and_its_weight_gradient(monkeypatch):
    """The extractor's first conv (3 -> 64, channels-first xyz) on the GEMM path, as it runs on CUDA: values and
    the weight and bias gradients (the reason for the rule, see POINTWISE_GEMM_MAX_COORD_CHANNELS) against conv1d
    in float64."""
    monkeypatch.setattr(functional, "_pointwise_as_gemm", lambda x, w: True)
    g = torch.Generator().manual_seed(3)
    x = torch.randn(6, 3, 37, generator=g, dtype=torch.float64)
    w = torch.randn(64, 3, 1, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.randn(64, generator=g, dtype=torch.float64, requires_grad=True)
    gy = torch.randn(6, 64, 37, generator=g, dtype=torch.float64)
    out = ak.pointwise_conv(x, w, b)
    assert out.is_contiguous()
    got = torch.autograd.grad(out, (w, b), gy)
    ref = F.conv1d(x, w, b)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    for a, e in zip(got, torch.autograd.grad(ref, (w, b), gy)):
        torch.testing.assert_close(a, e, rtol=1e-12, atol=1e-12)


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("C,V", [(1024, 6890), (512, 512), (128, 6890), (7, 37)])
def test_gpu_layout_changes_take_the_tile_copy_from_its_threshold(C, V, dtype):
    """On CUDA ``to_channels_last`` and ``to_channels_first`` are the differentiable tile copy from
    ``TILE_COPY_MIN`` channels and vertices, torch's copy below: exact values, the gradient in the input's
    layout either way."""
    tile = min(C, V) >= functional.TILE_COPY_MIN
    x = torch.randn(2, C, V, device="cuda", dtype=dtype, requires_grad=True)
    y = to_channels_last(x)
    assert is_channels_last(y) and torch.equal(y, x)
    z = to_channels_first(y)
    assert z.is_contiguous() and torch.equal(z, x)
    assert all(("Relayout" in type(t.grad_fn).__name__) == tile for t in (y, z))
    g = torch.randn_like(x)
    (dx,) = torch.autograd.grad(z, x, g)
    assert dx.is_contiguous() and torch.equal(dx, g)


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16], ids=str)
def test_gpu_channels_last_is_a_gemm_at_any_width(dtype):
    """Channels-last x: the GEMM path from the smallest widths (no copies to amortise), output channels-last."""
    x = to_channels_last(torch.randn(2, 64, 37, device="cuda", dtype=dtype))
    w = torch.randn(3, 64, device="cuda", dtype=dtype)
    assert functional._pointwise_as_gemm(x, w)
    out = ak.pointwise_conv(x, w)
    assert is_channels_last(out)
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
    xyz = torch.randn(6, 3, V, generator=g).cuda().to(dtype)       # coordinates: a GEMM at any width
    assert functional._pointwise_as_gemm(xyz, w[:, :3, 0]) == (dtype != torch.float32)
    want = F.conv1d(x.double(), w.double(), b.double())
    got, plain = ak.pointwise_conv(x, w, b), F.conv1d(x, w, b)
    if dtype == torch.float32:
        with matmul_tf32(True):     # TF32 matmuls allowed: the GEMM path, held to TF32 conv1d
            assert functional._pointwise_as_gemm(x, w[..., 0]) == (C >= 512)
            got = ak.pointwise_conv(x, w, b)
    assert got.dtype == dtype and got.is_contiguous()
    e, ep = ((t.double() - want).abs().max().item() for t in (got, plain))
    assert e <= 2 * ep + 1e-6, (e, ep)


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("C,V", [(512, 6890), (256, 37)])
def test_gpu_residual_in_the_gemm_epilogue(C, V, dtype):
    """Channels-last x and residual: the add in addmm's epilogue, error against float64 at most twice that of
    conv1d + add in the same dtype (float32 with TF32 matmuls allowed, against TF32 conv1d), output
    channels-last."""
    g = torch.Generator().manual_seed(C + V)
    x, r = (to_channels_last(torch.randn(6, C, V, generator=g).cuda().to(dtype)) for _ in range(2))
    w = (torch.randn(C, C, generator=g) / C ** 0.5).cuda().to(dtype)
    want = F.conv1d(x.double(), w.double()[..., None]) + r.double()
    with matmul_tf32(dtype == torch.float32):
        assert functional._pointwise_as_gemm(x, w)
        got = ak.pointwise_conv(x, w, residual=r)
        plain = F.conv1d(x, w[..., None]) + r
    assert got.dtype == dtype and is_channels_last(got)
    e, ep = ((t.double() - want).abs().max().item() for t in (got, plain))
    assert e <= 2 * ep + 1e-6, (e, ep)


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16], ids=str)
@pytest.mark.parametrize("V", [37, 6890])
def test_gpu_coordinate_conv_and_its_weight_gradient_within_twice_conv1d(V, dtype):
    """The extractor's first conv (3 -> 64 on channels-first xyz) takes the GEMM path on CUDA; its output and its
    weight and bias gradients against float64, at most twice the error of cuDNN's conv1d in the same dtype."""
    g = torch.Generator().manual_seed(V)
    x = torch.randn(6, 3, V, generator=g).cuda().to(dtype)
    w0, b0 = torch.randn(64, 3, 1, generator=g).cuda(), torch.randn(64, generator=g).cuda()
    gy = torch.randn(6, 64, V, generator=g).cuda().to(dtype)
    assert functional._pointwise_as_gemm(x, w0[..., 0])

    def run(conv, dt):
        w, b = (t.to(dt).requires_grad_() for t in (w0, b0))
        out = conv(x.to(dt), w, b)
        return (out, *torch.autograd.grad(out, (w, b), gy.to(dt)))
    want = run(F.conv1d, torch.float64)
    for got, plain, ref in zip(run(ak.pointwise_conv, dtype), run(F.conv1d, dtype), want):
        assert got.dtype == dtype and got.is_contiguous()
        e, ep = ((t.double() - ref).abs().max().item() for t in (got, plain))
        assert e <= 2 * ep + 1e-6 * ref.abs().max().item(), (e, ep)
