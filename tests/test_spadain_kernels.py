"""The fused SPAdaIN kernels (Triton, CUDA C++) against the reference op in float64: forward, every gradient (dx,
dcond, the four parameter gradients), relu on and off, V = 1 and 7, strided inputs, both Triton code paths (rows in
registers, chunked rows), large constant offsets, argument errors and backend selection, and (compiled for sm_90
without a GPU) that the ACC_TILES variant leaves no warp shuffle in its chunk loops.

On CPU the Triton kernels run under TRITON_INTERPRET=1 (set by conftest.py); the tests marked ``gpu`` run both
backends at real shapes in every dtype, with the 2x rule for low precision: a kernel's error against float64 may be
at most twice that of plain PyTorch (instance_norm, two 1x1 convs, mul, add, relu) in the same dtype."""

import pytest
import torch
import torch.nn.functional as F

import aniformer_kernels as ak
from aniformer_kernels import BackendUnavailableError
from aniformer_kernels.layout import to_channels_last
from aniformer_kernels.triton import spadain as tri_spadain
from spadain_inputs import triton_path  # noqa: F401 - a fixture

GRAD_NAMES = ("x", "cond", "weight_gamma", "bias_gamma", "weight_beta", "bias_beta")


def make_inputs(B, C, V, Cc=3, dtype=torch.float32, device="cpu", seed=0, loc=3.0, scale=2.0):
    g = torch.Generator().manual_seed(seed)
    x = loc + scale * torch.randn(B, C, V, generator=g, dtype=torch.float64)
    cond = torch.randn(B, Cc, V, generator=g, dtype=torch.float64)
    params = [torch.randn(C, Cc, generator=g, dtype=torch.float64) * 0.5, torch.randn(C, generator=g, dtype=torch.float64),
              torch.randn(C, Cc, generator=g, dtype=torch.float64) * 0.5, torch.randn(C, generator=g, dtype=torch.float64)]
    grad_y = torch.randn(B, C, V, generator=g, dtype=torch.float64)
    return [t.to(device=device, dtype=dtype) for t in [x, cond] + params], grad_y.to(device=device, dtype=dtype)


def run(inputs, grad_y, backend, relu, eps=1e-5, cond_grad=True):
    """y and the gradients of sum(y * grad_y) with respect to every input, through the public functional op."""
    leaves = [t.detach().clone().requires_grad_(i != 1 or cond_grad) for i, t in enumerate(inputs)]
    y = ak.spadain(*leaves, eps=eps, relu=relu, backend=backend)
    y.backward(grad_y)
    return y.detach(), [t.grad for t in leaves]


def oracle(inputs, grad_y, relu, eps=1e-5):
    return run([t.double() for t in inputs], grad_y.double(), "reference", relu, eps)


def assert_matches_oracle(inputs, grad_y, backend, relu, tol, cond_grad=True):
    y, grads = run(inputs, grad_y, backend, relu, cond_grad=cond_grad)
    y_ref, grads_ref = oracle(inputs, grad_y, relu)
    assert y.dtype == inputs[0].dtype and y.shape == inputs[0].shape
    torch.testing.assert_close(y.double(), y_ref, rtol=tol, atol=tol)
    for name, gk, gr in zip(GRAD_NAMES, grads, grads_ref):
        if name == "cond" and not cond_grad:
            assert gk is None
            continue
        scale = max(1.0, gr.abs().max().item())
        torch.testing.assert_close(gk.double(), gr, rtol=tol, atol=tol * scale, msg=lambda m: f"d{name}: {m}")


# ---------------------------------------------------------------- Triton (interpreter on CPU)

@pytest.mark.parametrize("V", [1, 7])
@pytest.mark.parametrize("relu", [False, True])
def test_triton_matches_reference(V, relu, triton_path):
    inputs, grad_y = make_inputs(2, 5, V)
    if triton_path != "registers":
        assert tri_spadain._row_tiling(5, V)[2] is (V <= 4)
    assert_matches_oracle(inputs, grad_y, "triton", relu, tol=2e-5)


def test_triton_v1_is_beta_and_zero_dx():
    inputs, grad_y = make_inputs(2, 3, 1)
    y, grads = run(inputs, grad_y, "triton", relu=False)
    x, cond, wg, bg, wb, bb = inputs
    beta = torch.einsum("ok,bkv->bov", wb, cond) + bb[:, None]
    torch.testing.assert_close(y, beta, rtol=1e-6, atol=1e-6)
    assert torch.all(grads[0] == 0)


