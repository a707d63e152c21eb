"""``spadain_dual``: two SPAdaINs of one x from one normalisation (the residual block's spadain1 and spadain_res).

Checked against two calls of the float64 formula, forward and every gradient (x, cond, both parameter sets), for the
reference op and the Triton kernels (interpreter on CPU; both code paths), plus gradcheck, opcheck and an unused
output. GPU tests (real sizes, every dtype, the 2x rule, for the Triton and the CUDA C++ kernels; the CUDA dual
against two CUDA single ops, whose code it shares) are at the end.
"""

import pytest
import torch

import aniformer_kernels as ak
from aniformer_kernels import BackendUnavailableError
from aniformer_kernels.cuda import spadain as cuda_spadain
from aniformer_kernels.layout import to_channels_last
from aniformer_kernels.reference import spadain as ref_spadain
from aniformer_kernels.triton import spadain as tri_spadain
from spadain_inputs import away_from_relu_kinks, pre_activation, triton_path  # noqa: F401 - a fixture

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


@pytest.mark.parametrize("V", [1, 7, 37])
@pytest.mark.slow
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


GPU_BACKENDS = ["triton", "cuda"]


@pytest.mark.gpu
@pytest.mark.parametrize("backend", GPU_BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=str)
@pytest.mark.parametrize("C,V", [(64, 1), (256, 6890), (512, 27554)])
@pytest.mark.parametrize("layout", ["first", "last"])
def test_gpu_dual_error_at_most_twice_plain_torch(C, V, dtype, backend, layout):
    """The dual kernels against float64: each output and gradient within 2x the error of two plain-PyTorch
    SPAdaINs in the dtype (inputs kept off the relu's kink, see tests/spadain_inputs.py); channels-last x too
    (Triton: V split into slices at these grids)."""
    x, cond, p1, p2 = inputs(2, C, V, dtype=dtype, device="cuda", seed=1)
    if layout == "last":
        x = to_channels_last(x)
    leaves = [t.clone().requires_grad_() for t in (x, cond, *p1, *p2)]
    got = ak.spadain_dual(leaves[0], leaves[1], leaves[2:6], leaves[6:], relu=True, backend=backend)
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


@pytest.mark.gpu
@pytest.mark.cuda_ext
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
@pytest.mark.parametrize("relu", [True, False])
@pytest.mark.parametrize("Cc,C,V", [(3, 8, 1), (3, 24, 7), (3, 64, 6890), (5, 40, 999)])
def test_gpu_cuda_dual_matches_two_cuda_single_ops(Cc, C, V, relu, dtype):
    """The CUDA dual (NSETS = 2) against two CUDA single ops (NSETS = 1) of the same kernels: the statistics and the
    outputs are the same operations in the same order, so they are equal exactly; each set's parameter gradients
    are the single op's sums given that set's gradient (the kernels may contract the sums' FMAs differently, so to
    float32 rounding); dx and dcond are the sums of the single ops' (rounded once instead of twice). Cc = 5 runs
    the generic-Cc instantiations."""
    x, cond, p1, p2 = inputs(2, C, V, Cc=Cc, dtype=dtype, device="cuda", seed=3)
    dual = cuda_spadain.spadain_dual_cuda(x, cond, *p1, *p2, 1e-5, relu)
    singles = [cuda_spadain.spadain_cuda(x, cond, *p, 1e-5, relu) for p in (p1, p2)]
    for got, want in [(dual[0], singles[0][0]), (dual[1], singles[1][0]), (dual[2], singles[0][1]),
                      (dual[3], singles[0][2])]:
        torch.testing.assert_close(got, want, rtol=0, atol=0)
    if dtype != torch.float32:
        return
    leaves = [t.clone().requires_grad_() for t in (x, cond, *p1, *p2)]
    g1, g2 = torch.randn_like(x), torch.randn_like(x)
    y1, y2 = ak.spadain_dual(leaves[0], leaves[1], leaves[2:6], leaves[6:], relu=relu, backend="cuda")
    got = torch.autograd.grad((y1, y2), leaves, (g1, g2))
    want = []
    for p, g in ((p1, g1), (p2, g2)):
        single = [t.clone().requires_grad_() for t in (x, cond, *p)]
        y = ak.spadain(*single, relu=relu, backend="cuda")
        want.append(torch.autograd.grad(y, single, g))
    # dx is a difference of terms of size rstd * |dxhat|, each side rounded in its own order (at V = 1 it is 0 up to
    # that rounding, as in test_spadain_kernels.py::test_gpu_v1_gives_beta).
    dxhat = sum((g.double() * (torch.einsum("ok,bkv->bov", p[0].double(), cond.double()) + p[1].double()[:, None]))
                .abs() for p, g in ((p1, g1), (p2, g2)))
    dx_floor = 4 * torch.finfo(torch.float32).eps * dual[3].max().item() * dxhat.max().item()
    for name, a, b in [("dx", got[0], want[0][0] + want[1][0]), ("dcond", got[1], want[0][1] + want[1][1])] + [
            (f"dp{i}", a, b) for i, (a, b) in enumerate(zip(got[2:], list(want[0][2:]) + list(want[1][2:])))]:
        atol = 1e-5 * max(1.0, b.abs().max().item()) + (dx_floor if name == "dx" else 0.0)
        torch.testing.assert_close(a, b, rtol=1e-5, atol=atol, msg=lambda m: f"{name}: {m}")


