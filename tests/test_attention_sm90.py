"""The fused attention's Triton kernels compiled for sm_90 on the CPU (no GPU needed; ``tests/ptx_attention.py``
in a process outside the interpreter, which replaces the kernels): every code path of every kernel the launchers
run, in the two dtypes the model sends there (bfloat16; float32 under TF32 as scaled float16, whose kernels write
float32 outputs) and both layouts. The interpreter checks the arithmetic but not what only the GPU compiler sees
(tl.dot operand types, layouts, tensor descriptors, register and shared-memory budgets), and a config that fails to
compile stops the autotuner at its first launch on the device."""

import pytest
from ptx_attention import programs_per_sm
from ptx_loops import run_script

KERNELS = {"_scores_fwd", "_pv_fwd", "_pv_reduce", "_scores_bwd", "_delta_kernel"}
#: The TF32 path also runs its scaled float16 conversions (triton/_scaled_half.py), which are channels-last.
TF32_KERNELS = KERNELS | {"_scale_half"}
#: Channels-first bfloat16 operands are copied channels-last by the tile copy (triton/_layout_copy.py).
CF_KERNELS = KERNELS | {"_copy_tiles"}
#: The tiles each kernel's TMA configs store through tensor descriptors (P'; P and dS); the PV kernel's output
#: goes out by plain stores (channels-first or -last, and its split partials).
TMA_STORES = {"_scores_fwd": 1, "_scores_bwd": 2, "_pv_fwd": 0}


@pytest.mark.slow
@pytest.mark.parametrize("layout", ["cl", "cf"])
@pytest.mark.parametrize("dtype", ["bf16", "tf32"])
def test_fused_attention_kernels_compile_for_sm90(dtype, layout):
    """Each kernel's first config per combination of its boolean meta-parameters (TMA, SCALE_P,
    P_IN_A) compiles for sm_90 at C = 1,024; each kernel keeps at least one config within the H100's 227 KB of
    shared memory per block, and one without register spills; a TMA config's loads (and the score kernels' P', P
    and dS stores) are tensor copies in its PTX, and the other configs have none; and no loop of its SASS writes a
    register that an in-flight wgmma still reads (tests/sass_hazards.py: the PV kernel's P_IN_A loop did, through
    triton 3.6, until it took two MMAs per iteration)."""
    out = run_script("ptx_attention.py", dtype, layout, 1024, 370, "paths")
    kernels, limit = out["kernels"], out["shared_limit"]
    want = TF32_KERNELS if dtype == "tf32" else CF_KERNELS if layout == "cf" else KERNELS
    assert set(kernels) == want, sorted(kernels)
    errors = [(name, r["config"], r["error"]) for name, rs in kernels.items() for r in rs if "error" in r]
    assert not errors, errors
    for name, rs in kernels.items():
        assert any(r["shared"] <= limit for r in rs), (name, rs)
        assert any(r["spill_bytes"] == 0 and r["shared"] <= limit for r in rs), (name, rs)
        for r in rs:
            assert r["wgmma_hazards"] == 0, (name, r)
            tma = "TMA=True" in r["config"]
            assert (r["tma_loads"] > 0) == tma, (name, r)
            assert r["tma_stores"] == (TMA_STORES[name] if tma else 0), (name, r)


@pytest.mark.parametrize("regs,warps,shared,want", [
    (142, 4, 73752, 3),     # the backward's three-stage 64 x 128 TMA tile: registers and shared memory allow 3
    (140, 4, 98336, 2),     # the same tile in four stages: shared memory allows 2
    (246, 4, 98304, 2),     # without TMA: 248 x 128 registers allow 2
    (255, 8, 132656, 1),    # a 128 x 256 PV tile: all registers
    (92, 16, 98328, 1),     # 16 warps at 96 registers: 49,152 of 65,536
    (52, 4, 0, 9),          # the PV reduce kernel: 56 x 128 registers allow 9 (the warps would allow 16)
])
def test_programs_per_sm(regs, warps, shared, want):
    """The occupancy arithmetic the compile reports carry (per_sm), at the register counts and shared memory sizes
    of real sm_90 compiles of these kernels."""
    assert programs_per_sm(regs, warps, shared) == want
