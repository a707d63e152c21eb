"""``spadain_dual``: two SPAdaINs of one x from one normalisation (the residual block's spadain1 and spadain_res).

Checked against two calls of the float64 formula, forward and every gradient (x, cond, both parameter sets), for the
reference op and the Triton kernels (interpreter on CPU; both code paths), plus gradcheck, opcheck and an unused
output. GPU tests (real sizes, every dtype, the 2x rule) are at the end.
"""

import pytest
import torch

import aniformer_kernels as ak
from aniformer_kernels import BackendUnavailableError
from aniformer_kernels.reference import spadain as ref_spadain
from aniformer_kernels.triton import spadain as tri_spadain
from spadain_inputs import away_from_relu_kinks, pre_activation

DEV = "cuda" if torch.cuda.is_available() else "cpu"


def formula(x, cond, wg, bg, wb, bb, eps=1e-5, relu=True):
    y = pre_activation(x, cond, wg, bg, wb, bb, eps)
    return torch.relu(y) if relu else y


def inputs(B, C, V, Cc=3, dtype=torch.float64, device="cpu", seed=0):
    g = torch.Generator().manual_seed(seed)

    def r(*s, loc=0.0):
        return (loc + torch.randn(*s, generator=g, dtype=torch.float64)).to(device, dtype)
    x, cond = r(B, C, V, loc=2.0), r(B, Cc, V)
    p1 = [r(C, Cc), r(C), r(C, Cc), r(C)]
    p2 = [r(C, Cc), r(C), r(C, Cc), r(C)]
    if dtype == torch.float32:    # no pre-activation at the relu's kink (half dtypes: plain's own rounding dominates)
        x = away_from_relu_kinks(x.double().cpu(), cond.double().cpu(), [[t.double().cpu() for t in p] for p in
                                                                         (p1, p2)], dtype).to(device, dtype)
    return x, cond, p1, p2


def check_against_formula(backend, B, C, V, relu, tol, dtype=torch.float32, device="cpu", Cc=3):
    x, cond, p1, p2 = inputs(B, C, V, Cc=Cc, dtype=dtype, device=device, seed=V)
    leaves = [t.clone().requires_grad_() for t in (x, cond, *p1, *p2)]
    y1, y2 = ak.spadain_dual(leaves[0], leaves[1], leaves[2:6], leaves[6:], relu=relu, backend=backend)
    g1, g2 = torch.randn_like(y1), torch.randn_like(y2)
    grads = torch.autograd.grad((y1, y2), leaves, (g1, g2))
    ref = [t.detach().double().requires_grad_() for t in leaves]
    w1, w2 = formula(ref[0], ref[1], *ref[2:6], relu=relu), formula(ref[0], ref[1], *ref[6:], relu=relu)
    want = torch.autograd.grad((w1, w2), ref, (g1.double(), g2.double()))
    for name, a, b in [("y1", y1, w1), ("y2", y2, w2)] + list(zip(
            ["dx", "dcond", "dwg1", "dbg1", "dwb1", "dbb1", "dwg2", "dbg2", "dwb2", "dbb2"], grads, want)):
        scale = max(1.0, b.abs().max().item())
        assert (a.double() - b.detach()).abs().max().item() <= tol * scale, name


@pytest.mark.parametrize("relu", [True, False])
@pytest.mark.parametrize("V", [1, 7, 37])
def test_reference_dual_matches_two_formulas(V, relu):
    check_against_formula("reference", 2, 5, V, relu, 1e-10, dtype=torch.float64)


@pytest.fixture(params=["one_tile", "chunked"])
def triton_path(request, monkeypatch):
    if request.param == "chunked":   # rows longer than the register tile: the two-pass code path
        monkeypatch.setattr(tri_spadain, "_MAX_TILE", 4)
    return request.param


@pytest.mark.parametrize("V", [1, 7, 37])
def test_triton_dual_matches_two_formulas(V, triton_path):
    if DEV == "cuda":
        pytest.skip("the interpreter case; the GPU case is below")
    check_against_formula("triton", 2, 6, V, True, 2e-5)


def test_triton_dual_other_cond_channels_and_strides(triton_path):
    if DEV == "cuda":
        pytest.skip("the interpreter case")
    check_against_formula("triton", 2, 6, 11, True, 2e-5, Cc=5)