@pytest.mark.parametrize("Cc", [1, 5])
def test_triton_other_cond_channels(Cc, triton_path):
    inputs, grad_y = make_inputs(2, 6, 11, Cc=Cc, seed=Cc)
    assert_matches_oracle(inputs, grad_y, "triton", relu=True, tol=2e-5)


def test_triton_strided_inputs_and_no_cond_grad(triton_path):
    inputs, grad_y = make_inputs(2, 6, 9, seed=3)
    x, cond = inputs[0], inputs[1]
    # (B, V, C) and (V, B, Cc) storage seen through transposes: no dimension of x or cond is unit-stride in V.
    inputs[0] = x.transpose(1, 2).contiguous().transpose(1, 2)
    inputs[1] = cond.permute(2, 0, 1).contiguous().permute(1, 2, 0)
    assert not inputs[0].is_contiguous() and not inputs[1].is_contiguous()
    grad_y = grad_y.transpose(1, 2).contiguous().transpose(1, 2)
    assert_matches_oracle(inputs, grad_y, "triton", relu=True, tol=2e-5, cond_grad=False)
    # The kernels write y and dx in x's (channels-last) layout themselves: no layout copy is needed after them.
    y, mean, rstd = tri_spadain._fwd(*inputs, 1e-5, True)
    dx = tri_spadain._bwd(grad_y, *inputs, mean, rstd, True, False)[0]
    assert y.stride() == dx.stride() == inputs[0].stride()


def test_channels_last_tiling_keeps_sectors_full_and_the_grid_wide():
    """Channels per program on channels-last x: 32 where the grid still has two programs per SM, fewer (never below
    one 32-byte sector per vertex) where it would not; the row tiles then walk V."""
    assert tri_spadain._cl_block_c(12, 1024, 2, 132) == 32          # 384 programs
    assert tri_spadain._cl_block_c(6, 1024, 2, 132) == 16           # 32 would give 192, under two per SM
    assert tri_spadain._cl_block_c(6, 256, 2, 132) == 16            # 32 would give 48 programs; 16 is one sector
    assert tri_spadain._cl_block_c(6, 256, 4, 132) == 8             # float32: a sector is 8 channels
    assert tri_spadain._cl_block_c(2, 64, 2, 1) == 32               # CPU (sms = 1): 2 programs are enough
    assert tri_spadain._cl_block_c(1, 16, 4, 1) == 8                # one program: down to one sector
    block_c, block_v, one_tile, num_warps = tri_spadain._row_tiling(1024, 6890, 32)
    assert block_c == 32 and block_c * block_v <= min(tri_spadain._MAX_TILE, tri_spadain._CL_TILE) and not one_tile
    assert num_warps <= tri_spadain._CL_WARPS


def test_channels_last_grids_split_v_until_two_programs_per_sm(monkeypatch):
    """Channels-last x with few channel groups: V is cut into slices of whole chunks so that the grid has two
    programs per SM (an H100's 132 here); channels-first x and rows that fit one tile are never split."""
    monkeypatch.setattr(tri_spadain, "_sms", lambda x: 132)
    cl = torch.empty(6, 6890, 256, dtype=torch.bfloat16).transpose(1, 2)         # (B, C, V), channels-last
    block_c, block_v, one_tile, _ = tri_spadain._tiling_for(cl)
    n = tri_spadain._split_v(cl, block_c, block_v, one_tile)
    assert (block_c, n) == (16, 3)                                                 # 96 programs -> 288
    length, ns = tri_spadain._slices(6890, block_v, n)
    assert length % block_v == 0 and ns == 3 and (ns - 1) * length < 6890 <= ns * length
    wide = torch.empty(12, 6890, 1024, dtype=torch.bfloat16).transpose(1, 2)     # 384 programs: enough
    assert tri_spadain._split_v(wide, *tri_spadain._tiling_for(wide)[:3]) == 1
    cf = torch.empty(6, 256, 6890, dtype=torch.bfloat16)
    assert tri_spadain._split_v(cf, 16, 512, False) == 1
    assert tri_spadain._split_v(cl, 16, 512, True) == 1
    assert tri_spadain._slices(6890, 512, 1) == (7168, 1)


