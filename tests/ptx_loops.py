"""Compile a Triton SPAdaIN kernel for sm_90 (no GPU needed) and count, in each loop of its PTX, the cross-thread
reduction instructions (``shfl.sync``, ``bar.sync``). Run as a script, outside TRITON_INTERPRET (the interpreter
replaces the kernels); prints one JSON object: ``{"loops": [[shfl, bar], ...], "spill_bytes": int}``.

    python tests/ptx_loops.py fwd|bwd BLOCK_C BLOCK_V ACC_TILES(0|1) DUAL(0|1)

The kernels are specialised as they are at run time on a channels-last bf16 x: unit channel strides (constexpr 1),
16-divisible pointers, row strides and C; phase 0 (whole rows), Cc = 3, ReLU on, 8 warps.
"""

import json
import os
import re
import subprocess
import sys

# Exit status when this triton's compiler API is not the one written against (triton 3.2 and later): the test
# skips then, any other failure is a failure.
API_MISMATCH = 3


def loop_counts(ptx: str):
    """[shfl.sync, bar.sync] between each backward branch and its target label."""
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
            loops.append([sum("shfl.sync" in x for x in body), sum("bar.sync" in x for x in body)])
    return loops


def main(kind: str, block_c: int, block_v: int, acc: bool, dual: bool) -> dict:
    import triton
    from triton.backends.compiler import GPUTarget
    from triton.compiler import ASTSource

    from aniformer_kernels.triton import spadain as ts
    fn = ts._fwd_kernel if kind == "fwd" else ts._bwd_kernel
    names = fn.arg_names
    halves = {"X", "Y", "Y2", "G", "G2", "DX"}
    pointers = {n: ("*bf16" if n in halves else "*fp32") for n in
                halves | {"COND", "WG", "BG", "WB", "BB", "WG2", "BG2", "WB2", "BB2", "MEAN", "RSTD", "PSTAT",
                          "PART", "PART2", "PSUM"}}
    consts = dict(CC=3, RELU=True, BLOCK_C=block_c, BLOCK_V=block_v, ONE_TILE=False, DUAL=dual, PHASE=0,
                  ACC_TILES=acc)
    if kind == "bwd":
        consts["CCP"] = 4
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
    k = triton.compile(src, target=GPUTarget("cuda", 90, 32), options={"num_warps": 8})
    spill = 0
    cuobjdump = os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin", "cuobjdump")
    if os.path.exists(cuobjdump):
        path = os.path.join(os.environ.get("TMPDIR", "/tmp"), f"ptx_loops_{os.getpid()}.cubin")
        with open(path, "wb") as f:
            f.write(k.asm["cubin"])
        out = subprocess.run([cuobjdump, "--dump-resource-usage", path], capture_output=True, text=True).stdout
        os.remove(path)
        m = re.search(r"STACK:(\d+)", out)
        spill = int(m.group(1)) if m else 0
    return {"loops": loop_counts(k.asm["ptx"]), "spill_bytes": spill}


if __name__ == "__main__":
    kind, bc, bv, acc, dual = sys.argv[1:6]
    print(json.dumps(main(kind, int(bc), int(bv), acc == "1", dual == "1")))
