"""Where the fused float16 forward goes wrong at C = 256 channels-last (H100, 2026-12-21): per case (layout, out
dtype, forced PV config, chunk, split) the errors of out and lse against float64 and which rows / channels of out
are wrong. Run on a GPU: python bench/diag_fwd_c256.py"""
import contextlib
import os
import sys

import torch

from aniformer_kernels.triton import _chunked

B, V = 2, int(os.environ.get("DIAG_V", 6890))
DEV = "cuda" if torch.cuda.is_available() else "cpu"


def inputs(C, seed=256):
    g = torch.Generator(device="cpu").manual_seed(seed)
    amp = 2.0 / C ** 0.25                     # logits ~ N(0, 4^2)
    q, k = ((torch.randn(B, C, V, generator=g) * amp) for _ in range(2))
    v = torch.randn(B, C, V, generator=g)
    return [t.to(DEV, torch.float16) for t in (q, k, v)]


def ref64(q, k, v):
    s = torch.bmm(q.double().transpose(1, 2), k.double())
    lse = torch.logsumexp(s, -1)
    return torch.bmm(v.double(), torch.softmax(s, -1).transpose(1, 2)), lse


def cl(t):
    return t.transpose(1, 2).contiguous().transpose(1, 2)


def runs(mask):
    """'a-b' ranges of the sorted indices in a boolean mask."""
    idx = torch.nonzero(mask).flatten().tolist()
    out, start = [], None
    for j, x in enumerate(idx):
        if start is None:
            start = x
        if j + 1 == len(idx) or idx[j + 1] != x + 1:
            out.append(f"{start}-{x}")
            start = None
    return out[:8] + (["..."] if len(out) > 8 else [])


@contextlib.contextmanager
def forced_pv(cfg):
    """The PV kernel with cfg as its only config inside the block (cfg None: the autotuner's list)."""
    saved = _chunked._pv_fwd.configs
    if cfg is not None:
        _chunked._pv_fwd.configs = [cfg]
    try:
        yield
    finally:
        _chunked._pv_fwd.configs = saved


def case(name, C, layout, out_dtype, cfg=None, **kw):
    q, k, v = inputs(C)
    want, lse_want = ref64(q, k, v)
    plain = torch.bmm(v, torch.softmax(torch.bmm(q.transpose(1, 2), k), -1).transpose(1, 2))
    args = (q, k, v) if layout == "cf" else tuple(cl(t) for t in (q, k, v))
    with forced_pv(cfg):
        out, lse = _chunked.chunked_forward(*args, 1.0, fused=True, out_dtype=out_dtype, **kw)
        if DEV == "cuda":
            torch.cuda.synchronize()
    best = getattr(_chunked._pv_fwd, "best_config", None)
    err = (out.double() - want).abs()
    perr = (plain.double() - want).abs().max().item()
    bad = err > max(20 * perr, 1e-3)
    rows = bad.any(1)        # (B, V)
    chans = bad.any(2)       # (B, C)
    rel = ((out.double() - want).norm() / want.norm()).item()
    lerr = (lse.double() - lse_want).abs().max().item()
    print(f"{name:34s} out max {err.max().item():.3g} rel {rel:.3g} (plain max {perr:.3g}) lse max {lerr:.3g}"
          f" nan {torch.isnan(out).sum().item()}")
    for b in range(B):
        if rows[b].any():
            print(f"    element {b}: {rows[b].sum().item()} bad rows {runs(rows[b])};"
                  f" {chans[b].sum().item()} bad channels {runs(chans[b])}")
    if cfg is None and best is not None:
        print(f"    tuned pick: {best}")
    sys.stdout.flush()


def main():
    n_sm = torch.cuda.get_device_properties(0).multi_processor_count if DEV == "cuda" else 0
    for C in (256,):
        g, n = _chunked.forward_rows(B, C, C, V, torch.float16, None, True)
        chunks = _chunked.forward_chunks(g * _chunked._round_up(V, 128), n, C, n_sm)
        print(f"C={C} channels-last: g={g} n={n} chunks={chunks} splits="
              f"{[_chunked.pv_split(r, C, 1, n_sm) if n_sm else 1 for _, r in chunks]}")
    pick = dict(BLOCK_M=64, BLOCK_CV=256, BLOCK_K=64, SCALE_P=True, P_IN_A=True)
    f32, f16 = torch.float32, torch.float16
    cfg = lambda tma, w=4, st=3, **b: _chunked._cfg(w, st, **{**pick, **b}, TMA=tma)
    if "time" not in sys.argv[1:]:
        for rep in range(3):
            case(f"cl f32 pick rep{rep}", 256, "cl", f32, cfg(True))
        case("cl f32 pick split=1 one chunk", 256, "cl", f32, cfg(True), chunk=13824, split=1)
        case("cl f16 pick 2 stages one chunk s3", 256, "cl", f16, cfg(True, st=2), chunk=13824, split=3)
        case("cl f16 pick 4 stages one chunk s3", 256, "cl", f16, cfg(True, st=4), chunk=13824, split=3)
        case("cl f16 pick 8 warps one chunk s3", 256, "cl", f16, cfg(True, w=8), chunk=13824, split=3)
        return
    # The forward at the benchmark's shape (C = 1,024, channels-last, B = 6, bf16) with each PV config forced on
    # every chunk: the attention bench's timer (CUDA events, 3 warm-up calls, median of 30, three input sets in turn).
    from attention_chunked_gpu import _time     # bench/, on sys.path when run as a script
    Bt, C = 6, 1024
    sets = []
    for s in range(3):
        g = torch.Generator(device="cpu").manual_seed(s)
        q, k, v = (torch.randn(Bt, V, C, generator=g).to("cuda", torch.bfloat16).transpose(1, 2) * a
                   for a in (C ** -0.25, C ** -0.25, 1.0))
        sets.append((q, k, v))
    q, k, v = sets[0]
    want = torch.bmm(v.float(), torch.softmax(torch.bmm(q.float().transpose(1, 2), k.float()), -1).transpose(1, 2))
    plain = torch.bmm(v, torch.softmax(torch.bmm(q.transpose(1, 2), k), -1).transpose(1, 2))
    perr = ((plain.float() - want).norm() / want.norm()).item()
    flop = 4 * Bt * V * V * C
    print(f"C={C} channels-last bf16 B={Bt}: plain bf16 rel err {perr:.3g}")
    fn = lambda q, k, v: _chunked.chunked_forward(q, k, v, 1.0, fused=True)
    for name, c in (("tuned", None), ("64x256x64 4w 3st tma (the racy pick)", cfg(True)),
                    ("64x256x64 4w 2st tma", cfg(True, st=2)), ("64x256x64 4w 4st tma", cfg(True, st=4)),
                    ("64x256x64 8w 3st tma", cfg(True, w=8)),
                    ("64x256x64 4w 3st", cfg(False)), ("128x256x64 8w 3st tma", cfg(True, 8, BLOCK_M=128)),
                    ("128x256x64 8w 3st", cfg(False, 8, BLOCK_M=128))):
        with forced_pv(c):
            err = ((fn(*sets[0])[0].float() - want).norm() / want.norm()).item()
            ms = _time(fn, sets, 30)
        print(f"  {name:30s} {ms:7.3f} ms  {flop / ms / 1e9:6.1f} TFLOP/s  rel err {err:.3g}")
        sys.stdout.flush()


if __name__ == "__main__":
    main()
