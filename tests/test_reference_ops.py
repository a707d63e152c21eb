"""The reference ops (the oracle of every other backend) against direct formulas, torch SDPA, finite differences and
torch.library's own checks; NaN propagation; argument errors through the public API; backend selection."""

import pytest
import torch
import torch.nn.functional as F

import aniformer_kernels as ak
from aniformer_kernels import BackendUnavailableError
from aniformer_kernels.config import ENV_VAR
from aniformer_kernels.layout import is_channels_last, to_channels_last
from aniformer_kernels.reference import attention as ref_attention
from aniformer_kernels.reference import spadain as ref_spadain

REF = "reference"


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def attention_formula(q, k, v, scale=1.0):
    """Materialised softmax in float64: out[b, :, i] = sum_j softmax_j(scale q_i . k_j) v_j."""
    s = scale * torch.einsum("bci,bcj->bij", q.double(), k.double())
    return torch.einsum("bij,bcj->bci", torch.softmax(s, dim=-1), v.double())


def spadain_formula(x, cond, wg, bg, wb, bb, eps=1e-5, relu=False):
    x, cond = x.double(), cond.double()
    mean = x.mean(dim=2, keepdim=True)
    var = ((x - mean) ** 2).mean(dim=2, keepdim=True)
    gamma = torch.einsum("ok,bkv->bov", wg.double(), cond) + bg.double()[:, None]
    beta = torch.einsum("ok,bkv->bov", wb.double(), cond) + bb.double()[:, None]
    y = (x - mean) / torch.sqrt(var + eps) * gamma + beta
    return torch.relu(y) if relu else y


def attention_inputs(B, C, Cv, V, dtype=torch.float32, seed=0, spread=1.0):
    g = _gen(seed)
    return tuple((spread * torch.randn(B, c, V, generator=g)).to(dtype) for c in (C, C, Cv))


def spadain_inputs(B, C, V, Cc=3, dtype=torch.float32, seed=0):
    g = _gen(seed)
    x = (3.0 + 2.0 * torch.randn(B, C, V, generator=g)).to(dtype)     # nonzero mean: exercises the two-pass stats
    cond = torch.randn(B, Cc, V, generator=g).to(dtype)
    wg, wb = torch.randn(C, Cc, generator=g).to(dtype), torch.randn(C, Cc, generator=g).to(dtype)
    bg, bb = torch.randn(C, generator=g).to(dtype), torch.randn(C, generator=g).to(dtype)
    return x, cond, wg, bg, wb, bb


# ---------------------------------------------------------------- vertex attention: values

@pytest.mark.parametrize("B,C,Cv,V,scale", [(2, 8, 8, 13, 1.0), (1, 16, 5, 1, 1.0), (3, 4, 12, 40, 0.3),
                                             (2, 32, 32, 7, 1.0)])
@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-12), (torch.float32, 2e-5)])
def test_attention_matches_formula(B, C, Cv, V, scale, dtype, tol):
    q, k, v = attention_inputs(B, C, Cv, V, dtype, spread=0.5)
    out = ak.vertex_attention(q, k, v, scale=scale, backend=REF)
    assert out.shape == (B, Cv, V) and out.dtype == dtype
    torch.testing.assert_close(out.double(), attention_formula(q, k, v, scale), rtol=tol, atol=tol)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_attention_half_inputs_computed_in_float32(dtype):
    q, k, v = attention_inputs(2, 16, 16, 21, dtype, spread=0.5)
    out = ak.vertex_attention(q, k, v, backend=REF)
    assert out.dtype == dtype
    expect = attention_formula(q, k, v).to(dtype)      # the exact result, rounded once
    torch.testing.assert_close(out, expect, rtol=0, atol=2 * torch.finfo(dtype).eps)


def test_attention_matches_sdpa_scale_one():
    # Large logits (no 1/sqrt(C)): AniFormer's regime, where a naive exp would overflow.
    q, k, v = attention_inputs(2, 64, 48, 50, spread=1.0, seed=3)
    out = ak.vertex_attention(q, k, v, scale=1.0, backend=REF)
    sdpa = F.scaled_dot_product_attention(q.mT, k.mT, v.mT, scale=1.0).mT
    torch.testing.assert_close(out, sdpa, rtol=1e-5, atol=1e-5)