def _ptx_loops(*args):
    """``tests/ptx_loops.py *args`` outside the interpreter: its JSON (a skip where sm_90 compiles cannot run)."""
    from ptx_loops import run_script
    return run_script("ptx_loops.py", *args)


@pytest.mark.parametrize("kind, dual", [("fwd", False), ("bwd", False), ("bwd", True)])
def test_acc_tiles_leave_no_cross_thread_reduction_in_the_chunk_loops(kind, dual):
    """The point of ``_ACC_TILES``, checked in the PTX Triton emits for sm_90 (compiled without a GPU, in a process
    outside the interpreter): with it no loop over the V chunks holds a warp shuffle; without it the statistics
    loop does (the control that shows the count finds the reductions)."""
    counts = {acc: _ptx_loops(kind, 16, 128, int(acc), int(dual))["loops"] for acc in (False, True)}
    assert counts[False] and max(shfl for shfl, _ in counts[False]) > 0
    assert counts[True] and all(shfl == 0 for shfl, _ in counts[True])


@pytest.mark.parametrize("phase", [0, 1, 2])
@pytest.mark.parametrize("dual", [False, True])
def test_forward_chunk_loops_prefetch(dual, phase):
    """The forward's chunk loops on channels-last x (ACC_TILES; each phase the launcher runs) are software-pipelined
    in the sm_90 PTX: every load of a chunk goes through cp.async (issued chunks ahead), none is a plain global
    load, which would leave one chunk in flight per program (see ``_FWD_STAGES``). Phase 0 has two chunk loops
    (statistics, apply), phase 1 the statistics one, phase 2 the apply one after the loop over the slices'
    partials, whose three plain loads (n, mean, M2) per slice stay plain."""
    loads = _ptx_loops("fwd", 16, 128, 1, int(dual), phase)["loads"]
    if phase == 2:
        assert loads and loads[0] == [3, 0], loads
        loads = loads[1:]
    assert len(loads) == (2 if phase == 0 else 1), loads
    for ld_global, cp_async in loads:
        assert cp_async > 0 and ld_global == 0, loads


@pytest.mark.parametrize("phase", [0, 2])
@pytest.mark.parametrize("dual", [False, True])
def test_backward_dx_loop_prefetches(dual, phase):
    """The backward's dx pass on channels-last x (its last chunk loop: phase 0 after the statistics pass, phase 2
    after the loop over the slices' two sums) loads through cp.async in the sm_90 PTX where ``_BWD_DX_STAGES``
    pipelines it (one set at phase 2: the H100's measurement) and with plain loads elsewhere; the statistics pass
    (phase 0's first loop) keeps plain loads (a stage more spilled there)."""
    out = _ptx_loops("bwd", 16, 64 if dual else 128, int(phase == 0), int(dual), phase)
    loads = out["loads"]
    piped = tri_spadain._BWD_DX_STAGES[phase, dual] > 1
    assert piped == (phase == 2 and not dual)
    assert len(loads) == 2, loads
    assert loads[0][1] == 0 and loads[0][0] > 0, loads       # statistics pass, or the slices' sums: plain
    assert (loads[1][0] == 0) == piped and (loads[1][1] > 0) == piped, loads       # the dx pass
    assert out["spill_bytes"] <= 128, out       # the bound of test_backward_launch_plans_compile_without_spilling


@pytest.mark.parametrize("C", [512, 1024])
@pytest.mark.parametrize("sets", [1, 2])
def test_forward_launch_plans_prefetch_more_than_they_lose(sets, C, monkeypatch):
    """The pipelined forward at AniFormer's shapes (B·T = 6, V = 6,890, channels-last bf16 x, float32 weights, 132
    SMs), every phase the launcher runs, against the same phase with plain loads, both compiled for sm_90: no spills,
    and chunks in flight per SM (8-warp programs per SM times the deepest loop's chunks ahead) at least the plain
    build's (one chunk per program). A depth whose registers cost more programs than its lookahead gives back
    fails here. (Triton 3.6, the device's: 2 / 1 / 3 / 2 programs per SM for one set and the dual at phase 0 and
    at phase 2, as with plain loads; 3.9 loses a program in some phases, still with more chunks ahead.)"""
    from ptx_attention import programs_per_sm

    def per_sm(regs):       # 8-warp programs, register-bound (the plan's shared memory is not compiled in)
        return programs_per_sm(regs, 8, 0)
    monkeypatch.setenv("PTX_LOOPS_PLAIN", "1")
    plain = _ptx_loops("plan", "fwd", 6, C, 6890, sets, 132, "fp32")
    monkeypatch.setenv("PTX_LOOPS_PLAIN", "0")
    piped = _ptx_loops("plan", "fwd", 6, C, 6890, sets, 132, "fp32")
    assert piped["plan"] == plain["plan"] and piped["plan"][2] == 8, (plain, piped)
    for phase, usage in piped["phases"].items():
        assert usage["spill_bytes"] == 0, (phase, piped)
        ahead = max(s - 1 for s in tri_spadain._FWD_STAGES[int(phase)])
        assert ahead >= 1, phase
        assert per_sm(usage["regs"]) * ahead >= per_sm(plain["phases"][phase]["regs"]), (phase, plain, piped)