@pytest.mark.gpu
@pytest.mark.cuda_ext
@pytest.mark.parametrize("Cc", [3, 5])
def test_gpu_cuda_dual_rows_per_block_do_not_change_the_result(Cc):
    """Every instantiation the benchmark's rows override reaches (forward 1, 2, 4 rows, backward 1, 2; two rows of
    generic Cc are not the heuristic's choice for the dual) against the heuristic's: the per-row arithmetic does not
    depend on the rows a block holds, so the results are equal exactly. C = 6 leaves a partial block at 4 rows."""
    ext = cuda_spadain.load_extension()
    x, cond, p1, p2 = inputs(2, 6, 700, Cc=Cc, dtype=torch.float32, device="cuda", seed=5)
    params = [t.contiguous() for t in (*p1, *p2)]
    base = ext.spadain_dual_fwd(x, cond, *params, 1e-5, True, 0)
    for rows in (1, 2, 4):
        for a, b in zip(ext.spadain_dual_fwd(x, cond, *params, 1e-5, True, rows), base):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    g1, g2 = torch.randn_like(x), torch.randn_like(x)
    mean, rstd = base[2], base[3]
    base_b = ext.spadain_dual_bwd(g1, g2, x, cond, *params, mean, rstd, True, 0)
    assert base_b[1].shape == (2, 6, 2 * (2 * Cc + 2))
    for rows in (1, 2):
        for a, b in zip(ext.spadain_dual_bwd(g1, g2, x, cond, *params, mean, rstd, True, rows), base_b):
            torch.testing.assert_close(a, b, rtol=0, atol=0)


@pytest.mark.gpu
@pytest.mark.cuda_ext
def test_gpu_cuda_dual_opcheck():
    x, cond, p1, p2 = inputs(2, 4, 5, dtype=torch.float32, device="cuda", seed=6)
    torch.library.opcheck(cuda_spadain.spadain_dual_cuda, (x, cond, *p1, *p2, 1e-5, True))
    leaves = [t.requires_grad_() for t in (x, cond, *p1, *p2)]
    torch.library.opcheck(cuda_spadain.spadain_dual_cuda, (*leaves, 1e-5, True))


@pytest.mark.gpu
@pytest.mark.cuda_ext
def test_gpu_cuda_dual_bad_inputs_name_the_argument():
    ext = cuda_spadain.load_extension()
    x, cond, p1, p2 = inputs(2, 8, 50, dtype=torch.float32, device="cuda")
    params = [t.contiguous() for t in (*p1, *p2)]
    with pytest.raises(RuntimeError, match="spadain_dual .cuda.: weight_gamma2 must have shape"):
        ext.spadain_dual_fwd(x, cond, *params[:4], params[4][:4].contiguous(), *params[5:], 1e-5, False, 0)
    with pytest.raises(RuntimeError, match="bias_beta1 must be contiguous float32"):
        ext.spadain_dual_fwd(x, cond, *params[:3], params[3].double(), *params[4:], 1e-5, False, 0)
    with pytest.raises(RuntimeError, match="rows must be"):
        ext.spadain_dual_fwd(x, cond, *params, 1e-5, False, 3)
    y1, y2, mean, rstd = ext.spadain_dual_fwd(x, cond, *params, 1e-5, False, 0)
    with pytest.raises(RuntimeError, match="grad_y2 must match x"):
        ext.spadain_dual_bwd(y1, y2[:1], x, cond, *params, mean, rstd, False, 0)
    with pytest.raises(RuntimeError, match="grad_y1 must be contiguous"):
        ext.spadain_dual_dcond(y1.transpose(1, 2).contiguous().transpose(1, 2), y2, x, cond, *params, mean, rstd,
                               False)