def test_attention_non_contiguous_inputs():
    q, k, v = attention_inputs(2, 6, 6, 9, torch.float64)
    qt, kt, vt = (t.transpose(1, 2).contiguous().transpose(1, 2) for t in (q, k, v))
    assert not qt.is_contiguous()
    out = ak.vertex_attention(qt, kt, vt[:, ::2], backend=REF)
    torch.testing.assert_close(out, attention_formula(q, k, v[:, ::2]).to(out.dtype))


def test_chunked_equals_unchunked(monkeypatch):
    B, C, Cv, V = 2, 8, 6, 23
    q, k, v = attention_inputs(B, C, Cv, V, torch.float64, seed=5)
    q, k, v = (t.requires_grad_() for t in (q, k, v))
    go = torch.randn(B, Cv, V, dtype=torch.float64, generator=_gen(9))

    def run():
        out = ak.vertex_attention(q, k, v, backend=REF)
        grads = torch.autograd.grad(out, (q, k, v), go)
        return out.detach(), grads

    assert ref_attention._chunk(B, V) == V              # the default workspace holds this case in one chunk
    full_out, full_grads = run()
    # 5 query rows per chunk: chunks 5, 5, 5, 5, 3 (the last one ragged).
    monkeypatch.setattr(ref_attention, "WORKSPACE_BYTES", 4 * B * V * 5)
    assert ref_attention._chunk(B, V) == 5
    chunk_out, chunk_grads = run()
    torch.testing.assert_close(chunk_out, full_out, rtol=1e-13, atol=1e-13)
    for a, b in zip(chunk_grads, full_grads):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(full_out, attention_formula(q, k, v), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("Cv", [5, 3])
def test_attention_gradcheck(Cv, monkeypatch):
    monkeypatch.setattr(ref_attention, "WORKSPACE_BYTES", 4 * 2 * 7 * 3)     # several chunks in the backward too
    q, k, v = (t.requires_grad_() for t in attention_inputs(2, 5, Cv, 7, torch.float64, seed=1))
    assert torch.autograd.gradcheck(lambda a, b, c: ak.vertex_attention(a, b, c, scale=0.7, backend=REF),
                                    (q, k, v))


# ---------------------------------------------------------------- SPAdaIN: values

@pytest.mark.parametrize("B,C,V", [(2, 6, 17), (1, 3, 1), (3, 16, 64)])
@pytest.mark.parametrize("relu", [False, True])
@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-12), (torch.float32, 2e-5)])
def test_spadain_matches_formula(B, C, V, relu, dtype, tol):
    args = spadain_inputs(B, C, V, dtype=dtype)
    y = ak.spadain(*args, eps=1e-5, relu=relu, backend=REF)
    assert y.shape == (B, C, V) and y.dtype == dtype
    torch.testing.assert_close(y.double(), spadain_formula(*args, relu=relu), rtol=tol, atol=tol)


def test_spadain_single_vertex_is_beta():
    x, cond, wg, bg, wb, bb = spadain_inputs(2, 4, 1, dtype=torch.float64)
    y = ak.spadain(x, cond, wg, bg, wb, bb, backend=REF)
    torch.testing.assert_close(y, torch.einsum("ok,bkv->bov", wb, cond) + bb[:, None])


