"""Query-chunked GEMM attention (aniformer_kernels/triton/_chunked.py) against the float64 reference.

CPU (CI): the Triton kernels under TRITON_INTERPRET=1 (set by conftest), GEMMs as torch matmuls, small shapes with
forced small chunks so that several chunks, a masked key tail and padded query rows all run. Every torch.empty /
empty_like inside the launchers is poisoned with NaN, so an element left unwritten (or a padded element read
without masking) shows up as NaN in the result.
Channels-last inputs ((B, C, V) views of (B, V, C) memory) run the in-place path: no padded copy (a copy raises),
channels-last outputs, NaN margins around the inputs' rows and channels never read; mixed layouts fall back.
GPU (marked gpu): C in {512, 1024}, V in {37, 3889, 6890}, bf16/fp16/fp32: error vs float64 at most 2x that of plain
PyTorch (bmm -> softmax -> bmm, autograd) in the same dtype, channels-first and channels-last; large logits; the
memory bound at V = 27,554 in both layouts.
"""

import contextlib
import gc
import math
import warnings
import weakref

import pytest
import torch
import triton
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves

import aniformer_kernels as ak
from aniformer_kernels import config
from aniformer_kernels.reference import attention as ref
from aniformer_kernels.triton import _chunked, _pv_gluon, heuristics
from aniformer_kernels.triton.heuristics import GLUON_PV_CONFIGS, tile_config
from aniformer_kernels.triton import _chunked_bwd_kernels as bwd_kernels
from aniformer_kernels.triton import _chunked_fwd_kernels as fwd_kernels
from torch_flags import matmul_tf32

CUDA = torch.cuda.is_available()
#: The small-shape tests run under the interpreter on CPU, and compiled on the GPU when there is one.
DEV = "cuda" if CUDA else "cpu"


def _ref64(q, k, v, grad, scale):
    q, k, v, grad = (t.double() for t in (q, k, v, grad))
    out, lse = ref._fwd(q, k, v, scale)
    return (out, lse) + tuple(ref._bwd(grad, q, k, v, out, lse.double(), scale))


@contextlib.contextmanager
def _poisoned():
    """torch.empty / empty_like return NaN-filled floating tensors inside the block (the launchers only)."""
    empty, empty_like = torch.empty, torch.empty_like

    def fill(t):
        return t.fill_(float("nan")) if t.is_floating_point() else t

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(torch, "empty", lambda *a, **kw: fill(empty(*a, **kw)))
        mp.setattr(torch, "empty_like", lambda *a, **kw: fill(empty_like(*a, **kw)))
        yield


def _inputs(B, C, Cv, V, dtype=torch.float32, device=DEV, logit_std=1.0, seed=0):
    g = torch.Generator(device="cpu").manual_seed(seed)
    amp = math.sqrt(logit_std) / C ** 0.25          # q_i . k_j ~ N(0, logit_std^2)
    q = (torch.randn(B, C, V, generator=g) * amp).to(device, dtype)
    k = (torch.randn(B, C, V, generator=g) * amp).to(device, dtype)
    v = torch.randn(B, Cv, V, generator=g).to(device, dtype)
    grad = torch.randn(B, Cv, V, generator=g).to(device, dtype)
    return q, k, v, grad


def _run(q, k, v, grad, scale, fused=None, **kw):
    """Forward and backward of the chunked launchers, with every buffer they allocate poisoned."""
    with _poisoned():
        out, lse = _chunked.chunked_forward(q, k, v, scale, fused=fused, **kw)
        return (out, lse) + tuple(_chunked.chunked_backward(grad, q, k, v, out, lse, scale, fused=fused, **kw))


NAMES = ("out", "lse", "dq", "dk", "dv")


@pytest.mark.parametrize("B,C,Cv,V,chunk,scale", [
    (2, 16, 32, 1, None, 0.7),   # a single key
    (2, 32, 16, 7, None, 0.7),   # Cv < C, one group of both batch elements
    (2, 64, 32, 37, None, -0.5),  # a negative scale: the key mask must not flip sign with it
    (2, 16, 48, 130, 64, 0.7),   # three chunks, the last with 2 valid rows and 62 padded ones
    (3, 32, 32, 130, None, 1.0),  # whole batch elements grouped into one GEMM
])
def test_matches_float64_reference(B, C, Cv, V, chunk, scale):
    q, k, v, grad = _inputs(B, C, Cv, V, logit_std=3.0)
    got = _run(q, k, v, grad, scale, chunk=chunk)
    want = _ref64(q, k, v, grad, scale)
    for name, a, b in zip(NAMES, got, want):
        assert a.dtype == (torch.float32 if name == "lse" else q.dtype), name
        assert a.shape == b.shape, name
        assert torch.isfinite(a).all(), name
        _close(a, b, 1e-4)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
@pytest.mark.parametrize("B,C,Cv,V,chunk", [
    (2, 16, 32, 1, None),      # a single key
    (2, 48, 16, 37, None),     # C not a multiple of the channel block, Cv < C
    (2, 16, 48, 130, 64),      # three chunks, the last with 2 valid rows; Cv > C
    (3, 32, 32, 130, None),    # whole batch elements grouped
])
def test_fused_score_kernels(B, C, Cv, V, chunk, dtype):
    """The fused score kernels (the GPU's path for half dtypes: forward P' + per-tile statistics, then PV with lse;
    backward S, dP, P, dS in one kernel) against float64; float16 by the 2x rule against plain PyTorch (the
    interpreter's bfloat16 dot is unusable, see fused_scores). Buffers poisoned: every output element written."""
    q, k, v, grad = _inputs(B, C, Cv, V, dtype=dtype, logit_std=3.0)
    with _poisoned():
        out, lse = _chunked.chunked_forward(q, k, v, 0.7, chunk=chunk, fused=True)
        got = (out, lse) + tuple(_chunked.chunked_backward(grad, q, k, v, out, lse, 0.7, chunk=chunk, fused=True))
    want = _ref64(q, k, v, grad, 0.7)
    plain = _plain(q, k, v, grad, 0.7)
    for name, a, b, p in zip(NAMES, got, want, plain):
        assert a.dtype == (torch.float32 if name == "lse" else dtype) and a.shape == b.shape, name
        assert torch.isfinite(a).all(), name
        if dtype == torch.float32:
            _close(a, b, 1e-4)
        else:   # max error; the floor covers rounding noise where the answer is 0 (dq, dk at V = 1)
            e, ep = ((t.double() - b).abs().max().item() for t in (a, p))
            assert e <= 2 * ep + 1e-5 * max(b.abs().max().item(), 1.0), (name, e, ep)


def test_fused_scores_rule():
    assert heuristics.fused_scores(torch.bfloat16, torch.device("cuda"))
    assert heuristics.fused_scores(torch.float16, torch.device("cuda"))
    for tf32 in (False, True):    # TF32 measured slower fused (41 vs 154 TFLOP/s): the GEMM path either way
        with matmul_tf32(tf32):
            assert not heuristics.fused_scores(torch.float32, torch.device("cuda"))
    assert not heuristics.fused_scores(torch.bfloat16, torch.device("cpu"))
    # Its chunks are over twice as tall for the same workspace (S and dP never stored; equal chunks round it).
    assert heuristics.plan(6, 1024, 1024, 6890, torch.bfloat16, True, fused=True)[1] >= \
        2 * heuristics.plan(6, 1024, 1024, 6890, torch.bfloat16, True)[1]
    assert heuristics.forward_rows(6, 512, 512, 6890, torch.bfloat16)[1] >= \
        2 * heuristics.plan(6, 512, 512, 6890, torch.bfloat16)[1]


def test_forward_chunks_tile_the_packed_rows_in_whole_waves():
    """forward_chunks at AniFormer's shapes on an H100's 132 SMs, and that any plan tiles the packed rows exactly:
    consecutive, whole row blocks, none longer than n. V = 6,890, B = 6 channels-last: 36 blocks of 128 rows fit
    the workspace; 33 per chunk make ten chunks of whole waves at C = 1,024 and 512 (whole elements of 27 blocks:
    twelve). V = 27,554: the workspace's 1,152 rows, one wave each whatever m, so the fewest chunks. V = 3,889:
    three chunks of two whole elements, as the element groups before. The CPU (sms = 0) and forced chunks: n rows
    each."""
    def chunks(B, C, V, cl=True, sms=132):
        g, n = heuristics.forward_rows(B, C, C, V, torch.bfloat16, channels_last=cl)
        return g, n, heuristics.forward_chunks(g * heuristics.round_up(V, 128), n, C, sms)
    g, n, ch = chunks(6, 1024, 6890)
    assert (g, n) == (6, 36 * 128) and [r for _, r in ch] == [33 * 128] * 9 + [27 * 128]
    assert [r for _, r in chunks(6, 512, 6890)[2]] == [33 * 128] * 9 + [27 * 128]
    assert [r for _, r in chunks(6, 1024, 3889)[2]] == [62 * 128] * 3
    g, n, ch = chunks(6, 1024, 6890, cl=False)    # copies of the whole batch (COPY_BYTES): the channels-last plan
    assert g == 6 and [r for _, r in ch] == [33 * 128] * 9 + [27 * 128]
    g, n, ch = chunks(6, 1024, 27554, cl=False)   # one element's copies fill the budget: one element per group
    assert g == 1 and n == 1152
    g, n, ch = chunks(6, 1024, 27554)
    assert n == 1152 and len(ch) == 6 * 216 // 9
    assert [r for _, r in chunks(6, 1024, 6890, sms=0)[2]] == [36 * 128] * 9
    for total, n, cv, sms in [(128, 128, 16, 0), (6 * 6912, 4608, 1024, 132), (3 * 256, 384, 48, 132),
                              (5 * 128, 1 << 20, 512, 108), (7 * 384, 256, 64, 0)]:
        ch = heuristics.forward_chunks(total, n, cv, sms)
        assert [f for f, _ in ch] == [sum(r for _, r in ch[:i]) for i in range(len(ch))]
        assert sum(r for _, r in ch) == total and all(r % 128 == 0 and r <= n for _, r in ch), (total, n, ch)


