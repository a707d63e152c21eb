"""The fused attention's Triton kernels compiled for sm_90 on the CPU (no GPU needed; ``tests/ptx_attention.py``
in a process outside the interpreter, which replaces the kernels): every code path of every kernel the launchers
run, in the two dtypes the model sends there (bfloat16; float32 under TF32 as scaled float16, whose kernels write
float32 outputs) and both layouts. The interpreter checks the arithmetic but not what only the GPU compiler sees
(tl.dot operand types, layouts, tensor descriptors, register and shared-memory budgets), and a config that fails to
compile stops the autotuner at its first launch on the device."""

import pytest
from ptx_loops import run_script

KERNELS = {"_scores_fwd", "_pv_fwd", "_pv_reduce", "_scores_bwd", "_delta_kernel"}


@pytest.mark.parametrize("layout", ["cl", "cf"])
@pytest.mark.parametrize("dtype", ["bf16", "tf32"])
def test_fused_attention_kernels_compile_for_sm90(dtype, layout):
    """Each kernel's first config per combination of its boolean meta-parameters (TMA, SCALE_P,
    P_IN_A) compiles for sm_90 at C = 1,024; each kernel keeps at least one config within the H100's 227 KB of
    shared memory per block, and one without register spills."""
    out = run_script("ptx_attention.py", dtype, layout, 1024, 370, "paths")
    kernels, limit = out["kernels"], out["shared_limit"]
    assert set(kernels) == KERNELS, sorted(kernels)
    errors = [(name, r["config"], r["error"]) for name, rs in kernels.items() for r in rs if "error" in r]
    assert not errors, errors
    for name, rs in kernels.items():
        assert any(r["shared"] <= limit for r in rs), (name, rs)
        assert any(r["spill_bytes"] == 0 and r["shared"] <= limit for r in rs), (name, rs)