def test_spadain_matches_instance_norm_module_and_conv_weights():
    """The public SPAdaIN's math (InstanceNorm1d, Conv1d weights of shape (C, Cc, 1)) in float32."""
    x, cond, _, _, _, _ = spadain_inputs(2, 8, 30)
    cw, cb = torch.nn.Conv1d(3, 8, 1), torch.nn.Conv1d(3, 8, 1)
    expect = cw(cond) * torch.nn.InstanceNorm1d(8)(x) + cb(cond)
    y = ak.spadain(x, cond, cw.weight, cw.bias, cb.weight, cb.bias, backend=REF)
    torch.testing.assert_close(y, expect, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("relu", [False, True])
@pytest.mark.parametrize("cond_grad", [False, True])
def test_spadain_gradcheck(relu, cond_grad):
    x, cond, wg, bg, wb, bb = spadain_inputs(2, 4, 6, dtype=torch.float64, seed=2)
    for t in (x, wg, bg, wb, bb):
        t.requires_grad_()
    cond.requires_grad_(cond_grad)

    def fn(x, cond, wg, bg, wb, bb):
        return ak.spadain(x, cond, wg, bg, wb, bb, relu=relu, backend=REF)

    assert torch.autograd.gradcheck(fn, (x, cond, wg, bg, wb, bb))
    y = fn(x, cond, wg, bg, wb, bb)
    grads = torch.autograd.grad(y.sum(), (x, cond, wg) if cond_grad else (x, wg))
    assert all(g is not None for g in grads)


def test_attention_float64_backward_is_float64_accurate():
    q, k, v = (t.requires_grad_() for t in attention_inputs(2, 8, 6, 30, torch.float64, seed=3))
    go = torch.randn(2, 6, 30, dtype=torch.float64, generator=_gen(4))
    got = torch.autograd.grad(ak.vertex_attention(q, k, v, backend=REF), (q, k, v), go)
    expect = torch.autograd.grad(attention_formula(q, k, v), (q, k, v), go)
    for a, b in zip(got, expect):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


def test_spadain_float64_backward_is_float64_accurate():
    args = [t.requires_grad_() for t in spadain_inputs(2, 8, 50, dtype=torch.float64, seed=3)]
    go = torch.randn(2, 8, 50, dtype=torch.float64, generator=_gen(4))
    got = torch.autograd.grad(ak.spadain(*args, relu=True, backend=REF), args, go)
    expect = torch.autograd.grad(spadain_formula(*args, relu=True), args, go)
    for a, b in zip(got, expect):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


# ---------------------------------------------------------------- torch.library checks

def test_opcheck_attention():
    q, k, v = attention_inputs(2, 4, 3, 5, seed=4)
    torch.library.opcheck(ref_attention.vertex_attention_reference, (q, k, v, 1.0))
    q, k, v = (t.requires_grad_() for t in (q, k, v))
    torch.library.opcheck(ref_attention.vertex_attention_reference, (q, k, v, 0.5))


def test_attention_output_layout_follows_q():
    """Channels-last q (memory (B, V, C), here a split view of one (B, V, C + Cv) buffer as the fused module makes
    it) gives a channels-last output, channels-first q a contiguous one; the fake impl promises the same (opcheck),
    and the values do not depend on the layout."""
    q, k, v = attention_inputs(2, 4, 3, 5, seed=4)
    qv = torch.cat([q, v], 1).transpose(1, 2).contiguous().transpose(1, 2)
    q_cl, v_cl = qv.split([4, 3], dim=1)
    k_cl = to_channels_last(k)
    assert not is_channels_last(q_cl) and q_cl.stride(1) == 1 and is_channels_last(k_cl)
    out_cl = ak.vertex_attention(q_cl, k_cl, v_cl, backend="reference")
    assert is_channels_last(out_cl)
    out = ak.vertex_attention(q, k, v, backend="reference")
    assert out.is_contiguous()
    torch.testing.assert_close(out_cl, out, rtol=1e-12, atol=1e-12)
    q_cl, k_cl, v_cl = (t.detach().requires_grad_() for t in (q_cl, k_cl, v_cl))
    torch.library.opcheck(ref_attention.vertex_attention_reference, (q_cl, k_cl, v_cl, 1.0))
    dq, dk, dv = torch.autograd.grad(ak.vertex_attention(q_cl, k_cl, v_cl, backend="reference").sum(),
                                     (q_cl, k_cl, v_cl))
    assert dq.stride(1) == dk.stride(1) == dv.stride(1) == 1


@pytest.mark.parametrize("relu", [False, True])
def test_opcheck_spadain(relu):
    args = spadain_inputs(2, 4, 5, seed=6)
    torch.library.opcheck(ref_spadain.spadain_reference, (*args, 1e-5, relu))
    x, cond, *params = args
    grad_args = (x.requires_grad_(), cond.requires_grad_(), *(p.requires_grad_() for p in params))
    torch.library.opcheck(ref_spadain.spadain_reference, (*grad_args, 1e-5, relu))


# ---------------------------------------------------------------- NaN never passes silently

def test_attention_nan_propagates():
    q, k, v = attention_inputs(1, 4, 4, 6, seed=7)
    q[0, 1, 2] = float("nan")
    out = ak.vertex_attention(q, k, v, backend=REF)
    assert torch.isnan(out[0, :, 2]).all()                      # the NaN query's row
    assert torch.isfinite(out[0, :, [0, 1, 3, 4, 5]]).all()
    q, k, v = attention_inputs(1, 4, 4, 6, seed=7)
    k[0, 0, 4] = float("nan")                                   # a NaN key reaches every query
    assert torch.isnan(ak.vertex_attention(q, k, v, backend=REF)).all()
    q, k, v = attention_inputs(1, 4, 4, 6, seed=7)
    v[0, 3, 1] = float("nan")
    out = ak.vertex_attention(q, k, v, backend=REF)
    assert torch.isnan(out[0, 3]).all() and torch.isfinite(out[0, :3]).all()


@pytest.mark.parametrize("relu", [False, True])
def test_spadain_nan_propagates(relu):
    x, cond, wg, bg, wb, bb = spadain_inputs(2, 3, 8, seed=8)
    x[1, 2, 5] = float("nan")
    y = ak.spadain(x, cond, wg, bg, wb, bb, relu=relu, backend=REF)
    assert torch.isnan(y[1, 2]).all()                           # the whole (b, c) row: its mean is NaN
    assert torch.isfinite(y[0]).all() and torch.isfinite(y[1, :2]).all()
    x, cond, wg, bg, wb, bb = spadain_inputs(2, 3, 8, seed=8)
    cond[0, 0, 3] = float("nan")
    y = ak.spadain(x, cond, wg, bg, wb, bb, relu=relu, backend=REF)
    assert torch.isnan(y[0, :, 3]).all()


# ---------------------------------------------------------------- bad inputs name the argument

def _att(**over):
    q, k, v = attention_inputs(2, 4, 4, 6)
    args = dict(q=q, k=k, v=v)
    args.update(over)
    return args


@pytest.mark.parametrize("over,exc,name", [
    (dict(q=torch.randn(4, 6)), ValueError, "q"),                              # wrong rank
    (dict(k=torch.randn(2, 4, 6, 1)), ValueError, "k"),
    (dict(v=torch.randn(2, 4)), ValueError, "v"),
    (dict(k=torch.randn(3, 4, 6)), ValueError, "k"),                           # batch
    (dict(k=torch.randn(2, 5, 6)), ValueError, "k"),                           # channels of q and k
    (dict(k=torch.randn(2, 4, 7)), ValueError, "k"),                           # vertices
    (dict(v=torch.randn(2, 4, 5)), ValueError, "v"),
    (dict(v=torch.randn(1, 4, 6)), ValueError, "v"),
    (dict(q=torch.ones(2, 4, 6, dtype=torch.int64)), TypeError, "q"),          # integer dtype
    (dict(v=torch.randn(2, 4, 6, dtype=torch.float64)), TypeError, "v"),       # mixed float dtypes
    (dict(q=[[0.0]]), TypeError, "q"),
    (dict(q=torch.randn(2, 4, 0), k=torch.randn(2, 4, 0), v=torch.randn(2, 4, 0)), ValueError, "q"),
])
def test_attention_bad_inputs_name_the_argument(over, exc, name):
    args = _att(**over)
    with pytest.raises(exc, match=rf"^{name}\b"):
        ak.vertex_attention(args["q"], args["k"], args["v"], backend=REF)


def _spa(**over):
    names = ("x", "cond", "weight_gamma", "bias_gamma", "weight_beta", "bias_beta")
    args = dict(zip(names, spadain_inputs(2, 4, 6)))
    args.update(over)
    return [args[n] for n in names]


@pytest.mark.parametrize("over,exc,pattern", [
    (dict(x=torch.randn(4, 6)), ValueError, r"^x\b"),
    (dict(cond=torch.randn(2, 3)), ValueError, r"^cond\b"),
    (dict(cond=torch.randn(3, 3, 6)), ValueError, r"^cond\b.*batch"),
    (dict(cond=torch.randn(2, 3, 7)), ValueError, r"^cond\b.*vertex"),
    (dict(cond=torch.randn(2, 4, 6)), ValueError, r"^cond has 4 channels"),     # cond with the wrong channels
    (dict(x=torch.randn(2, 5, 6)), ValueError, r"^weight_gamma\b"),            # C of x vs the weights
    (dict(weight_beta=torch.randn(4, 2)), ValueError, r"^weight_beta\b"),
    (dict(weight_gamma=torch.randn(4, 3, 2)), ValueError, r"^weight_gamma\b"),
    (dict(bias_gamma=torch.randn(5)), ValueError, r"^bias_gamma\b"),
    (dict(bias_beta=torch.randn(4, 1)), ValueError, r"^bias_beta\b"),
    (dict(x=torch.ones(2, 4, 6, dtype=torch.int32)), TypeError, r"^x\b"),
    (dict(cond=torch.ones(2, 3, 6, dtype=torch.int64)), TypeError, r"^cond\b"),
    (dict(x=torch.randn(2, 4, 0), cond=torch.randn(2, 3, 0)), ValueError, r"^x\b"),
])
def test_spadain_bad_inputs_name_the_argument(over, exc, pattern):
    with pytest.raises(exc, match=pattern):
        ak.spadain(*_spa(**over), backend=REF)


def test_module_cond_with_wrong_channels_names_cond():
    block = ak.SPAdaIN(3, 4, backend=REF)
    with pytest.raises(ValueError, match=r"^cond has 5 channels \(shape \(2, 5, 6\)\)"):
        block(torch.randn(2, 4, 6), torch.randn(2, 5, 6))


def test_device_mismatch_names_the_argument():
    # CI has no second real device; the meta device is one, and the check runs before any backend is chosen.
    q, k, v = attention_inputs(1, 4, 4, 5)
    with pytest.raises(ValueError, match=r"^k is on meta but q is on cpu"):
        ak.vertex_attention(q, k.to("meta"), v, backend=REF)
    args = _spa()
    args[3] = args[3].to("meta")
    with pytest.raises(ValueError, match=r"^bias_gamma is on meta but x is on cpu"):
        ak.spadain(*args, backend=REF)


# ---------------------------------------------------------------- backend selection

def test_explicit_reference_backend_is_used():
    q, k, v = attention_inputs(1, 4, 4, 5)
    assert ak._dispatch.resolve("vertex_attention", REF, q, k, v).fn is ref_attention.vertex_attention_reference
    assert "reference" in ak.available_backends("vertex_attention")
    assert "reference" in ak.available_backends("spadain")


def test_env_var_selects_backend(monkeypatch):
    q, k, v = attention_inputs(1, 4, 4, 5)
    monkeypatch.setenv(ENV_VAR, "reference")
    assert ak._dispatch.resolve("vertex_attention", None, q, k, v).backend == "reference"
    torch.testing.assert_close(ak.vertex_attention(q, k, v), attention_formula(q, k, v).float())
    monkeypatch.setenv(ENV_VAR, " Reference ")                   # case and blanks do not matter
    assert ak._dispatch.resolve("vertex_attention", None, q, k, v).backend == "reference"
    monkeypatch.setenv(ENV_VAR, "auto")
    assert ak._dispatch.resolve("vertex_attention", None, q, k, v) is ak._dispatch.resolve(
        "vertex_attention", "auto", q, k, v)
    # The argument wins over the environment.
    monkeypatch.setenv(ENV_VAR, "no-such-backend")
    assert ak._dispatch.resolve("vertex_attention", "reference", q, k, v).backend == "reference"
    with pytest.raises(ValueError, match=ENV_VAR):
        ak.vertex_attention(q, k, v)


def test_unknown_backend_raises_value_error():
    q, k, v = attention_inputs(1, 4, 4, 5)
    with pytest.raises(ValueError, match=r"backend='bogus'"):
        ak.vertex_attention(q, k, v, backend="bogus")
    with pytest.raises(ValueError, match=r"backend='bogus'"):
        ak.spadain(*_spa(), backend="bogus")


@pytest.mark.parametrize("backend", ["triton", "cuda"])
@pytest.mark.parametrize("op", ["vertex_attention", "spadain"])
def test_unavailable_backend_raises(backend, op, monkeypatch):
    q, k, v = attention_inputs(1, 4, 4, 5)
    sp = _spa()
    args = (q, k, v) if op == "vertex_attention" else (sp[0], sp[1])
    impl = ak._dispatch._REGISTRY.get(op, {}).get(backend)
    if impl is not None and ak._dispatch._is_available(impl) is None and impl.supports(*args) is None:
        pytest.skip(f"{backend} can run {op} on these CPU inputs here")

    def call():
        return ak.vertex_attention(q, k, v, backend=None) if op == "vertex_attention" else ak.spadain(*sp)

    monkeypatch.setenv(ENV_VAR, backend)                          # through the environment variable ...
    with pytest.raises(BackendUnavailableError, match=backend):
        call()
    monkeypatch.delenv(ENV_VAR)
    with pytest.raises(BackendUnavailableError, match=backend):  # ... and through the argument
        if op == "vertex_attention":
            ak.vertex_attention(q, k, v, backend=backend)
        else:
            ak.spadain(*sp, backend=backend)


def test_unsupported_says_why_the_requested_backend_cannot_run():
    """``unsupported(op, backend, *args)``: None where ``resolve`` would succeed (auto always, through the
    reference), else the reason ``resolve`` would raise, naming the backend; the environment variable counts."""
    x, cond = _spa()[:2]
    assert ak.unsupported("spadain", None, x, cond) is None
    assert ak.unsupported("spadain", REF, x, cond) is None
    impl = ak._dispatch._REGISTRY["spadain"].get("cuda")
    if impl is None or ak._dispatch._is_available(impl) is not None or impl.supports(x, cond) is not None:
        why = ak.unsupported("spadain", "cuda", x, cond)
        assert why is not None and "'cuda'" in why
        with pytest.raises(BackendUnavailableError) as err:
            ak.spadain(*_spa(), backend="cuda")
        assert str(err.value) == why
    with pytest.raises(ValueError, match="bogus"):                 # a misspelt backend is still an error
        ak.unsupported("spadain", "bogus", x, cond)


def test_explain_backend_names_the_choice():
    q, k, v = attention_inputs(1, 4, 4, 5)
    chosen = ak._dispatch.resolve("vertex_attention", "auto", q, k, v).backend
    text = ak.explain_backend("vertex_attention", q, k, v)
    assert text.splitlines()[0] == f"vertex_attention: auto -> {chosen}"
    for b in ak._dispatch.BACKENDS:                               # every backend is accounted for
        assert any(line.strip().startswith(b) for line in text.splitlines()[1:]), (b, text)
    assert "CHOSEN" in next(line for line in text.splitlines()[1:] if line.strip().startswith(chosen))
    x, cond = _spa()[:2]
    assert ak.explain_backend("spadain", x, cond).startswith("spadain: auto -> ")


def test_explain_adds_the_chosen_backends_account(monkeypatch):
    """A backend's ``describe`` (what it would run for the inputs) follows CHOSEN on its line, and only there."""
    q, k, v = attention_inputs(1, 4, 4, 5)
    ref_impl = ak._dispatch._REGISTRY["vertex_attention"]["reference"]
    hi = ak._dispatch.Impl("vertex_attention", "cuda", ref_attention.vertex_attention_reference, lambda: None,
                           lambda *a: None, 99, lambda *a: None, lambda q, k, v: f"{q.shape[2]} keys in one chunk")
    monkeypatch.setitem(ak._dispatch._REGISTRY, "vertex_attention", {"reference": ref_impl, "cuda": hi})
    monkeypatch.setitem(ak._dispatch._AVAILABLE_CACHE, ("vertex_attention", "cuda"), None)
    lines = ak.explain_backend("vertex_attention", q, k, v).splitlines()
    assert lines[0] == "vertex_attention: auto -> cuda"
    assert next(x for x in lines if x.strip().startswith("cuda")).endswith("CHOSEN; 5 keys in one chunk")
    assert next(x for x in lines if x.strip().startswith("reference")).endswith("usable, lower priority")


def test_auto_passes_over_a_deferring_backend(monkeypatch):
    """``defer`` steers auto only: a higher-priority backend that defers for these inputs loses to the next usable
    one, is still taken when it is the only usable one, and an explicit request gets it regardless."""
    q, k, v = attention_inputs(1, 4, 4, 5)
    reg = {"reference": ak._dispatch._REGISTRY["vertex_attention"]["reference"]}
    hi = ak._dispatch.Impl("vertex_attention", "cuda", ref_attention.vertex_attention_reference, lambda: None,
                           lambda *a: None, 99, lambda q, k, v: "measured slower at V=5" if q.shape[2] == 5 else None)
    monkeypatch.setitem(ak._dispatch._REGISTRY, "vertex_attention", dict(reg, cuda=hi))
    monkeypatch.setitem(ak._dispatch._AVAILABLE_CACHE, ("vertex_attention", "cuda"), None)
    assert ak._dispatch.resolve("vertex_attention", "auto", q, k, v).backend == "reference"
    assert "deferred (measured slower at V=5)" in ak.explain_backend("vertex_attention", q, k, v)
    assert ak._dispatch.resolve("vertex_attention", "cuda", q, k, v) is hi
    q6 = attention_inputs(1, 4, 4, 6)
    assert ak._dispatch.resolve("vertex_attention", "auto", *q6).backend == "cuda"
    monkeypatch.setitem(ak._dispatch._REGISTRY, "vertex_attention", {"cuda": hi})
    assert ak._dispatch.resolve("vertex_attention", "auto", q, k, v) is hi


def test_compiled_ops_accept_permuted_inputs():
    """The fake impls promise ``empty_like`` strides; a permuted (channels-last) input must still compile and run."""
    g = torch.Generator().manual_seed(11)

    def permuted(*shape):  # (B, C, V) values stored as (B, V, C)
        return torch.randn(shape[0], shape[2], shape[1], generator=g).permute(0, 2, 1).requires_grad_()

    x, q, k, v = permuted(2, 16, 8), permuted(2, 16, 8), permuted(2, 16, 8), permuted(2, 16, 8)
    cond = torch.randn(2, 3, 8, generator=g)
    params = [torch.randn(16, 3, generator=g), torch.randn(16, generator=g), torch.randn(16, 3, generator=g),
              torch.randn(16, generator=g)]

    def f(x, q, k, v):
        y = ak.spadain(x, cond, *params, relu=True, backend=REF)
        return y + ak.vertex_attention(q, k, v, backend=REF)

    torch._dynamo.reset()
    got = torch.compile(f, fullgraph=True)(x, q, k, v)
    grads = torch.autograd.grad(got.square().sum(), (x, q, k, v))
    want = f(x, q, k, v)
    want_grads = torch.autograd.grad(want.square().sum(), (x, q, k, v))
    torch.testing.assert_close(got, want)
    for a, b in zip(grads, want_grads):   # compiled and eager hand the ops gradients in different layouts, so the
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)   # GEMMs sum in different orders: fp32 rounding


