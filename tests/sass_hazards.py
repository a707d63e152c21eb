"""Find Hopper wgmma register hazards in a kernel's SASS: an instruction that writes a register holding the A
fragment (or the accumulator) of a warpgroup MMA that may still be in flight.

``wgmma.mma_async`` with A in registers reads those registers asynchronously, until a ``wgmma.wait_group`` that
covers it (PTX ISA: touching them before is undefined). In SASS, ``HGMMA ... R24, R152, gdesc[...]`` is issued,
``WARPGROUP.DEPBAR.LE gsb0, N`` leaves at most N commit groups of them pending (an HGMMA marked ``gsb0`` closes a
group), and nothing orders a later write to R152 after the MMA's read. Under triton 3.6 a PV kernel with one MMA
per loop iteration (64 x 256 x 64, 4 warps, 3 stages, P_IN_A with TMA loads) left three HGMMAs pending across its
loop's back edge, and the next iteration's ``LDSM`` of the P tile (and an address computation) wrote their A
registers: on the H100, scattered wrong rows, different ones each run, only once the GPU was busy enough.

:func:`hazards` walks each loop of the disassembly twice in program order (the second pass starts with the first's
pending MMAs, as the back edge does), keeping the queue of pending wgmma groups (oldest first: HGMMAs join the open
group until one marked ``gsb0`` commits it, each ``WARPGROUP.DEPBAR.LE gsb0, N`` drops the oldest until N remain),
and reports every non-HGMMA instruction whose destination registers meet a pending HGMMA's A fragment or
accumulator. Forward branches inside a loop body are followed in line (their out-of-line targets, retry loops of
barrier waits, write no MMA registers here). Each destination's width comes from the opcode (``.64`` 2 registers,
``.128`` and ``LDSM .4`` 4, ``.WIDE`` 2): a heuristic for the instructions these kernels use, not a full SASS
grammar.
"""

import re

_INSTR = re.compile(r"^\s*/\*[0-9a-f]+\*/\s+(?P<pred>@!?U?P\w+\s+)?(?P<op>[A-Z][A-Za-z0-9_.]*)\s*(?P<args>[^;]*);")
_LABEL = re.compile(r"^(?P<name>\.L_x_\d+):")
_REG = re.compile(r"^R(\d+)$")
#: Opcode prefixes whose first operand is not a destination register.
_NO_DEST = ("ST", "STS", "STG", "STL", "RED", "BAR", "BRA", "EXIT", "WARPGROUP", "SYNCS", "UTMA", "UBLKCP", "MEMBAR",
            "FENCE", "DEPBAR", "LDGDEPBAR", "NOP", "CCTL", "ERRBAR", "CALL", "RET", "ARRIVES", "BSYNC", "BSSY",
            "WARPSYNC", "HGMMA")


def parse(sass: str):
    """(instructions, labels): instructions as (op, operands, text), labels name -> index of the next one."""
    instrs, labels = [], {}
    for line in sass.splitlines():
        m = _LABEL.match(line.strip())
        if m:
            labels[m["name"]] = len(instrs)
            continue
        m = _INSTR.match(line)
        if m:
            args = [a.strip() for a in m["args"].split(",") if a.strip()]
            instrs.append((m["op"], args, " ".join(line.split("*/", 1)[-1].split())))
    return instrs, labels


def _width(op: str) -> int:
    if ".128" in op or (op.startswith("LDSM") and op.endswith(".4")):
        return 4
    if ".64" in op or ".WIDE" in op or (op.startswith("LDSM") and op.endswith(".2")):
        return 2
    return 1


def _dest(op: str, args):
    """The registers an instruction writes (empty for stores, barriers, MMAs and predicate-only results)."""
    if op.startswith(_NO_DEST) or not args:
        return set()
    m = _REG.match(args[0])
    if not m:
        return set()
    r = int(m[1])
    return set(range(r, r + _width(op)))


def _hgmma_regs(op: str, args):
    """(A fragment registers, accumulator registers) of an HGMMA; A is empty when it comes from shared memory."""
    shape = re.search(r"HGMMA\.64x(\d+)x\d+", op)
    n = int(shape[1]) if shape else 0
    acc = set(range(int(args[0][1:]), int(args[0][1:]) + n // 2)) if _REG.match(args[0]) else set()
    a = set(range(int(args[1][1:]), int(args[1][1:]) + 4)) if len(args) > 1 and _REG.match(args[1]) else set()
    return a, acc


def loops(instrs, labels):
    """(start, end) index ranges of the loops: a branch back to an earlier label closes one."""
    out = []
    for i, (op, args, _) in enumerate(instrs):
        if op.startswith("BRA") and args:
            name = args[-1].strip("`() ")
            if name in labels and labels[name] <= i:
                out.append((labels[name], i))
    return out


def _pending_groups(body, sweeps=2):
    """Walk a loop body ``sweeps`` times in program order, yielding (sweep, op, args, text, groups) before each
    instruction, where groups is the queue of in-flight wgmma groups (oldest first), each a list of its HGMMAs'
    (A registers, accumulator registers, text). An HGMMA joins the open group; one marked ``gsb0`` closes it (a
    commit); ``WARPGROUP.DEPBAR.LE gsb0, N`` leaves the newest N committed groups."""
    groups, open_group = [], []
    for sweep in range(sweeps):
        for op, args, text in body:
            yield sweep, op, args, text, groups + ([open_group] if open_group else [])
            if op.startswith("HGMMA"):
                open_group.append((*_hgmma_regs(op, args), text))
                if "gsb0" in args:
                    groups.append(open_group)
                    open_group = []
            elif op.startswith("WARPGROUP.DEPBAR"):
                del groups[:max(0, len(groups) - int(args[-1], 0))]      # gsb0, 0xN


def hazards(sass: str):
    """[(loop label index, instruction text, registers, the pending HGMMA's text)] for every write into a pending
    HGMMA's A fragment or accumulator inside a loop that issues HGMMAs."""
    instrs, labels = parse(sass)
    found = []
    for start, end in loops(instrs, labels):
        body = instrs[start:end + 1]
        if not any(op.startswith("HGMMA") for op, _, _ in body):
            continue
        for sweep, op, args, text, groups in _pending_groups(body):
            if sweep == 0:
                continue
            wrote = _dest(op, args)       # nothing for HGMMAs and waits (_NO_DEST)
            for a, acc, mma in (m for g in groups for m in g):
                hit = wrote & (a | acc)
                if hit:
                    found.append((start, text, sorted(hit), mma))
    return found


def max_in_flight(sass: str) -> int:
    """The most HGMMAs pending at once in any loop that issues them (the queue :func:`hazards` keeps, over two
    passes of each loop): 1 where every HGMMA is waited for before the next is issued, as ptxas does when it
    serialises a kernel's wgmmas (its note C7513: an input register defined inside a pipeline stage); 0 without
    such a loop."""
    instrs, labels = parse(sass)
    most = 0
    for start, end in loops(instrs, labels):
        for _sweep, op, args, _text, groups in _pending_groups(instrs[start:end + 1]):
            if op.startswith("HGMMA"):
                most = max(most, 1 + sum(len(g) for g in groups))
    return most