def test_forward_chunks_never_cost_more_waves_than_element_chunks():
    """By forward_chunks' own wave count, the packed plan never needs more PV waves than the plans it replaced
    (equal chunks within each element, or groups of whole elements where one fits the workspace), nor more
    launches for as many waves, over V up to 30,000, B up to 6, C = 512 and 1,024, 108 and 132 SMs."""
    rb = 128

    def waves(chunks, cv, sms):
        return sum(-(-r * cv // (heuristics.PV_WAVE_ELEMENTS * sms)) for _, r in chunks)
    for sms in (108, 132):
        for C in (512, 1024):
            for B in (1, 2, 6):
                for V in [*range(1, 30000, 997), 3889, 6890, 27554]:
                    g, n = heuristics.forward_rows(B, C, C, V, torch.bfloat16, channels_last=True)
                    R = heuristics.round_up(V, rb)
                    if n >= R:       # groups of k whole elements
                        k = n // R
                        old = [(e, min(k * R, B * R - e)) for e in range(0, B * R, k * R)]
                    else:            # equal whole-block chunks within each element
                        step = -(-(R // rb) // -(-R // n)) * rb
                        old = [(e + f, min(step, R - f)) for e in range(0, B * R, R) for f in range(0, R, step)]
                    new = heuristics.forward_chunks(B * R, n, C, sms)
                    assert (waves(new, C, sms), len(new)) <= (waves(old, C, sms), len(old)), (sms, C, B, V)


@pytest.mark.parametrize("split", [None, 3])
@pytest.mark.parametrize("cl", [False, True], ids=["channels-first", "channels-last"])
def test_fused_forward_chunks_across_batch_elements(cl, split):
    """Chunks of 384 packed rows at V = 130 (256 packed rows per element): a chunk holds the end of one element and
    the start of the next (channels-last, where the group is the whole batch; channels-first groups of one element
    each), every element's rows 130..256 padding; out and lse against float64, buffers poisoned, also with the PV
    key range split."""
    B, C, Cv, V = 3, 16, 48, 130
    q, k, v, grad = _inputs(B, C, Cv, V, logit_std=3.0, seed=11)
    args = _channels_last(q, k, v, grad, "transposed")[:3] if cl else (q, k, v)
    with _poisoned():
        got = _chunked.chunked_forward(*args, 0.7, chunk=384, fused=True, split=split)
    for name, a, b in zip(NAMES, got, _ref64(q, k, v, grad, 0.7)[:2]):
        assert torch.isfinite(a).all(), name
        _close(a, b, 1e-4)


@pytest.mark.parametrize("layout", ["channels-first", "transposed"])
@pytest.mark.slow
def test_row_lse_unrolled_loads_give_the_same_bits(layout, monkeypatch):
    """_row_lse (the PV kernels' lse prologue) takes LSE_TILES statistics tiles per iteration, then the rest one by
    one, in the old per-tile order: with LSE_TILES = 4 at V = 1,100 (9 tiles: two unrolled iterations and one
    left over) the fused forward's out and lse equal, bit for bit, those with LSE_TILES = 16 (the remainder loop
    alone), and float64's within the float32 bound; rows past V and past the chunk stay unwritten by lse."""
    q, k, v, grad = _inputs(2, 16, 16, 1100, logit_std=4.0, seed=11)
    args = (q, k, v) if layout == "channels-first" else _channels_last(q, k, v, grad, layout)[:3]
    got = {}
    for tiles in (16, 4):
        monkeypatch.setattr(fwd_kernels, "LSE_TILES", triton.language.constexpr(tiles))
        with _poisoned():
            got[tiles] = _chunked.chunked_forward(*args, 1.0, fused=True, chunk=384)
    assert all(torch.equal(a, b) for a, b in zip(got[16], got[4]))
    for name, a, b in zip(NAMES[:2], got[4], _ref64(q, k, v, grad, 1.0)[:2]):
        _close(a, b, 1e-4)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
@pytest.mark.parametrize("B,C,Cv,V,chunk,layout", [
    (3, 16, 48, 130, 384, "transposed"),    # chunks holding the end of one element and the start of the next
    (2, 32, 16, 37, None, "nan-margins"),   # NaN past the keys, rows and channels: the GEMM reads V keys only
    (2, 16, 32, 1, None, "split"),          # a single key; q and v channel blocks of one buffer
    (2, 64, 32, 7, 128, "transposed"),      # a chunk per element
    (1, 16, 16, 1100, None, "transposed"),  # 9 statistics tiles
    (2, 16, 16, 128, None, "transposed"),   # V a multiple of the row block
])
def test_fused_channels_last_forward_matches_float64(B, C, Cv, V, chunk, layout, dtype):
    """The fused forward on channels-last operands read in place against float64; buffers poisoned, so an unwritten
    element of out or lse or a P' tile left unscaled shows."""
    q, k, v, grad = _inputs(B, C, Cv, V, dtype=dtype, logit_std=3.0, seed=5)
    args = _channels_last(q, k, v, grad, layout)[:3]
    with _poisoned():
        got = _chunked.chunked_forward(*args, 0.7, chunk=chunk, fused=True)
    want = _ref64(q, k, v, grad, 0.7)[:2]
    assert _chunked.channels_last(got[0])
    tol = 1e-4 if dtype == torch.float32 else 2e-3
    for name, a, b in zip(NAMES, got, want):
        assert a.dtype == (torch.float32 if name == "lse" else dtype) and a.shape == b.shape, name
        assert torch.isfinite(a).all(), name
        _close(a, b, tol)


def test_pv_gluon_rejects_what_it_cannot_run():
    """pv names the PV step; "gluon" needs the fused path on channels-last inputs with out in q's dtype, a Hopper
    GPU, half inputs and Cv a multiple of 128: each refusal says which."""
    q, k, v, grad = _inputs(2, 16, 16, 7)
    cq, ck, cv = _channels_last(q, k, v, grad, "transposed")[:3]
    with pytest.raises(ValueError, match="pv must be"):
        _chunked.chunked_forward(cq, ck, cv, 1.0, fused=True, pv="cublas")
    for kw, args in ((dict(fused=False), (cq, ck, cv)), (dict(fused=True, out_dtype=torch.float64), (cq, ck, cv))):
        with pytest.raises(ValueError, match="pv='gluon' needs"):
            _chunked.chunked_forward(*args, 1.0, pv="gluon", **kw)
    # the fused request itself, in either layout: on these CPU tensors, no Hopper (or no Gluon)
    for args in ((cq, ck, cv), (q, k, v)):
        with pytest.raises(ValueError, match="pv='gluon': (it needs a Hopper|triton .* has no Gluon)"):
            _chunked.chunked_forward(*args, 1.0, fused=True, pv="gluon")


def test_default_pv_is_gluon_where_it_can_run(monkeypatch):
    """The forward runs the Gluon PV step where heuristics.gluon_pv_supported and the fused path allow it (on
    channels-first inputs too: the fused path reads channels-last copies of them), else the PV kernel, silently
    (no Hopper here, the GEMM path, a float32 output)."""
    q, k, v, _ = _inputs(2, 16, 16, 37)
    cq, ck, cv = _channels_last(q, k, v, q, "transposed")[:3]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert heuristics.default_pv(cq, cv, True, True, cq.dtype) == "kernel"        # CPU tensors: not Hopper
        seen = []
        monkeypatch.setattr(heuristics, "gluon_pv_supported",
                            lambda q, v, in_place=True: seen.append(in_place) or (True, ""))
        assert heuristics.default_pv(cq, cv, True, True, cq.dtype) == "gluon"
        assert heuristics.default_pv(cq, cv, False, True, cq.dtype) == "kernel"       # the GEMM path
        assert heuristics.default_pv(q, v, True, False, q.dtype) == "gluon"           # channels-first: copies
        assert seen == [True, False]                       # a copy is TMA-ready by construction, v in place is not
        assert heuristics.default_pv(cq, cv, True, True, torch.float64) == "kernel"   # another output dtype


def test_two_pass_softmax(monkeypatch):
    """Rows longer than ONE_PASS_MAX take the online two-pass softmax (forced here at a small V)."""
    monkeypatch.setattr(heuristics, "ONE_PASS_MAX", 64)
    monkeypatch.setattr(heuristics, "TWO_PASS_BLOCK", 64)
    q, k, v, grad = _inputs(2, 16, 16, 150, logit_std=5.0)
    with _poisoned():
        got = _chunked.chunked_forward(q, k, v, 1.0, chunk=64)
    want = _ref64(q, k, v, grad, 1.0)
    for name, a, b in zip(NAMES[:2], got, want):
        _close(a, b, 1e-4)


def test_large_logits_no_nan():
    """|q.k| in the hundreds (unscaled features): exact max subtraction, nothing overflows."""
    q, k, v, grad = _inputs(2, 64, 32, 37, logit_std=300.0)
    got = _run(q, k, v, grad, 1.0, chunk=64)
    want = _ref64(q, k, v, grad, 1.0)
    assert want[1].abs().max() > 100                                # the logits really are large
    for name, a, b in zip(NAMES, got, want):
        assert torch.isfinite(a).all(), name
        _close(a, b, 1e-3)


def test_strided_inputs():
    """Inputs that are views (V not the innermost dense axis) are read correctly."""
    q, k, v, grad = _inputs(2, 32, 16, 37)
    qs = q.transpose(1, 2).contiguous().transpose(1, 2)             # (B, C, V) with stride(2) = C
    vs = torch.cat([v, v], dim=1)[:, ::2]                           # every other channel
    got = _run(qs, k, vs, grad, 1.0)
    want = _ref64(q, k, vs, grad, 1.0)
    for name, a, b in zip(NAMES, got, want):
        _close(a, b, 1e-4)


@pytest.mark.parametrize("layout", ["channels-first", "split"])
def test_bfloat16_within_twice_plain_error(layout, monkeypatch):
    """bf16 inputs: error vs float64 at most 2x that of the reference computed from the same bf16 inputs (GEMM path;
    channels-last: float32 scores written into the aligned buffers from bf16 operands in place)."""
    q, k, v, grad = _inputs(2, 32, 32, 130, dtype=torch.bfloat16, logit_std=4.0)
    args = (q, k, v, grad)
    if layout != "channels-first":
        args = _channels_last(q, k, v, grad, layout)
        _no_padding(monkeypatch)
    got = _run(*args, 1.0, chunk=64)
    want = _ref64(q, k, v, grad, 1.0)
    plain = _plain(q, k, v, grad, 1.0)
    for name, a, b, p in zip(NAMES, got, want, plain):
        assert a.dtype == (torch.float32 if name == "lse" else torch.bfloat16), name
        assert _err(a, b) <= 2 * _err(p, b) + 1e-6, name


def test_plan_respects_workspace():
    for B, C, Cv, V in [(6, 1024, 1024, 6890), (6, 512, 512, 27554), (6, 1024, 1024, 3889), (2, 256, 256, 10**5)]:
        for dtype in (torch.bfloat16, torch.float32):
            for backward in (False, True):
                g, n = heuristics.plan(B, C, Cv, V, dtype, backward)
                Vp = -(-V // heuristics.PAD) * heuristics.PAD
                assert n % heuristics.PAD == 0 and 1 <= g <= B and n <= Vp
                per_row = heuristics.per_row_bytes(Vp, C, Cv, dtype, backward)
                assert g * n * per_row <= max(heuristics.WORKSPACE_BYTES, heuristics.PAD * per_row)
                assert g == 1 or n == Vp


class _LiveBytes(TorchDispatchMode):
    """Counts the bytes of the storages that torch ops allocate inside the block (storages of ``keep`` excluded) and
    their peak. Storages die when their last tensor does (finalizer on the preserved storage object); the Triton
    interpreter holds launch arguments in reference cycles, so cycles are collected before each new storage is
    counted (with the pre-existing heap frozen, that collection is cheap)."""

    def __init__(self, keep=()):
        super().__init__()
        self.live = self.peak = 0
        self._seen = {t.untyped_storage()._cdata for t in keep}

    def __enter__(self):
        gc.collect()
        gc.freeze()
        return super().__enter__()

    def __exit__(self, *exc):
        gc.unfreeze()
        return super().__exit__(*exc)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in tree_leaves(out):
            if isinstance(t, torch.Tensor) and t.untyped_storage()._cdata not in self._seen:
                st = t.untyped_storage()
                gc.collect()
                self._seen.add(st._cdata)
                self.live += st.nbytes()
                self.peak = max(self.peak, self.live)
                weakref.finalize(st, self._free, st._cdata, st.nbytes())
        return out

    def _free(self, key, nbytes):
        self.live -= nbytes
        self._seen.discard(key)


@pytest.mark.skipif(CUDA, reason="CPU allocation tracking; the GPU test below measures the CUDA allocator")
@pytest.mark.parametrize("B,C,Cv,V,chunk", [
    (2, 16, 32, 130, 64), (3, 16, 16, 70, None),
    (2, 512, 64, 70, 64),  # (C + Cv) * Vp > the score buffers: a padded copy kept alive past its group shows
])
@pytest.mark.parametrize("fused", [False, True])
@pytest.mark.parametrize("cl", [False, True], ids=["channels-first", "channels-last"])
@pytest.mark.slow
def test_allocations_within_workspace_bytes(B, C, Cv, V, chunk, fused, cl):
    """Peak bytes allocated beyond inputs and outputs <= workspace_bytes: several chunks with float32 dk/dv
    accumulators and padded copies (channels-first; none channels-last), and a group of whole batch elements."""
    q, k, v, grad = _inputs(B, C, Cv, V)
    if cl:
        q, k, v, grad = _channels_last(q, k, v, grad, "transposed")
    ws = dict(chunk=chunk, fused=fused, channels_last=cl)
    # The PV split's float32 partials count too.
    for split, pv in ([(None, "kernel"), (2, "kernel"), (4, "kernel")] if fused else [(None, "kernel")]):
        with _LiveBytes((q, k, v)) as m:
            out, lse = _chunked.chunked_forward(q, k, v, 1.0, chunk=chunk, fused=fused, split=split, pv=pv)
        outputs = out.numel() * out.element_size() + lse.numel() * 4
        assert 0 < m.peak - outputs <= heuristics.workspace_bytes(B, C, Cv, V, q.dtype, False, **ws), (split, pv)
    with _LiveBytes((q, k, v, grad, out, lse)) as m:
        grads = _chunked.chunked_backward(grad, q, k, v, out, lse, 1.0, chunk=chunk, fused=fused)
    outputs = sum(t.numel() * t.element_size() for t in grads)
    assert 0 < m.peak - outputs <= heuristics.workspace_bytes(B, C, Cv, V, q.dtype, True, **ws)


def _channels_last(q, k, v, grad, layout):
    """The same values in channels-last memory: "transposed" -- each the transpose of a contiguous (B, V, C) tensor;
    "split" -- q and v (and k and grad) the two channel blocks of one transposed (B, V, C + Cv) buffer, as from a
    fused projection (row stride C + Cv, batch stride V * (C + Cv)); "nan-margins" -- views of (B, V + 64, C + 8)
    NaN-filled buffers (rows V.. and channels C.. NaN: any unmasked read past the keys, query rows or channels
    turns the result NaN)."""
    if layout == "nan-margins":
        return tuple(_in_nan_margins(t) for t in (q, k, v, grad))
    if layout == "transposed":
        return tuple(_to_channels_last(t) for t in (q, k, v, grad))
    C = q.shape[1]
    qv, kg = _to_channels_last(torch.cat([q, v], dim=1)), _to_channels_last(torch.cat([k, grad], dim=1))
    return qv[:, :C], kg[:, :C], qv[:, C:], kg[:, C:]


def _to_channels_last(t):
    """t's values in a fresh contiguous (B, V, C) tensor, transposed: strides (V*C, 1, C) at any V (.contiguous()
    of the transpose would keep stride(2) = 1 at V = 1)."""
    B, C, V = t.shape
    return torch.empty(B, V, C, dtype=t.dtype, device=t.device).copy_(t.transpose(1, 2)).transpose(1, 2)


def _in_nan_margins(t):
    B, C, V = t.shape
    buf = torch.full((B, V + 64, C + 8), float("nan"), dtype=t.dtype, device=t.device)
    buf[:, :V, :C] = t.transpose(1, 2)
    return buf[:, :V, :C].transpose(1, 2)


def _no_padding(monkeypatch):
    def refuse(x, Vp):
        raise AssertionError(f"padded copy of a {tuple(x.shape)} tensor with strides {x.stride()}")
    monkeypatch.setattr(_chunked, "_padded", refuse)


def _assert_channels_last(t, name):
    B, C, V = t.shape
    assert t.stride() == (V * C, 1, C), (name, t.stride())   # a contiguous (B, V, C) tensor, transposed


@pytest.mark.parametrize("layout", ["transposed", "split", "nan-margins"])
@pytest.mark.parametrize("fused,dtype", [(False, torch.float32), (True, torch.float32), (True, torch.float16)],
                         ids=["gemm-fp32", "fused-fp32", "fused-fp16"])
@pytest.mark.parametrize("B,C,Cv,V,chunk", [
    (2, 16, 16, 1, None),      # a single key
    (2, 32, 32, 7, None),      # one group of both batch elements
    (2, 16, 32, 37, None),     # Cv != C (row stride C + Cv = 48 when split)
    (2, 32, 32, 100, 64),      # two chunks, the second with 36 rows
    (2, 16, 16, 130, 64),      # three chunks, the last with 2 rows: dk/dv accumulated across chunks
    (3, 32, 32, 130, None),    # whole batch elements grouped into one GEMM
])
def test_channels_last_in_place(B, C, Cv, V, chunk, fused, dtype, layout, monkeypatch):
    """Channels-last q, k, v, dO are read in place (a padded copy raises) and out, dq, dk, dv come back channels-last,
    written in place; NaN-poisoned buffers: the masked key tail and the never-written score columns V..Vp are
    not read. Against float64 as the channels-first tests (float16 by the 2x rule against plain PyTorch)."""
    q, k, v, grad = _inputs(B, C, Cv, V, dtype=dtype, logit_std=3.0)
    ql, kl, vl, gl = _channels_last(q, k, v, grad, layout)
    assert all(_chunked.channels_last(t) for t in (ql, kl, vl, gl))
    _no_padding(monkeypatch)
    got = _run(ql, kl, vl, gl, 0.7, fused=fused, chunk=chunk)
    want = _ref64(q, k, v, grad, 0.7)
    plain = _plain(q, k, v, grad, 0.7) if dtype != torch.float32 else None
    for idx, (name, a, b) in enumerate(zip(NAMES, got, want)):
        assert a.dtype == (torch.float32 if name == "lse" else dtype) and a.shape == b.shape, name
        assert torch.isfinite(a).all(), name
        if name != "lse":
            _assert_channels_last(a, name)
        if dtype == torch.float32:
            _close(a, b, 1e-4)
        else:
            e, ep = ((t.double() - b).abs().max().item() for t in (a, plain[idx]))
            assert e <= 2 * ep + 1e-5 * max(b.abs().max().item(), 1.0), (name, e, ep)


@pytest.mark.parametrize("grad_layout", ["channels-last", "channels-first"])
def test_key_chunked_backward_is_the_fused_channels_last_path(grad_layout, monkeypatch):
    """Fused, channels-last, several chunks (V = 130, chunks of 64: 2 + 64 + 64 keys): the backward runs key chunks
    (_key_chunked_backward, once) and its dq, dk, dv match float64, with dO channels-last (read in place) or
    channels-first (copied once for both elements); dk and dv are written chunk by chunk (the short chunk's GEMMs
    over 64 rows, the next chunk overwriting the extra ones), dq from its accumulator, which the short chunk's
    GEMM writes over 64 keys deep (the 62 past its keys multiply zeros of dS: one GEMM, no 2-key tail) and the
    other chunks add to."""
    calls, gemm_rows = [], []
    key_chunked = _chunked._key_chunked_backward
    monkeypatch.setattr(_chunked, "_key_chunked_backward", lambda *a, **kw: calls.append(1) or key_chunked(*a, **kw))
    bmm = torch.bmm
    monkeypatch.setattr(torch, "bmm", lambda a, b, **kw: gemm_rows.append(a.shape[1:]) or bmm(a, b, **kw))
    q, k, v, grad = _inputs(2, 16, 24, 130, logit_std=3.0, seed=3)
    ql, kl, vl, gl = _channels_last(q, k, v, grad, "transposed")
    got = _run(ql, kl, vl, gl if grad_layout == "channels-last" else grad, 0.7, fused=True, chunk=64)
    assert calls == [1]
    # the dv and dk GEMMs (keys x V) of every chunk, the 2-key one first, on whole 64-row blocks
    assert [r for r, _ in gemm_rows if r != 130] == [64] * 12, gemm_rows
    assert [rk for rk in gemm_rows if rk[0] == 130] == [(130, 64)] * 2, gemm_rows    # dq: the first chunk's
    for name, a, b in zip(NAMES, got, _ref64(q, k, v, grad, 0.7)):
        _close(a, b, 1e-4)


def test_workspace_variable_sets_the_chunks(monkeypatch):
    """ANIFORMER_KERNELS_WORKSPACE_MIB replaces the 64 MiB chunk-buffer bound: at V = 6,890, B·T = 6, C = 1,024,
    bf16, 256 MiB cut the fused forward into three chunks instead of ten and give the backward one chunk per
    element instead of four key chunks; the reference's query chunks follow it too. A value that is not a
    positive whole number fails at the call, naming the variable."""
    bf = torch.bfloat16

    def fwd_chunks():
        g, n = heuristics.forward_rows(6, 1024, 1024, 6890, bf, channels_last=True)
        return len(heuristics.forward_chunks(g * heuristics.round_up(6890, 128), n, 1024, 132))
    monkeypatch.delenv(config.WORKSPACE_ENV, raising=False)
    assert heuristics.chunk_workspace() == heuristics.WORKSPACE_BYTES == 64 * 2**20
    assert fwd_chunks() == 10 and heuristics.plan(6, 1024, 1024, 6890, bf, True, fused=True) == (1, 1728)
    assert ref._chunk(6, 6890) == 64 * 2**20 // (4 * 6 * 6890)       # float32 score rows of the whole batch
    monkeypatch.setenv(config.WORKSPACE_ENV, " 256 ")
    assert heuristics.chunk_workspace() == 256 * 2**20
    assert fwd_chunks() == 3 and heuristics.plan(6, 1024, 1024, 6890, bf, True, fused=True) == (1, 6912)
    assert ref._chunk(6, 6890) == 256 * 2**20 // (4 * 6 * 6890)
    for bad in ("0", "-5", "1.5", "lots"):
        monkeypatch.setenv(config.WORKSPACE_ENV, bad)
        with pytest.raises(ValueError, match=config.WORKSPACE_ENV):
            heuristics.chunk_workspace()
        with pytest.raises(ValueError, match=config.WORKSPACE_ENV):
            ak.vertex_attention(*(torch.randn(1, 4, 7) for _ in range(3)), backend="reference")


def test_describe_names_the_chunks(monkeypatch):
    """The triton backend's account of a call (``explain_backend`` adds it to the chosen line): the chunked
    attention's forward and backward chunk counts from the plan, the bound and the variable that sets it, and
    whether the operands are read in place; at 256 MiB the same inputs take fewer chunks."""
    from aniformer_kernels.triton import attention as triton_attention
    monkeypatch.delenv(config.WORKSPACE_ENV, raising=False)
    q = torch.empty(6, 1024, 6890)
    g, n = heuristics.plan(6, 1024, 1024, 6890, torch.float32, False)
    chunks = -(-6 // g) * -(-6890 // n)
    text = triton_attention.describe(q, q, q)
    assert text.startswith(f"chunked, GEMM scores: forward {chunks} chunks, backward {chunks} chunks;"), text
    assert f"<= 64 MiB ({config.WORKSPACE_ENV})" in text and text.endswith("zero-padded, channels-first")
    ql = _to_channels_last(q)
    assert triton_attention.describe(ql, ql, ql).endswith("operands read in place (channels-last)")
    monkeypatch.setenv(config.WORKSPACE_ENV, "256")
    g, n = heuristics.plan(6, 1024, 1024, 6890, torch.float32, False)
    assert -(-6 // g) * -(-6890 // n) < chunks
    assert f"forward {-(-6 // g) * -(-6890 // n)} chunks" in triton_attention.describe(q, q, q)
    small = torch.empty(2, 256, 10, dtype=torch.float16)
    assert triton_attention.describe(small, small, small) == "the flash forward (online softmax); the chunked backward"
    one = torch.empty(1, 16, 7)
    assert "forward 1 chunk, backward 1 chunk;" in triton_attention.describe(one, one, one)
    # TF32 on CUDA: the fused kernels' plan for the float16 copies (half the bytes per row of float32's)
    monkeypatch.delenv(config.WORKSPACE_ENV)
    monkeypatch.setattr(heuristics, "forward_algorithm", lambda *a: "scaled-half")
    text = triton_attention.describe(q, q, q)
    assert text.startswith("chunked, TF32 as scaled float16: ") and text.endswith("channels-last float16 copies")
    g, n = heuristics.plan(6, 1024, 1024, 6890, torch.float16, True, None, True)
    assert f"backward {-(-6890 // n)} key chunks per element" in text, text


@pytest.mark.parametrize("fused", [False, True])
def test_small_workspace_runs_many_chunks(fused, monkeypatch):
    """With a 1 MiB bound V = 600 (float32, C = 16) runs in several chunks, forward and backward, and matches
    float64 as one chunk does."""
    monkeypatch.setenv(config.WORKSPACE_ENV, "1")
    q, k, v, grad = _inputs(1, 16, 16, 600, logit_std=3.0, seed=5)
    assert heuristics.plan(1, 16, 16, 600, torch.float32, True, fused=fused)[1] < 600
    for name, a, b in zip(NAMES, _run(q, k, v, grad, 1.0, fused=fused), _ref64(q, k, v, grad, 1.0)):
        _close(a, b, 1e-4)


def test_backward_copy_groups():
    """The backward's channels-last copies cover as many whole elements as COPY_BYTES holds, in whole compute
    groups: at V = 6,890, B = 6 in bf16 the whole batch at C = 512 (q, k, v, dO: 28 MB per element), four
    elements at C = 1,024; at V = 27,554, C = 1,024 one (226 MB); nothing copied, the whole batch."""
    bf = torch.bfloat16
    assert heuristics.copy_group(6, 4 * 512, 6890, bf, 1) == 6
    assert heuristics.copy_group(6, 4 * 1024, 6890, bf, 1) == 4
    assert heuristics.copy_group(6, 4 * 1024, 6890, bf, 3) == 3       # a multiple of the compute group
    assert heuristics.copy_group(6, 4 * 1024, 27554, bf, 1) == 1
    assert heuristics.copy_group(6, 4 * 1024, 27554, bf, 2) == 2      # never less than the compute group
    assert heuristics.copy_group(6, 0, 6890, bf, 1) == 6


def _count_copies(monkeypatch):
    """Counts of the launchers' operand copies, by kind: "padded" (the GEMM path's zero-padded channels-first
    copies) and "channels_last" (the fused path's copies, and a channels-last copy of dO)."""
    calls = {"padded": 0, "channels_last": 0}
    padded, cl_copy = _chunked._padded, _chunked._channels_last_copy

    def count(kind, fn):
        return lambda *a: calls.__setitem__(kind, calls[kind] + 1) or fn(*a)
    monkeypatch.setattr(_chunked, "_padded", count("padded", padded))
    monkeypatch.setattr(_chunked, "_channels_last_copy", count("channels_last", cl_copy))
    return calls


@pytest.mark.parametrize("fused", [False, True])
def test_channels_first_inputs_are_copied(fused, monkeypatch):
    """Channels-first inputs at V % 64 != 0: the GEMM path makes its zero-padded copies and returns contiguous
    outputs; the fused path reads channels-last copies and returns channels-last outputs. chunk=64 makes groups of
    one element, but the fused path's channels-last copies of both elements fit ``COPY_BYTES``, so it copies each
    operand once: q, k, v forward and q, k, v, dO backward; the GEMM path pads them per element."""
    calls = _count_copies(monkeypatch)
    q, k, v, grad = _inputs(2, 16, 32, 37)
    got = _run(q, k, v, grad, 1.0, fused=fused, chunk=64)
    kind, other = ("channels_last", "padded") if fused else ("padded", "channels_last")
    assert calls[kind] == (3 + 4 if fused else 2 * 3 + 2 * 4) and calls[other] == 0, calls
    for name, a, b in zip(NAMES, got, _ref64(q, k, v, grad, 1.0)):
        if name != "lse":
            assert _chunked.channels_last(a) if fused else a.is_contiguous(), name
        _close(a, b, 1e-4)


@pytest.mark.parametrize("fused", [False, True])
@pytest.mark.parametrize("mixed", ["k", "grad", "misaligned-rows"])
def test_mixed_layouts_fall_back(mixed, fused, monkeypatch):
    """Not all operands channels-last: copies, matching the reference. "k": k channels-first, q, v, dO
    channels-last; "grad": only dO channels-first (q, k, v are read in place: the backward copies dO channels-last,
    outputs channels-last); "misaligned-rows": q and v split from a (B, V, C + Cv + 4) buffer (row stride not a
    multiple of 8). (forward, backward) copies per copy group: chunk=64 makes compute groups of one element, and the
    GEMM path pads q, k, v and dO per element; the channels-last copies of both elements fit ``COPY_BYTES``, one
    copy group. The fused forward copies q, k, v; the fused backward only the operands that are not channels-last
    (k; q and v split from a misaligned buffer), as the channels-last backward copies dO."""
    calls = _count_copies(monkeypatch)
    B, C, Cv, V = 2, 16, 32, 37
    q, k, v, grad = _inputs(B, C, Cv, V, logit_std=3.0)
    ql, kl, vl, gl = _channels_last(q, k, v, grad, "transposed")
    if mixed == "k":
        args = (ql, k, vl, gl)
    elif mixed == "grad":
        args = (ql, kl, vl, grad)
    else:
        buf = _to_channels_last(torch.cat([q, v, torch.zeros(B, 4, V, device=DEV)], dim=1))
        args = (buf[:, :C], kl, buf[:, C:C + Cv], gl)
        assert not _chunked.channels_last(args[0]) and args[0].stride(2) == C + Cv + 4
    # (forward, backward) copies per copy group: B groups for the padded copies, one for the channels-last ones
    if mixed == "grad":
        want = {"padded": (0, 0), "channels_last": (0, 1)}
    elif fused:
        want = {"padded": (0, 0), "channels_last": (3, 1 if mixed == "k" else 2)}
    else:
        want = {"padded": (3, 4), "channels_last": (0, 0)}
    groups = {"padded": B, "channels_last": 1}
    with _poisoned():
        out, lse = _chunked.chunked_forward(*args[:3], 0.7, fused=fused, chunk=64)
        assert calls == {kind: groups[kind] * f for kind, (f, _) in want.items()}, calls
        grads = _chunked.chunked_backward(args[3], *args[:3], out, lse, 0.7, fused=fused, chunk=64)
        assert calls == {kind: groups[kind] * (f + b) for kind, (f, b) in want.items()}, calls
    if mixed == "grad" or fused:
        for name, t in zip(NAMES[2:], grads):
            _assert_channels_last(t, name)
    for name, a, b in zip(NAMES, (out, lse) + tuple(grads), _ref64(q, k, v, grad, 0.7)):
        assert torch.isfinite(a).all(), name
        _close(a, b, 1e-4)


def test_channels_last_rule():
    x = torch.randn(2, 7, 16).transpose(1, 2)               # (2, 16, 7), strides (112, 1, 16)
    assert _chunked.channels_last(x)
    assert not _chunked.channels_last(x.contiguous())       # channels-first
    buf = torch.randn(2, 7, 40)
    assert _chunked.channels_last(buf.transpose(1, 2)[:, 8:24])      # row stride 40, 32-byte offset
    assert not _chunked.channels_last(buf.transpose(1, 2)[:, 2:18])  # 8-byte offset: not 16-byte aligned
    assert not _chunked.channels_last(torch.randn(2, 7, 20).transpose(1, 2)[:, :16])   # row stride 20 % 8 != 0
    assert not _chunked.channels_last(torch.randn(200).as_strided((2, 16, 7), (56, 1, 8)))  # overlapping rows


# ----------------------------------------------------------------------------------------------------------- helpers

def _plain(q, k, v, grad, scale):
    """Plain PyTorch in the inputs' dtype: bmm -> softmax -> bmm, gradients by autograd."""
    q, k, v = (t.detach().clone().requires_grad_(True) for t in (q, k, v))
    s = torch.bmm(q.transpose(1, 2), k) * scale
    lse = torch.logsumexp(s.float(), dim=-1)
    out = torch.bmm(v, torch.softmax(s, dim=-1).transpose(1, 2))
    out.backward(grad)
    return out.detach(), lse, q.grad, k.grad, v.grad


def _assert_within(got, want, plain, dtype):
    """Each output finite and against float64: float32 within 1e-4, half dtypes by the 2x rule against plain
    PyTorch in the same dtype (max error; the floor covers rounding noise where the answer is 0)."""
    for name, a, b, p in zip(NAMES, got, want, plain):
        assert torch.isfinite(a).all(), name
        if dtype == torch.float32:
            _close(a, b, 1e-4)
        else:
            e, ep = ((t.double() - b).abs().max().item() for t in (a, p))
            assert e <= 2 * ep + 1e-5 * max(b.abs().max().item(), 1.0), (name, e, ep)


def _force_tma_scores(monkeypatch):
    """The fused score kernels (forward and backward) forced to one TMA config each: small tiles under the
    interpreter, Hopper-sized ones on a GPU."""
    stages, m = (2, 64) if CUDA else (1, 32)
    monkeypatch.setattr(fwd_kernels._scores_fwd, "configs",
                        [tile_config(4, stages, BLOCK_M=m, BLOCK_C=16, KEY_TILES=1, TMA=True)])
    monkeypatch.setattr(bwd_kernels._scores_bwd, "configs",
                        [tile_config(4, stages, BLOCK_M=m, BLOCK_N=m, BLOCK_C=16, TMA=True)])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
@pytest.mark.parametrize("cl", [False, True], ids=["channels-first", "channels-last"])
def test_scores_bwd_forced_config(dtype, cl, monkeypatch):
    """The backward's score kernel (P stored before the dP loop) forced as the only config (small tiles under the
    interpreter, Hopper-sized on a GPU, the float32 config's in float32): dq, dk, dv against float64 (the 2x rule
    for float16; float32 within 1e-4), three query chunks channels-first and key chunks channels-last, a masked key
    tail, Cv > C, buffers poisoned."""
    # float32 on a GPU: the float32 config's tiles (128 x 128 x 64 four-byte tiles in three stages would take
    # ~192 KB of shared memory before the P tile's layout conversion, past the H100's 227 KB).
    stages, m, c = ((3, 128, 64) if dtype != torch.float32 else (2, 64, 32)) if CUDA else (1, 32, 16)
    monkeypatch.setattr(bwd_kernels._scores_bwd, "configs",
                        [tile_config(4, stages, BLOCK_M=m, BLOCK_N=m, BLOCK_C=c, TMA=False)])
    q, k, v, grad = _inputs(2, 32, 48, 300, dtype=dtype, logit_std=3.0, seed=11)
    args = _channels_last(q, k, v, grad, "transposed") if cl else (q, k, v, grad)
    got = _run(*args, 0.7, fused=True, chunk=128)
    _assert_within(got, _ref64(q, k, v, grad, 0.7), _plain(q, k, v, grad, 0.7), dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
@pytest.mark.parametrize("cl", [False, True], ids=["channels-first", "channels-last"])
@pytest.mark.parametrize("B,C,Cv,V,chunk", [
    (2, 16, 48, 130, 64),      # three chunks (query chunks channels-first, key chunks channels-last), Cv > C
    (3, 32, 32, 37, None),     # one chunk, whole batch elements grouped, a masked key tail
])
def test_fused_tma_kernels(B, C, Cv, V, chunk, cl, dtype, monkeypatch):
    """Every fused kernel's tiles through tensor descriptors (the TMA configs forced: scores forward and backward,
    PV with P_IN_A): out, lse, dq, dk, dv against float64 (float16 by the 2x rule), buffers poisoned, both layouts;
    the descriptors' zero fill past the rows and keys stands in for the masks, so a tail read past its extent
    would show here."""
    _force_tma_scores(monkeypatch)
    stages, m = (2, 64) if CUDA else (1, 32)
    monkeypatch.setattr(fwd_kernels._pv_fwd, "configs", [tile_config(4, stages, BLOCK_M=m, BLOCK_CV=m, BLOCK_K=64,
                                                                     SCALE_P=True, P_IN_A=True, TMA=True)])
    q, k, v, grad = _inputs(B, C, Cv, V, dtype=dtype, logit_std=3.0, seed=7)
    args = _channels_last(q, k, v, grad, "transposed") if cl else (q, k, v, grad)
    got = _run(*args, 0.7, fused=True, chunk=chunk)
    want = _ref64(q, k, v, grad, 0.7)
    plain = _plain(q, k, v, grad, 0.7)
    _assert_within(got, want, plain, dtype)


@pytest.mark.parametrize("tma", [False, True], ids=["loads", "tma"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
@pytest.mark.parametrize("B,V,chunk,layout", [
    (2, 300, None, "transposed"),       # 3 key tiles: the last program's second tile lies past Vp
    (3, 37, None, "channels-first"),    # 1 key tile, mostly masked keys; padded copies
    (2, 130, 64, "transposed"),         # 2 key tiles, several chunks
])
def test_scores_fwd_two_key_tiles(B, V, chunk, layout, dtype, tma, monkeypatch):
    """_scores_fwd with KEY_TILES = 2 forced (each program one BLOCK_M x 256-key MMA tile whose two 128-key
    statistics tiles are reduced apart): out and lse against float64 and against the one-tile config, buffers
    poisoned, so a statistics column written past the row's last tile (it would land in the next row) or a tile
    reduced over the other's keys shows."""
    stages, m = (2, 64) if CUDA else (1, 32)
    q, k, v, grad = _inputs(B, 16, 32, V, dtype=dtype, logit_std=3.0, seed=V)
    args = (_channels_last(q, k, v, grad, "transposed") if layout == "transposed" else (q, k, v, grad))[:3]
    got = {}
    for tiles in (1, 2):
        monkeypatch.setattr(fwd_kernels._scores_fwd, "configs", [tile_config(4, stages, BLOCK_M=m, BLOCK_C=16,
                                                                            KEY_TILES=tiles, TMA=tma)])
        with _poisoned():
            got[tiles] = _chunked.chunked_forward(*args, 0.7, chunk=chunk, fused=True)
    want = _ref64(q, k, v, grad, 0.7)[:2]
    tol = 1e-4 if dtype == torch.float32 else 2e-3
    for name, a, b, c in zip(NAMES, got[2], want, got[1]):
        assert torch.isfinite(a).all(), name
        _close(a, b, tol)
        _close(a, c, tol)


#: The PV kernel's three ways to form v P^T, P_IN_A also with TMA loads (see fwd_kernels._pv_fwd); the autotuner picks
#: one per shape on a GPU.
PV_VARIANTS = {"scale-p": dict(SCALE_P=True, P_IN_A=False, TMA=False),
               "scale-acc": dict(SCALE_P=False, P_IN_A=False, TMA=False),
               "p-in-a": dict(SCALE_P=True, P_IN_A=True, TMA=False),
               "p-in-a-tma": dict(SCALE_P=True, P_IN_A=True, TMA=True),
               # one step per 128-key tile, two per iteration: an odd tile count leaves the last second step
               # without keys (its alpha 0)
               "p-in-a-k128": dict(SCALE_P=True, P_IN_A=True, TMA=False, BLOCK_K=128)}


@pytest.mark.parametrize("split", [1, 2, 4])
@pytest.mark.parametrize("cl", [False, True], ids=["channels-first", "channels-last"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
@pytest.mark.parametrize("variant", list(PV_VARIANTS))
@pytest.mark.slow
def test_fused_pv_variants(variant, dtype, cl, split, monkeypatch):
    """Each PV variant forced as the only config (small tiles under the interpreter, a Hopper-sized one on a GPU):
    the forward's out and lse against float64 (by the 2x rule for float16), three chunks with a masked key tail,
    Cv > C, both input layouts (channels-first through their channels-last copies; the channels-last output store
    of P_IN_A walks rows x channels; the TMA variant reads the score kernel's q and k tiles through descriptors
    too); with the key range split over 1, 2 (uneven: 2 + 1 of the 3 statistics tiles) and 4 programs (one split
    without keys), summed by _pv_reduce."""
    if CUDA:
        blocks = dict(BLOCK_M=64, BLOCK_CV=64, BLOCK_K=128) if dtype == torch.float32 else \
            dict(BLOCK_M=128, BLOCK_CV=128, BLOCK_K=64)
        cfg = tile_config(4, 2, **{**blocks, **PV_VARIANTS[variant]})
    else:
        cfg = tile_config(4, 1, **{**dict(BLOCK_M=32, BLOCK_CV=32, BLOCK_K=64), **PV_VARIANTS[variant]})
    monkeypatch.setattr(fwd_kernels._pv_fwd, "configs", [cfg])
    if cfg.kwargs["TMA"]:   # the whole forward through tensor descriptors: the score kernel's q and k tiles too
        _force_tma_scores(monkeypatch)
    B, C, Cv, V = 2, 32, 48, 300
    q, k, v, grad = _inputs(B, C, Cv, V, dtype=dtype, logit_std=3.0, seed=5)
    args = _channels_last(q, k, v, grad, "transposed")[:3] if cl else (q, k, v)
    with _poisoned():
        got = _chunked.chunked_forward(*args, 0.7, chunk=128, fused=True, split=split)
    assert got[0].stride(1) == 1
    want = _ref64(q, k, v, grad, 0.7)[:2]
    plain = _plain(q, k, v, grad, 0.7)[:2]
    _assert_within(got, want, plain, dtype)


def test_pv_split_fills_the_gpu_only_where_chunks_are_short():
    """pv_split at AniFormer's chunks on an H100's 132 SMs: at V = 27,554 the workspace leaves 1,152 rows, 72
    (C = 1,024) and 36 (C = 512) output blocks: split 3 (216 and 108 programs, 82 % of one and two waves, against
    55 % and 27 % unsplit); at V = 6,890 (3,456 rows) none: C = 1,024 has 216 blocks, and C = 512's 108 fill 82 %
    of the SMs at every split; a group of whole V = 3,889 elements none. The partials stay within PV_SPLIT_BYTES."""
    assert heuristics.pv_split(1152, 1024, 1, 132) == 3
    assert heuristics.pv_split(1152, 512, 1, 132) == 3
    assert heuristics.pv_split(1058, 1024, 1, 132) == 3
    assert heuristics.pv_split(3456, 1024, 1, 132) == 1
    assert heuristics.pv_split(3456, 512, 1, 132) == 1
    assert heuristics.pv_split(3904, 1024, 2, 132) == 1
    assert heuristics.pv_split(64, 16, 1, 132) == 4                 # one block: as many splits as allowed
    for rows, cv in ((1152, 1024), (64, 4096), (4096, 1024), (8192, 64)):
        s = heuristics.pv_split(rows, cv, 1, 132)
        assert s == 1 or s * rows * cv * 4 <= heuristics.PV_SPLIT_BYTES, (rows, cv, s)
    assert heuristics.pv_split(4096, 1024, 1, 132) == 1           # 128 blocks: 97 %, as much as 2 splits fill


def test_gluon_plan_fills_the_gpu_with_the_widest_tile():
    """gluon_pv_plan at AniFormer's chunks on 132 SMs (B·T = 6): at V = 6,890 (3,456- and 4,224-row chunks) the
    256-channel config unsplit at C = 1,024 (108 and 132 programs) and split in two at C = 512 (108 and 132, as
    many as the 128-channel one unsplit: on that tie the wider tile, which measured faster; its 4,224-row split
    holds 17.3 MB of partials, within PV_SPLIT_BYTES); at V = 27,554 (1,152 rows) three key-range splits of the
    wide config at C = 1,024 (108 programs, against 72 with the narrow one unsplit) and of the narrow one at
    C = 512 (108 against 72 for the wide one split in four). No plan fills less of the GPU than any config
    unsplit, and a config's BLOCK_CV always divides Cv."""
    wide, narrow = GLUON_PV_CONFIGS
    assert wide[2] == 256 and narrow[2] == 128
    assert heuristics.gluon_pv_plan(3456, 1024, 132) == (wide, 1)
    assert heuristics.gluon_pv_plan(4224, 1024, 132) == (wide, 1)
    assert heuristics.gluon_pv_plan(3456, 512, 132) == (wide, 2)    # ties with the narrow one unsplit: the wider wins
    assert heuristics.gluon_pv_plan(4224, 512, 132) == (wide, 2)
    assert heuristics.gluon_pv_plan(1152, 1024, 132) == (wide, 3)
    assert heuristics.gluon_pv_plan(1152, 512, 132) == (narrow, 3)
    assert heuristics.gluon_pv_plan(512, 384, 132)[0] == narrow        # 384 channels: only the 128-channel tile divides
    for rows in (128, 1152, 3456, 4224, 6912):
        for cv in (128, 256, 512, 1024):
            config, split = heuristics.gluon_pv_plan(rows, cv, 132)
            assert cv % config[2] == 0
            fill = heuristics.wave_fill(-(-rows // config[0]) * (cv // config[2]) * split, 132)
            assert all(fill >= heuristics.wave_fill(-(-rows // c[0]) * (cv // c[2]), 132)
                       for c in GLUON_PV_CONFIGS if cv % c[2] == 0), (rows, cv)


@pytest.mark.skipif(_pv_gluon.gluon is None, reason="this triton has no Gluon for Hopper")
@pytest.mark.parametrize("nt,split", [(54, 1), (55, 1), (54, 3), (55, 4), (9, 4), (1, 4), (5, 4)])
def test_gluon_launch_covers_every_tile_once(nt, split):
    """_pv_gluon.launch_args (no launch: shapes only): split s of the grid's third axis sums the statistics tiles
    s * per .. min(nt, (s + 1) * per), which together are each tile exactly once (splits past the end sum none and
    store zero partials), and UNROLL divides every split's step count (the kernel's loop has no remainder: a step
    past its split's end would wait for a load never issued)."""
    config = GLUON_PV_CONFIGS[0]
    rows, vp, V, cv = 256, nt * heuristics.STAT_TILE, nt * heuristics.STAT_TILE - 5, 256
    vg = torch.empty(1, V, cv, dtype=torch.bfloat16).transpose(1, 2)
    p = torch.empty(rows, vp, dtype=torch.bfloat16)
    mt = torch.empty(rows, nt)
    lse = torch.empty(1, V)
    grid, args, kwargs = _pv_gluon.launch_args(vg, p, mt, mt, vg, lse, lse, V, 0, heuristics.round_up(V, 128),
                                               config, split)
    assert grid == (cv // config[2], rows // config[0], split)
    per = dict(zip(_pv_gluon._pv_fwd_gluon.arg_names, args))["per"]
    covered = [t for s in range(split) for t in range(s * per, min(nt, (s + 1) * per))]
    assert covered == list(range(nt))
    steps = heuristics.STAT_TILE // config[1]
    for s in range(split):
        assert max(0, min(per, nt - s * per)) * steps % kwargs["UNROLL"] == 0
    assert kwargs["SPLIT"] == split and kwargs["UNROLL"] in (2, 4)


def _close(a, b, tol):
    """a (any dtype) against the float64 b: |a - b| <= tol * (|b| + max(max|b|, 1)); the floor of 1 is the scale of
    the unit-variance data (at V = 1, dq and dk are 0 up to rounding of terms of that size)."""
    torch.testing.assert_close(a.double(), b.double(), rtol=tol, atol=tol * max(b.abs().max().item(), 1.0))


def _err(a, b):
    """Relative Frobenius error of a against the float64 b."""
    return ((a.double() - b).norm() / b.norm().clamp_min(1e-30)).item()


# --------------------------------------------------------------------------------------------------------------- GPU

@pytest.mark.gpu
@pytest.mark.parametrize("grad_layout", ["channels-first", "channels-last"])
@pytest.mark.parametrize("C", [512, 1024])
def test_gpu_copy_groups_of_the_whole_batch(C, grad_layout):
    """AniFormer's batch, B·T = 6 at V = 6,890, bf16, channels-first q, k, v: the forward copies the whole batch
    at once, the backward its operands in copy groups (all six elements at C = 512; four and two at C = 1,024)
    viewed one element per key-chunked group. Every output within 2x plain bf16's error against float64, and equal
    to the channels-last run's within that error too."""
    assert heuristics.copy_group(6, 4 * C, 6890, torch.bfloat16, 1) == (6 if C == 512 else 4)
    q, k, v, grad = _inputs(6, C, C, 6890, dtype=torch.bfloat16, device="cuda", logit_std=4.0, seed=C)
    g = grad if grad_layout == "channels-first" else _to_channels_last(grad)
    got = _run(q, k, v, g, 1.0)
    in_place = _run(*_channels_last(q, k, v, grad, "transposed"), 1.0)
    want = _ref64(q, k, v, grad, 1.0)
    plain = _plain(q, k, v, grad, 1.0)
    for name, a, c, b, p in zip(NAMES, got, in_place, want, plain):
        assert torch.isfinite(a).all(), name
        limit = 2 * _err(p, b) + 1e-6
        assert _err(a, b) <= limit and _err(a, c.double()) <= limit, (name, _err(a, b), _err(a, c.double()), limit)


@pytest.mark.slow
def test_describe_counts_the_launches_the_drivers_make(monkeypatch):
    """``describe`` counts the chunks from the plan; the drivers walk them. On the fused path (forced on the CPU),
    with a 1 MiB bound that cuts V = 1,000 into several forward chunks and backward key chunks per element, the
    counts it reports equal the score kernels' launches of one forward and one backward (channels-first inputs:
    the forward's copy group and the backward's per-element copies)."""
    from aniformer_kernels.triton import attention as triton_attention
    monkeypatch.setenv(config.WORKSPACE_ENV, "1")
    for module in (heuristics, _chunked):
        monkeypatch.setattr(module, "fused_scores", lambda dtype, device: True)
    launches = {"_scores_fwd": 0, "_scores_bwd": 0}
    for module, name in ((_chunked, "_scores_fwd"), (_chunked, "_scores_bwd")):
        kernel = getattr(module, name)

        class Counted:
            def __getitem__(self, grid, kernel=kernel, name=name):
                launches[name] += 1
                return kernel[grid]
        monkeypatch.setattr(module, name, Counted())
    q, k, v, grad = _inputs(2, 16, 16, 1000, seed=4)
    text = triton_attention.describe(q, k, v)
    out, lse = _chunked.chunked_forward(q, k, v, 1.0)
    forward = launches["_scores_fwd"]
    _chunked.chunked_backward(grad, q, k, v, out, lse, 1.0)
    per_element = launches["_scores_bwd"] // 2
    assert forward > 2 and per_element > 1 and launches["_scores_bwd"] == 2 * per_element, launches
    assert f"forward {forward} chunks, backward {per_element} key chunks per element ({2 * per_element} in all)" \
        in text, (text, launches)


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16, torch.float32], ids=["bf16", "fp16", "fp32"])
@pytest.mark.parametrize("V", [37, 3889, 6890])
@pytest.mark.parametrize("C", [512, 1024])
@pytest.mark.parametrize("fused", [None, False], ids=["default", "gemm-scores"])   # default: fused for half
@pytest.mark.parametrize("layout", ["channels-first", "transposed", "split"])
def test_gpu_error_within_twice_plain(C, V, dtype, fused, layout):
    """Channels-first (the fused path's channels-last copies, the GEMM path's padded copies), and channels-last
    inputs read in place ("transposed": (B, V, C) tensors; "split": q, v and k, dO channel halves of (B, V, 2C)
    buffers). The fused path's outputs are channels-last in either case."""
    if fused is False and dtype == torch.float32:
        pytest.skip("float32 always takes the GEMM score path")
    if layout != "channels-first" and V == 3889:
        pytest.skip("channels-last: V = 37 and 6890 suffice")
    q, k, v, grad = _inputs(2, C, C, V, dtype=dtype, device="cuda", logit_std=4.0, seed=C + V)
    args = (q, k, v, grad) if layout == "channels-first" else _channels_last(q, k, v, grad, layout)
    assert all(_chunked.channels_last(t) for t in args) == (layout != "channels-first")
    got = _run(*args, 1.0, fused=fused)
    want = _ref64(q, k, v, grad, 1.0)
    plain = _plain(q, k, v, grad, 1.0)
    out_cl = layout != "channels-first" or (fused is None and dtype != torch.float32)
    for name, a, b, p in zip(NAMES, got, want, plain):
        assert torch.isfinite(a).all(), name
        if name != "lse":
            assert a.stride(1) == 1 if out_cl else a.is_contiguous(), (name, a.stride())
        assert _err(a, b) <= 2 * _err(p, b) + 1e-6, (name, _err(a, b), _err(p, b))


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16], ids=["bf16", "fp16"])
@pytest.mark.parametrize("V,logit_std", [(37, 4.0), (6890, 4.0), (3889, 200.0)])
@pytest.mark.parametrize("C", [256, 1024])
@pytest.mark.parametrize("layout", ["transposed", "split"])
def test_gpu_pv_gluon_error_within_twice_plain(C, V, logit_std, dtype, layout):
    """The forward with pv="gluon" (the Gluon PV kernel; Hopper only), B = 3 so chunks span elements: out and lse
    within 2x plain PyTorch's error, finite with logits in the hundreds, every element of the poisoned outputs
    written."""
    q, k, v, grad = _inputs(3, C, C, V, dtype=dtype, device="cuda", logit_std=logit_std, seed=C + V)
    args = _channels_last(q, k, v, grad, layout)[:3]
    if not heuristics.gluon_pv_supported(args[0], args[2])[0]:
        pytest.skip(f"pv='gluon': {heuristics.gluon_pv_supported(args[0], args[2])[1]}")
    with _poisoned():
        got = _chunked.chunked_forward(*args, 1.0, fused=True, pv="gluon")
    want = _ref64(q, k, v, grad, 1.0)
    plain = _plain(q, k, v, grad, 1.0)
    for name, a, b, p in zip(NAMES, got, want, plain):
        assert torch.isfinite(a).all(), name
        assert _err(a, b) <= 2 * _err(p, b) + 1e-6, (name, _err(a, b), _err(p, b))


@pytest.mark.gpu
@pytest.mark.parametrize("V", [37, 3889])
@pytest.mark.parametrize("split", [1, 3])
@pytest.mark.parametrize("config", range(len(GLUON_PV_CONFIGS)), ids=lambda i: f"cv{GLUON_PV_CONFIGS[i][2]}")
def test_gpu_pv_gluon_each_config_and_split(config, split, V, monkeypatch):
    """Each of the Gluon PV kernel's configs, unsplit and with its key range split in three (float32 partials,
    then _pv_reduce; at V = 37 two of the splits sum no tiles), forced on a chunked forward at C = 512, B = 3
    (chunks span elements), logits to the hundreds, bf16: out and lse within 2x plain PyTorch's error, every element
    of the poisoned outputs written."""
    q, k, v, grad = _inputs(3, 512, 512, V, dtype=torch.bfloat16, device="cuda", logit_std=100.0, seed=V + split)
    args = _channels_last(q, k, v, grad, "transposed")[:3]
    if not heuristics.gluon_pv_supported(args[0], args[2])[0]:
        pytest.skip(f"pv='gluon': {heuristics.gluon_pv_supported(args[0], args[2])[1]}")
    monkeypatch.setattr(heuristics, "GLUON_PV_CONFIGS", (GLUON_PV_CONFIGS[config],))
    with _poisoned():
        got = _chunked.chunked_forward(*args, 1.0, fused=True, pv="gluon", split=split)
    want = _ref64(q, k, v, grad, 1.0)
    plain = _plain(q, k, v, grad, 1.0)
    for name, a, b, p in zip(NAMES, got, want, plain):
        assert torch.isfinite(a).all(), name
        assert _err(a, b) <= 2 * _err(p, b) + 1e-6, (name, _err(a, b), _err(p, b))


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32])
def test_gpu_large_logits(dtype):
    """Unscaled 1024-dim features: logits in the hundreds; no NaN/inf, and no worse than 2x plain PyTorch."""
    q, k, v, grad = _inputs(2, 1024, 1024, 3889, dtype=dtype, device="cuda", logit_std=200.0, seed=7)
    got = _run(q, k, v, grad, 1.0)
    want = _ref64(q, k, v, grad, 1.0)
    plain = _plain(q, k, v, grad, 1.0)
    assert want[1].abs().max() > 100
    for name, a, b, p in zip(NAMES, got, want, plain):
        assert torch.isfinite(a).all(), name
        assert _err(a, b) <= 2 * _err(p, b) + 1e-6, (name, _err(a, b), _err(p, b))


@pytest.mark.gpu
@pytest.mark.parametrize("layout", ["channels-first", "transposed"])
def test_gpu_fused_forward_c256(layout):
    """The fused float16 forward at C = Cv = 256, V = 6,890, B = 2 as the autotuner runs it: out and lse within 2x
    of plain PyTorch's error. A racing PV config picked for this shape makes channels-last out wrong here (max error
    4.9 against |out| <= 0.11 on the H100; see test_gpu_fused_config_under_load)."""
    if not CUDA:
        pytest.skip("needs CUDA")
    q, k, v, grad = _inputs(2, 256, 256, 6890, dtype=torch.float16, device="cuda", logit_std=4.0, seed=256)
    args = (q, k, v) if layout == "channels-first" else _channels_last(q, k, v, grad, layout)[:3]
    with _poisoned():
        got = _chunked.chunked_forward(*args, 1.0, fused=True)
    want, plain = _ref64(q, k, v, grad, 1.0)[:2], _plain(q, k, v, grad, 1.0)[:2]
    for name, a, b, p in zip(NAMES, got, want, plain):
        assert torch.isfinite(a).all(), name
        assert _err(a, b) <= 2 * _err(p, b) + 1e-6, (name, _err(a, b), _err(p, b))


#: The fused kernels whose autotuner picks per shape; each list's last config is the float32 one.
_FUSED_KERNELS = {"scores_fwd": fwd_kernels._scores_fwd, "pv_fwd": fwd_kernels._pv_fwd,
                  "scores_bwd": bwd_kernels._scores_bwd}
_HALF_CONFIGS = [(name, c) for name, kernel in _FUSED_KERNELS.items() for c in kernel.configs[:-1]]


def _config_id(case):
    name, c = case
    dims = "x".join(str(v) for key, v in c.kwargs.items() if key.startswith("BLOCK")) + (
        f"-k{c.kwargs['KEY_TILES']}" if c.kwargs.get("KEY_TILES", 1) > 1 else "")
    flags = "-".join(key for key, v in c.kwargs.items() if v is True)
    return f"{name}-{dims}-w{c.num_warps}-s{c.num_stages}" + (f"-{flags}" if flags else "")


@pytest.mark.gpu
@pytest.mark.parametrize("case", _HALF_CONFIGS, ids=_config_id)
def test_gpu_fused_config_under_load(case, monkeypatch):
    """Every half config of the three fused kernels, forced, on the shape that exposes a PV race (H100, triton 3.6):
    C = Cv = 256 channels-last float16, B = 2, V = 6,890; the forward kernels with all 13,824 packed rows
    in one chunk (several waves of programs; the PV kernel with its key range unsplit and split in three), the
    backward's score kernel on the default chunks; each run twice, the outputs within 2x of plain PyTorch's error.
    A P_IN_A loop with one MMA per iteration (64 x 256 x 64, 4 warps, 3 stages, both tiles by TMA) fails here in
    every run (a few scattered rows wrong in every channel, different rows each run, sometimes NaN; right with 2 or
    4 stages, 8 warps, or either tile by plain loads, and in the correctness tests of smaller loads): it rewrites the
    P registers of wgmmas still in flight (tests/sass_hazards.py finds that on the CPU). The kernel's two MMAs per
    iteration avoid it."""
    name, config = case
    if not CUDA:
        pytest.skip("needs CUDA")
    if config.kwargs["TMA"] and not heuristics.has_tma(None):
        pytest.skip("a TMA config (sm_90+)")
    monkeypatch.setattr(_FUSED_KERNELS[name], "configs", [config])
    q, k, v, grad = _inputs(2, 256, 256, 6890, dtype=torch.float16, device="cuda", logit_std=4.0, seed=256)
    args = _channels_last(q, k, v, grad, "transposed")
    want, plain = _ref64(q, k, v, grad, 1.0), _plain(q, k, v, grad, 1.0)
    runs = {"pv_fwd": [dict(chunk=13824, split=1), dict(chunk=13824, split=3)],
            "scores_fwd": [dict(chunk=13824)]}.get(name, [{}])
    for kw in runs:
        for _ in range(2):
            with _poisoned():
                out, lse = _chunked.chunked_forward(*args[:3], 1.0, fused=True, **kw)
                grads = (_chunked.chunked_backward(args[3], *args[:3], out, lse, 1.0, fused=True)
                         if name == "scores_bwd" else ())
            for n, a, b, p in zip(NAMES, (out, lse, *grads), want, plain):
                assert torch.isfinite(a).all(), (n, kw)
                assert _err(a, b) <= 2 * _err(p, b) + 1e-6, (n, kw, _err(a, b), _err(p, b))


@pytest.mark.gpu
@pytest.mark.parametrize("backward", [False, True])
@pytest.mark.parametrize("cl", [False, True], ids=["channels-first", "channels-last"])
def test_gpu_memory_bound_long_sequence(backward, cl):
    """V = 27,554: peak memory beyond inputs and outputs stays within workspace_bytes (+ 8 MiB slack); channels-last
    inputs by the bound without padded copies."""
    B, C, V = 2, 1024, 27554
    q, k, v, grad = _inputs(B, C, C, V, dtype=torch.bfloat16, device="cuda", seed=3)
    if cl:
        q, k, v, grad = _channels_last(q, k, v, grad, "transposed")
    out, lse = _chunked.chunked_forward(q, k, v, 1.0)
    if backward:
        _chunked.chunked_backward(grad, q, k, v, out, lse, 1.0)           # warm-up (cuBLAS workspace, kernels)
        outputs_bytes = 3 * q.numel() * q.element_size()
    else:
        outputs_bytes = out.numel() * out.element_size() + lse.numel() * 4
        del out, lse
        _chunked.chunked_forward(q, k, v, 1.0)
    torch.cuda.synchronize()
    base = torch.cuda.memory_allocated()
    torch.cuda.reset_peak_memory_stats()
    if backward:
        res = _chunked.chunked_backward(grad, q, k, v, out, lse, 1.0)
    else:
        res = _chunked.chunked_forward(q, k, v, 1.0)
    torch.cuda.synchronize()
    extra = torch.cuda.max_memory_allocated() - base - outputs_bytes
    bound = heuristics.workspace_bytes(B, C, C, V, q.dtype, backward, fused=heuristics.fused_scores(q.dtype, q.device),
                                     channels_last=cl)
    assert all(torch.isfinite(t).all() for t in res)
    assert extra <= bound + 8 * 2**20, (extra, bound)


@pytest.mark.parametrize("shape", [(1, 1, 1), (2, 16, 37), (3, 80, 130)])
@pytest.mark.parametrize("dtype", [torch.float16, torch.float32, torch.float64])
def test_layout_copy_preserves_values(shape, dtype):
    """The tile copy between layouts (channels-first <-> channels-last, and a channel slice of a wider buffer) is
    exact, tails of the 64 x 64 tiles included; as the triton op's ``like_fake`` copy it returns the input itself
    when the layouts already match."""
    from aniformer_kernels._ops import like_fake
    from aniformer_kernels.triton import _layout_copy
    B, C, V = shape
    x = torch.randn(B, C, V, dtype=torch.float64, device=DEV).to(dtype)
    cl = torch.empty(B, V, C + 8, dtype=dtype, device=DEV).fill_(float("nan")).transpose(1, 2)[:, 4:4 + C]
    _layout_copy.copy_into(cl, x)
    assert torch.equal(cl, x)
    back = like_fake(cl, x, _layout_copy.copy_into)
    assert back.is_contiguous() and torch.equal(back, x)
    assert like_fake(x, x, _layout_copy.copy_into) is x