@pytest.mark.slow
def test_reference_attention_runs_the_cloth_resolution_in_bounded_memory():
    """V = 27,554 (MG-cloth): the CPU fallback never builds V x V (3 GB in float32 here); it is chunked by
    WORKSPACE_BYTES. Checked against SDPA on a slice of query rows, forward and backward."""
    B, C, V = 1, 16, 27554
    g = torch.Generator().manual_seed(5)
    q, k, v = (torch.randn(B, C, V, generator=g).requires_grad_() for _ in range(3))
    seen = []
    real_bmm = torch.bmm

    def spy(a, b, *args, **kw):
        out = real_bmm(a, b, *args, **kw)
        seen.append(out.numel() * out.element_size())
        return out

    torch.bmm = spy
    try:
        out = ak.vertex_attention(q, k, v, backend=REF)
        out[:, :, :64].sum().backward()
    finally:
        torch.bmm = real_bmm
    assert max(seen) <= ref_attention.WORKSPACE_BYTES, f"largest bmm result {max(seen)} B"
    rows = slice(0, 64)
    want = F.scaled_dot_product_attention(q[:, :, rows].detach().transpose(1, 2), k.detach().transpose(1, 2),
                                          v.detach().transpose(1, 2), scale=1.0).transpose(1, 2)
    torch.testing.assert_close(out[:, :, rows], want, rtol=1e-4, atol=1e-5)
    assert torch.isfinite(q.grad).all() and torch.isfinite(k.grad).all() and torch.isfinite(v.grad).all()
    assert q.grad[:, :, 64:].abs().max() == 0 and q.grad[:, :, :64].abs().max() > 0


