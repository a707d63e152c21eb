"""Compile a Triton SPAdaIN kernel for sm_90 (no GPU needed) and report what its machine code holds: in each loop
of the PTX the cross-thread reduction instructions (``shfl.sync``, ``bar.sync``), and from the cubin the registers
and the stack (spill) bytes per thread. Run as a script, outside TRITON_INTERPRET (the interpreter replaces the
kernels); prints JSON on its last line.

    python tests/ptx_loops.py fwd|bwd BLOCK_C BLOCK_V ACC_TILES(0|1) DUAL(0|1) [PHASE [NUM_WARPS [PARAMS]]]
        -> {"loops": [[shfl, bar], ...], "loads": [[ld.global, cp.async], ...], "regs": int, "spill_bytes": int}
    python tests/ptx_loops.py plan fwd|bwd B C V SETS SMS [PARAMS]
        -> {"plan": [block_c, block_v, num_warps, phases, acc], "phases": {phase: {"regs", "spill_bytes"}}}

The kernels are specialised as they are at run time on a channels-last bf16 x: unit channel strides (constexpr 1),
16-divisible pointers, row strides and C; Cc = 3, ReLU on; by default phase 0 (whole rows), 8 warps and float32
weights and condition (PARAMS ``fp32``, as AniFormer's modules hold them; ``bf16``: in x's dtype, as a caller of
the functional op may pass them); the loops pipelined as the launcher asks for the phase (``spadain._FWD_STAGES``,
``_BWD_DX_STAGES``; ``PTX_LOOPS_PLAIN=1`` in the environment: plain loads, for a before/after). ``plan``
takes the tiling the launcher chooses for a (B, C, V) channels-last bf16 x on a GPU of SMS multiprocessors (SETS
parameter sets) and compiles every phase it launches.
"""

import json
import os
import re
import subprocess
import sys

# Exit status when this triton's compiler API is not the one written against (triton 3.2 and later): the test
# skips then, any other failure is a failure.
API_MISMATCH = 3


def run_script(script: str, *args):
    """``tests/<script> *args`` in a process outside the interpreter (for the tests): its JSON, or a pytest skip
    where this triton cannot compile for sm_90 here (no bundled ptxas, or another compiler API)."""
    import pytest
    import triton
    ptxas = os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin", "ptxas")
    if not os.path.exists(ptxas):
        pytest.skip("this triton has no bundled ptxas (sm_90 compiles need it)")
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    env.setdefault("TRITON_DEFAULT_FP_FUSION", "1")     # triton 3.9 warns when unset; 1 is every version's default
    r = subprocess.run([sys.executable, os.path.join(os.path.dirname(__file__), script), *map(str, args)],
                       capture_output=True, text=True, env=env, timeout=900)
    if r.returncode == API_MISMATCH:
        pytest.skip(r.stdout.strip())
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def loop_counts(ptx: str, ops=("shfl.sync", "bar.sync")):
    """For each loop (the lines between a backward branch and its target label), how many of its lines hold each
    of ``ops``: [shfl.sync, bar.sync] by default."""
    lines = ptx.splitlines()
    labels = {}
    for i, line in enumerate(lines):
        m = re.match(r"^\s*(\$L__BB\d+_\d+):", line)
        if m:
            labels[m.group(1)] = i
    loops = []
    for i, line in enumerate(lines):
        m = re.search(r"bra(?:\.uni)?\s+(\$L__BB\d+_\d+);", line)
        if m and m.group(1) in labels and labels[m.group(1)] < i:
            body = lines[labels[m.group(1)]:i]
            loops.append([sum(op in x for x in body) for op in ops])
    return loops


def _bundled_tool(name: str, args, cubin: bytes):
    """stdout of Triton's bundled CUDA tool ``name`` run with ``args`` on ``cubin`` (written to a temporary file,
    its path the last argument), or None without the tool."""
    import triton
    tool = os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin", name)
    if not os.path.exists(tool):
        return None
    path = os.path.join(os.environ.get("TMPDIR", "/tmp"), f"ptx_loops_{os.getpid()}.cubin")
    with open(path, "wb") as f:
        f.write(cubin)
    out = subprocess.run([tool, *args, path], capture_output=True, text=True).stdout
    os.remove(path)
    return out


def resource_usage(cubin: bytes):
    """(registers, stack bytes) per thread from the bundled cuobjdump; (None, None) without one."""
    out = _bundled_tool("cuobjdump", ["--dump-resource-usage"], cubin)
    if out is None:
        return None, None
    regs, stack = re.search(r"REG:(\d+)", out), re.search(r"STACK:(\d+)", out)
    return (int(regs.group(1)) if regs else None), (int(stack.group(1)) if stack else 0)