@pytest.mark.parametrize("C", [512, 1024])
@pytest.mark.parametrize("sets", [1, 2])
def test_backward_launch_plans_compile_without_spilling(sets, C):
    """Every backward phase the launcher runs at AniFormer's shapes (B·T = 6, V = 6,890, channels-last bf16 x on
    an H100's 132 SMs; C = 512 splits V, 1,024 does not), specialised as the model calls it (float32 weights and
    condition), compiles for sm_90 with at most 128 bytes of stack per thread. The dual backward at 2,048-element
    chunks spills 576 bytes here (triton 3.9) and collapses to 32 registers with 1,976 bytes of stack under
    triton 3.6, which makes it 5x slower in the training profile: its chunks are halved (``_launch_plan``)."""
    out = _ptx_loops("plan", "bwd", 6, C, 6890, sets, 132, "fp32")
    assert out["phases"], out
    for phase, usage in out["phases"].items():
        assert usage["spill_bytes"] is not None and usage["spill_bytes"] <= 128, (phase, out)


def test_triton_large_offset_keeps_float32_accuracy(triton_path):
    inputs, grad_y = make_inputs(1, 4, 64, loc=1e3, scale=1e-2, seed=5)
    y, mean, rstd = tri_spadain.spadain_triton(*inputs, 1e-5, False)
    x64 = inputs[0].double()
    torch.testing.assert_close(mean.double(), x64.mean(2), rtol=1e-7, atol=0)
    # rstd is ~100 here; float32 x itself carries ~3e-5 absolute rounding at 1e3, i.e. ~0.3 % of the std.
    torch.testing.assert_close(rstd.double(), 1 / torch.sqrt(x64.var(2, unbiased=False) + 1e-5), rtol=2e-3, atol=0)


@pytest.mark.parametrize("need_cond_grad", [False, True])
def test_triton_opcheck(need_cond_grad):
    """torch.library's own checks (schema, fake tensors, autograd registration, AOT dispatch) of both Triton ops."""
    inputs, grad_y = make_inputs(2, 3, 5)
    if not need_cond_grad:
        leaves = [t.clone().requires_grad_(i != 1) for i, t in enumerate(inputs)]
        torch.library.opcheck(tri_spadain.spadain_triton, (*leaves, 1e-5, True))
    _, mean, rstd = tri_spadain.spadain_triton(*inputs, 1e-5, True)
    torch.library.opcheck(torch.ops.aniformer_kernels.spadain_triton_backward.default,
                          (grad_y, *inputs, mean, rstd, True, need_cond_grad))


def test_triton_declines_float64_with_reason():
    inputs, _ = make_inputs(1, 2, 3, dtype=torch.float64)
    with pytest.raises(BackendUnavailableError, match="float64"):
        ak.spadain(*inputs, backend="triton")


# ---------------------------------------------------------------- CUDA backend: selection without a GPU

@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-GPU behaviour")
def test_cuda_backend_reports_why_it_cannot_run():
    inputs, _ = make_inputs(1, 2, 3)
    with pytest.raises(BackendUnavailableError, match="backend 'cuda'"):
        ak.spadain(*inputs, backend="cuda")
    assert "cuda" in ak.explain_backend("spadain", inputs[0], inputs[1])


def test_cuda_defers_permuted_x_to_triton():
    """auto leaves a channels-last x to Triton (which reads and writes it in place); a contiguous x stays CUDA's."""
    from aniformer_kernels.cuda import spadain as cuda_spadain
    x, cond = make_inputs(1, 4, 6)[0][:2]
    assert cuda_spadain.defer(x, cond) is None
    assert "not contiguous" in cuda_spadain.defer(x.transpose(1, 2).contiguous().transpose(1, 2), cond)