def test_dual_gradcheck():
    x, cond, p1, p2 = inputs(2, 3, 5, seed=4)
    args = [t.requires_grad_() for t in (x, cond, *p1, *p2)]

    def fn(x, cond, *p):
        return ak.spadain_dual(x, cond, p[:4], p[4:], relu=True, backend="reference")
    assert torch.autograd.gradcheck(fn, args)


@pytest.mark.parametrize("op", [ref_spadain.spadain_dual_reference, tri_spadain.spadain_dual_triton],
                         ids=["reference", "triton"])
def test_dual_opcheck(op):
    if op is tri_spadain.spadain_dual_triton and DEV == "cuda":
        pytest.skip("CPU interpreter case")
    x, cond, p1, p2 = inputs(2, 4, 5, dtype=torch.float32, seed=6)
    torch.library.opcheck(op, (x, cond, *p1, *p2, 1e-5, True))
    leaves = [t.requires_grad_() for t in (x, cond, *p1, *p2)]
    torch.library.opcheck(op, (*leaves, 1e-5, True))


def test_unused_output_gets_zero_gradient():
    x, cond, p1, p2 = inputs(1, 3, 6, seed=2)
    leaves = [t.requires_grad_() for t in (x, cond, *p1, *p2)]
    y1, _ = ak.spadain_dual(leaves[0], leaves[1], leaves[2:6], leaves[6:], relu=True, backend="reference")
    y1.sum().backward()
    assert all(t.grad is not None and not t.grad.any() for t in leaves[6:])
    single = [t.detach().clone().requires_grad_() for t in (x, cond, *p1)]
    ak.spadain(*single, relu=True, backend="reference").sum().backward()
    torch.testing.assert_close(leaves[0].grad, single[0].grad)


def test_dual_names_bad_params_and_backends():
    x, cond, p1, p2 = inputs(1, 3, 6, dtype=torch.float32)
    with pytest.raises(ValueError, match="weight_gamma"):
        ak.spadain_dual(x, cond, [p1[0][:2], *p1[1:]], p2)
    with pytest.raises(ValueError, match="expected"):
        ak.spadain_dual(x, cond, p1[:3], p2)
    with pytest.raises(BackendUnavailableError, match="cuda"):
        ak.spadain_dual(x, cond, p1, p2, backend="cuda")


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=str)
@pytest.mark.parametrize("C,V", [(64, 1), (256, 6890), (512, 27554)])
def test_gpu_dual_error_at_most_twice_plain_torch(C, V, dtype):
    """The Triton dual kernels against float64: each output and gradient within 2x the error of two plain-PyTorch
    SPAdaINs in the dtype (inputs kept off the relu's kink, see tests/spadain_inputs.py)."""
    x, cond, p1, p2 = inputs(2, C, V, dtype=dtype, device="cuda", seed=1)
    leaves = [t.clone().requires_grad_() for t in (x, cond, *p1, *p2)]
    got = ak.spadain_dual(leaves[0], leaves[1], leaves[2:6], leaves[6:], relu=True, backend="triton")
    g = [torch.randn_like(t) for t in got]
    got_grads = torch.autograd.grad(got, leaves, g)
    plain_leaves = [t.clone().requires_grad_() for t in leaves]
    plain = (formula(plain_leaves[0], plain_leaves[1], *plain_leaves[2:6]),
             formula(plain_leaves[0], plain_leaves[1], *plain_leaves[6:]))
    plain_grads = torch.autograd.grad(plain, plain_leaves, g)
    ref = [t.detach().double().requires_grad_() for t in leaves]
    want = (formula(ref[0], ref[1], *ref[2:6]), formula(ref[0], ref[1], *ref[6:]))
    want_grads = torch.autograd.grad(want, ref, [t.double() for t in g])
    for name, a, p, w in zip(["y1", "y2", "dx", "dcond"] + [f"dp{i}" for i in range(8)],
                             list(got) + list(got_grads), list(plain) + list(plain_grads),
                             list(want) + list(want_grads)):
        assert torch.isfinite(a).all(), name
        e, ep = (a.double() - w).abs().max().item(), (p.double() - w).abs().max().item()
        assert e <= 2 * ep + 1e-5 * max(1.0, w.abs().max().item()), f"{name}: {e:.3g} vs plain {ep:.3g}"