def disassemble(cubin: bytes) -> str:
    """The cubin's SASS from the bundled nvdisasm ("" without one)."""
    return _bundled_tool("nvdisasm", ["-c"], cubin) or ""


def main(kind: str, block_c: int, block_v: int, acc: bool, dual: bool, phase: int = 0, num_warps: int = 8,
         params: str = "fp32") -> dict:
    import triton
    from triton.backends.compiler import GPUTarget
    from triton.compiler import ASTSource

    from aniformer_kernels.triton import spadain as ts
    fn = ts._fwd_kernel if kind == "fwd" else ts._bwd_kernel
    names = fn.arg_names
    halves = {"X", "Y", "Y2", "G", "G2", "DX"}
    weights = {"COND", "WG", "BG", "WB", "BB", "WG2", "BG2", "WB2", "BB2"}
    pointers = {n: ("*bf16" if n in halves else f"*{params}" if n in weights else "*fp32") for n in
                halves | weights | {"MEAN", "RSTD", "PSTAT", "PART", "PART2", "PSUM"}}
    consts = dict(CC=3, RELU=True, BLOCK_C=block_c, BLOCK_V=block_v, ONE_TILE=False, DUAL=dual, PHASE=phase,
                  ACC_TILES=acc)
    # the loops' pipeline depths the launcher passes for this phase (PTX_LOOPS_PLAIN=1: none)
    plain = os.environ.get("PTX_LOOPS_PLAIN") == "1"
    if kind == "bwd":
        consts.update(CCP=4, DX_STAGES=1 if plain else ts._BWD_DX_STAGES[phase, bool(dual)])
    else:
        stages = (1, 1) if plain else ts._FWD_STAGES[phase]
        consts.update(STATS_STAGES=stages[0], APPLY_STAGES=stages[1])
    consts.update({n: 1 for n in names if n.startswith("s") and n.endswith("c") and n != "scc"})
    types = dict(pointers, eps="fp32")
    sig = {n: ("constexpr" if n in consts else types.get(n, "i32")) for n in names}
    divisible = [n for n in names if n in pointers] + ["C"] + [
        n for n in names if n.startswith("s") and n.endswith(("v", "b")) and n not in consts]
    try:
        src = ASTSource(fn=fn, signature=sig, constexprs={(names.index(k),): v for k, v in consts.items()},
                        attrs={(names.index(n),): [["tt.divisibility", 16]] for n in divisible})
    except TypeError as exc:
        print(f"triton {triton.__version__}: ASTSource takes other arguments ({exc})")
        sys.exit(API_MISMATCH)
    k = triton.compile(src, target=GPUTarget("cuda", 90, 32), options={"num_warps": num_warps})
    regs, spill = resource_usage(k.asm["cubin"])
    return {"loops": loop_counts(k.asm["ptx"]), "loads": loop_counts(k.asm["ptx"], ("ld.global", "cp.async")),
            "regs": regs, "spill_bytes": spill}


def plan(kind: str, B: int, C: int, V: int, sets: int, sms: int, params: str = "fp32") -> dict:
    """The launcher's tiling for a channels-last bf16 x of (B, C, V) on ``sms`` multiprocessors, and every phase
    it launches compiled as :func:`main` does (a backward's PHASE 2 without ACC_TILES, as the launcher runs it)."""
    import torch

    from aniformer_kernels.triton import spadain as ts
    ts._sms = lambda x: sms
    x = torch.empty(B, V, C, dtype=torch.bfloat16).transpose(1, 2)
    block_c, block_v, _, num_warps, _, _, phases, acc = ts._launch_plan(
        x, **({"tile_sets": sets} if kind == "bwd" else {}))
    out = {}
    for phase in phases:
        r = main(kind, block_c, block_v, acc and not (kind == "bwd" and phase == 2), sets == 2, phase, num_warps,
                 params)
        out[phase] = {"regs": r["regs"], "spill_bytes": r["spill_bytes"]}
    return {"plan": [block_c, block_v, num_warps, list(phases), acc], "phases": out}


if __name__ == "__main__":
    if sys.argv[1] == "plan":
        kind, B, C, V, sets, sms = sys.argv[2:8]
        print(json.dumps(plan(kind, int(B), int(C), int(V), int(sets), int(sms), *sys.argv[8:9])))
    else:
        kind, bc, bv, acc, dual = sys.argv[1:6]
        rest = sys.argv[6:]
        print(json.dumps(main(kind, int(bc), int(bv), acc == "1", dual == "1",
                              *(int(a) for a in rest[:2]), *rest[2:3])))