@pytest.mark.parametrize("dtype,C,V,defers", [
    (torch.float32, 1024, 16385, True),     # the measured shape's regime (V = 27,554): Triton was faster
    (torch.float32, 1024, 16384, False),
    (torch.float32, 512, 27554, False),     # a tie there: cuda keeps it
    (torch.bfloat16, 1024, 27554, False),   # cuda faster at every bf16 shape
])
def test_cuda_defers_long_float32_rows_to_triton(dtype, C, V, defers):
    from aniformer_kernels.cuda import spadain as cuda_spadain
    x, cond = torch.empty(1, C, V, dtype=dtype, device="meta"), torch.empty(1, 3, V, device="meta")
    assert (cuda_spadain.defer(x, cond) is not None) == defers


@pytest.mark.gpu
def test_gpu_auto_picks_triton_for_channels_last():
    inputs, _ = make_inputs(2, 64, 999, device="cuda")
    cl = inputs[0].transpose(1, 2).contiguous().transpose(1, 2)
    assert ak._dispatch.resolve("spadain", "auto", cl, inputs[1]).backend == "triton"
    if "cuda" in ak.available_backends("spadain"):
        assert ak._dispatch.resolve("spadain", "auto", inputs[0], inputs[1]).backend == "cuda"
        assert ak._dispatch.resolve("spadain", "cuda", cl, inputs[1]).backend == "cuda"   # explicit: still runs


@pytest.mark.skipif(torch.version.cuda is not None, reason="needs a CPU build of torch")
def test_cuda_extension_reason_on_cpu_torch():
    from aniformer_kernels.cuda import spadain as cuda_spadain
    assert cuda_spadain.load_extension() is None
    assert "not built" in cuda_spadain.extension_error() and "CPU build" in cuda_spadain.extension_error()


# ---------------------------------------------------------------- GPU

def eager_spadain(x, cond, wg, bg, wb, bb, eps=1e-5, relu=False):
    """Plain PyTorch in the inputs' dtype: what the fused op replaces."""
    y = F.instance_norm(x, eps=eps) * F.conv1d(cond, wg[..., None], bg) + F.conv1d(cond, wb[..., None], bb)
    return torch.relu(y) if relu else y


def max_err(a, b):
    return (a.double() - b.double()).abs().max().item()


GPU_BACKENDS = ["triton", "cuda"]
DTYPES = [torch.float32, torch.bfloat16, torch.float16]


@pytest.mark.gpu
@pytest.mark.parametrize("backend", GPU_BACKENDS)
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("B,C,V", [(2, 16, 2), (2, 24, 7), (3, 64, 6890), (2, 32, 27554)])
@pytest.mark.parametrize("layout", ["first", "last"])
def test_gpu_matches_reference_and_2x_rule(backend, dtype, B, C, V, layout):
    """Channels-last x and grad_y too (the model's layout): the Triton kernels read them in place, with V split
    into slices at these grids (few channel groups), the CUDA kernels through copies."""
    # V = 1 is test_gpu_v1_gives_beta: torch's instance_norm (the eager baseline) refuses a single vertex.
    inputs, grad_y = make_inputs(B, C, V, dtype=dtype, device="cuda", seed=V)
    if layout == "last":
        inputs[0], grad_y = to_channels_last(inputs[0]), to_channels_last(grad_y)
    relu = True
    y, grads = run(inputs, grad_y, backend, relu)
    y_ref, grads_ref = oracle(inputs, grad_y, relu)
    leaves = [t.detach().clone().requires_grad_() for t in inputs]
    y_eager = eager_spadain(*leaves, relu=relu)
    y_eager.backward(grad_y)
    # The floor: one rounding of the largest value in this dtype (eager can be exact where the kernel rounds once).
    ulp = torch.finfo(dtype).eps
    for name, out, ref, eag in [("y", y, y_ref, y_eager.detach())] + [
            (f"d{n}", gk, gr, leaf.grad) for n, gk, gr, leaf in zip(GRAD_NAMES, grads, grads_ref, leaves)]:
        assert out.dtype == eag.dtype, name
        floor = ulp * max(1.0, ref.abs().max().item())
        assert max_err(out, ref) <= 2 * max_err(eag, ref) + floor, (name, max_err(out, ref), max_err(eag, ref))