def _op_and_fast_path(op_name, args, n_diff):
    """Outputs and input gradients of the functional API's plain eager call (the autograd.Function of
    ``_ops.call``) and of the registered custom op itself, on the same inputs and output gradients."""
    impl = ak._dispatch.resolve(op_name, REF, *args[:3 if op_name == "vertex_attention" else 2])
    results = []
    for fn in (lambda *a: ak._ops.call(impl.fn, *a), impl.fn):
        leaves = [a.detach().clone().requires_grad_() if isinstance(a, torch.Tensor) else a for a in args]
        outs = fn(*leaves)
        g = torch.Generator().manual_seed(1)
        grads = torch.autograd.grad(outs[:n_diff], [t for t in leaves if isinstance(t, torch.Tensor)],
                                    [torch.randn(o.shape, generator=g, dtype=o.dtype) for o in outs[:n_diff]],
                                    allow_unused=True)
        results.append((outs, grads, type(outs[0].grad_fn).__name__))
    return results


@pytest.mark.parametrize("op_name", ["vertex_attention", "spadain", "spadain_dual"])
def test_eager_fast_path_equals_the_custom_op(op_name):
    """``_ops.call`` bypasses the dispatcher in plain eager calls; it must compute, save and differentiate exactly
    what the registered op does (same launchers, same setup_context and backward)."""
    g = torch.Generator().manual_seed(0)
    if op_name == "vertex_attention":
        args, n_diff = [torch.randn(2, 8, 7, generator=g, dtype=torch.float64) for _ in range(3)] + [1.0], 1
    else:
        sets = 1 if op_name == "spadain" else 2
        C = 5
        params = [t for _ in range(sets) for t in (torch.randn(C, 3, generator=g), torch.randn(C, generator=g),
                                                   torch.randn(C, 3, generator=g), torch.randn(C, generator=g))]
        args = [torch.randn(2, C, 7, generator=g), torch.randn(2, 3, 7, generator=g)] + params + [1e-5, True]
        n_diff = sets
    (o1, g1, fn1), (o2, g2, fn2) = _op_and_fast_path(op_name, args, n_diff)
    assert fn1.endswith("_eagerBackward") and "GeneratedBackwardFor" in fn2   # the two paths really differ
    for a, b in zip(o1, o2):
        assert torch.equal(a, b)
    for a, b in zip(g1, g2):
        assert (a is None and b is None) or torch.equal(a, b)


def test_fast_path_leaves_dispatch_modes_and_compile_to_the_op():
    """Under a dispatch mode (and under torch.compile, fake tensors, functorch) the functional API calls the custom
    op, which such a mode must see as one op."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class Record(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.ops = []

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            self.ops.append(str(func))
            return func(*args, **(kwargs or {}))

    x, cond = torch.randn(1, 4, 6), torch.randn(1, 3, 6)
    params = (torch.randn(4, 3), torch.randn(4), torch.randn(4, 3), torch.randn(4))
    with Record() as rec:
        ak.spadain(x, cond, *params, backend=REF)
    assert "aniformer_kernels.spadain_reference.default" in rec.ops