@pytest.mark.gpu
@pytest.mark.parametrize("backend", GPU_BACKENDS)
def test_gpu_large_offset_keeps_float32_accuracy(backend):
    inputs, grad_y = make_inputs(2, 32, 6890, device="cuda", loc=1e3, scale=1e-2, seed=11)
    y, grads = run(inputs, grad_y, backend, relu=False)
    y_ref, grads_ref = oracle(inputs, grad_y, relu=False)
    y_eager = eager_spadain(*inputs)
    assert max_err(y, y_ref) <= 2 * max_err(y_eager, y_ref) + 1e-6
    assert max_err(y, y_ref) < 5e-2  # |y| ~ a few; float32 x at 1e3 carries ~0.3 % of the std
    torch.testing.assert_close(grads[0].double(), grads_ref[0], rtol=5e-2, atol=5e-2 * grads_ref[0].abs().max().item())


@pytest.mark.gpu
@pytest.mark.parametrize("backend", GPU_BACKENDS)
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_gpu_v1_gives_beta(backend, dtype):
    inputs, grad_y = make_inputs(3, 8, 1, dtype=dtype, device="cuda")
    y, grads = run(inputs, grad_y, backend, relu=False)
    x, cond, wg, bg, wb, bb = [t.double() for t in inputs]
    beta = torch.einsum("ok,bkv->bov", wb, cond) + bb[:, None]
    tol = 1e-6 if dtype == torch.float32 else 2 * torch.finfo(dtype).eps * max(1.0, beta.abs().max().item())
    torch.testing.assert_close(y.double(), beta, rtol=tol, atol=tol)
    # dx = rstd * (dxhat - mean(dxhat) - xhat * ...) is 0 at V = 1 in exact arithmetic; on the GPU the two ways of
    # forming dxhat (elementwise and inside the sum) can differ by an ulp, which rstd = 1/sqrt(eps) amplifies.
    gamma = torch.einsum("ok,bkv->bov", wg, cond) + bg[:, None]
    bound = 4 * torch.finfo(torch.float32).eps * (1e-5) ** -0.5 * (grad_y.double().abs() * gamma.abs()).max()
    assert grads[0].double().abs().max() <= bound


@pytest.mark.gpu
@pytest.mark.parametrize("backend", GPU_BACKENDS)
def test_gpu_other_cond_channels_and_strides(backend):
    inputs, grad_y = make_inputs(2, 40, 999, Cc=5, device="cuda", seed=2)
    inputs[0] = inputs[0].transpose(1, 2).contiguous().transpose(1, 2)
    assert_matches_oracle(inputs, grad_y, backend, relu=True, tol=1e-4)


@pytest.mark.gpu
@pytest.mark.cuda_ext
def test_gpu_bad_inputs_give_clear_errors():
    inputs, _ = make_inputs(2, 8, 50, device="cuda")
    with pytest.raises(BackendUnavailableError, match="float64"):
        ak.spadain(*[t.double() for t in inputs], backend="cuda")
    many, _ = make_inputs(2, 8, 50, Cc=9, device="cuda")
    with pytest.raises(BackendUnavailableError, match="9 channels"):
        ak.spadain(*many, backend="cuda")
    with pytest.raises(ValueError, match="cond is on"):
        ak.spadain(inputs[0], inputs[1].cpu(), *inputs[2:], backend="cuda")
    from aniformer_kernels.cuda import spadain as cuda_spadain
    ext = cuda_spadain.load_extension()
    x, cond, wg, bg, wb, bb = inputs
    with pytest.raises(RuntimeError, match="contiguous"):
        ext.spadain_fwd(x.transpose(1, 2).contiguous().transpose(1, 2), cond, wg, bg, wb, bb, 1e-5, False, 0)
    with pytest.raises(RuntimeError, match="weight_gamma must have shape"):
        ext.spadain_fwd(x, cond, wg[:4].contiguous(), bg, wb, bb, 1e-5, False, 0)
    with pytest.raises(RuntimeError, match="rows must be"):
        ext.spadain_fwd(x, cond, wg, bg, wb, bb, 1e-5, False, 3)


@pytest.mark.gpu
def test_gpu_auto_picks_a_fused_backend():
    inputs, _ = make_inputs(2, 64, 6890, device="cuda")
    chosen = ak._dispatch.resolve("spadain", "auto", inputs[0], inputs[1]).backend
    assert chosen in ("cuda", "triton")
