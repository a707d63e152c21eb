"""Every per-shape choice of the Triton attention: which algorithm runs, how the chunked attention cuts its work,
which PV step and key-range split its fused forward takes, where TMA is used, and the autotuner's candidate tiles.

The kernels (:mod:`._chunked_fwd_kernels`, :mod:`._chunked_bwd_kernels`, :mod:`._pv_gluon`) and the drivers
(:mod:`._chunked`, :mod:`.attention`) ask this module and decide nothing about shapes themselves. Constraints are
stated where each rule is made; the numbers are H100 / H200 limits (227 KB of shared memory per block, 64K 32-bit
registers per SM, 255 per thread) unless a comment says otherwise.
"""

from __future__ import annotations

import functools
from typing import Optional, Tuple

import torch
import triton
import triton.language as tl

from .. import config
from ._host import cdiv, next_power_of_2

_INTERPRET = config.interpret()

try:   # the Gluon PV step's language (Hopper wgmma, TMA, mbarriers); without it the Triton PV kernel runs
    from triton.experimental import gluon as _gluon  # noqa: F401
    from triton.experimental.gluon import language as _gl  # noqa: F401
    from triton.experimental.gluon.language.nvidia.hopper import (  # noqa: F401
        mbarrier as _mbarrier, tma as _tma, warpgroup_mma as _wgmma, warpgroup_mma_wait as _wgmma_wait)
    HAS_GLUON = True
except ImportError:
    HAS_GLUON = False

# ------------------------------------------------------------------------------------------------ tiles and bounds

#: Default bound on the per-chunk buffers (P, and S or the tile statistics; P, dS and dP, S on the GEMM path in
#: the backward; the chunk's output or dq rows); ``ANIFORMER_KERNELS_WORKSPACE_MIB`` replaces it
#: (:func:`chunk_workspace`).
WORKSPACE_BYTES = 64 * 2**20
#: Bound on the fused forward's channels-last copies of one group's operands (inputs not all channels-last): the
#: group is then as many whole elements as this holds, so that at V = 6,890 channels-first inputs are copied as one
#: group of the whole batch (254 MB at B = 6, C = 1,024) and run the channels-last chunk schedule (ten chunks, three
#: copy launches) instead of per element (twelve chunks, eighteen copy launches); at V = 27,554 one element (169 MB).
COPY_BYTES = 256 * 2**20
#: V is padded to a multiple of this (a multiple of 8 keeps cuBLAS on its fast path; 64 matches the kernels' tiles).
PAD = 64
#: Longest padded row the forward softmax holds in registers (one read of S); longer rows take two passes.
ONE_PASS_MAX = 32768
#: Row step of the two-pass forward softmax.
TWO_PASS_BLOCK = 4096
#: Key tile of the fused forward: P' and its (max, sum) statistics are kept per tile of this many keys.
STAT_TILE = 128
#: The fused forward packs each batch element's query rows to a multiple of this (its kernels' BLOCK_M divide it,
#: so no row block straddles two elements) and cuts its chunks from the packed rows of a whole group.
ROW_BLOCK = tl.constexpr(128)
#: Output elements one multiprocessor holds per wave of the PV kernel, for :func:`forward_chunks`' wave count: the
#: smallest PV tile that runs one program per SM, 128 x 128 (P_IN_A with 128-key steps: 132 KB of shared memory; the
#: autotuner's pick at C = 512, V = 6,890). Its picks at C = 1,024 (128 x 256 and 64 x 256, also one per SM) hold
#: twice as much, so a whole even number of these waves is whole waves of theirs too.
PV_WAVE_ELEMENTS = 128 * 128


#: The PV kernel's key range is split over at most this many programs per output block (:func:`pv_split`), and
#: their float32 partial blocks take at most PV_SPLIT_BYTES (beyond WORKSPACE_BYTES): 32 MiB lets the Gluon PV step
#: split its 256-channel tile in two at C = 512, V = 6,890 (4,224-row chunks: 17.3 MB), which takes 7 % less time
#: there than the 128-channel tile unsplit (H200).
PV_MAX_SPLIT = 4
PV_SPLIT_BYTES = 32 * 2**20
#: Statistics tiles the PV kernels' lse prologue loads per loop iteration (``_row_lse`` and its Gluon twin).
LSE_TILES = tl.constexpr(16)


# --------------------------------------------------------------------------------------------------- planning

def chunk_workspace() -> int:
    """The bound on the per-chunk buffers in bytes: ``ANIFORMER_KERNELS_WORKSPACE_MIB`` where it is set, else
    ``WORKSPACE_BYTES``. The chunk count, and with it the launches per call, scale inversely with it: at V = 6,890,
    B·T = 6 the default gives the forward ten chunks and the backward three or four key chunks per element."""
    return config.workspace_bytes(WORKSPACE_BYTES)


def sm_count(device: torch.device) -> int:
    """The multiprocessors of a CUDA device, the ``sms`` of :func:`forward_chunks`; 0 on the CPU (chunks of n rows)."""
    return torch.cuda.get_device_properties(device).multi_processor_count if device.type == "cuda" else 0


def wave_fill(programs: int, sms: int) -> float:
    """The share of ``sms`` multiprocessors (one program each) that ``programs`` keep busy over their waves."""
    return programs / (cdiv(programs, sms) * sms)


@functools.lru_cache(maxsize=4096)     # per chunk of every forward (~40 us uncached)
def pv_split(rows: int, Cv: int, g: int, sms: int, block_m: int = 128, block_cv: int = 128) -> int:
    """Key-range splits of the fused forward's PV kernel for a chunk of ``rows`` query rows and ``g`` batch
    elements on ``sms`` multiprocessors. The kernel's output blocks (counted at block_m x block_cv, rows x
    channels, one program per SM; 128 x 128 for the Triton kernel, the smallest tile it ran one per SM) are few when
    the workspace bound leaves few rows per chunk: at V = 27,554, C = 1,024 (1,152 rows) 72 blocks for an H100's
    132 SMs, where `_pv_fwd` unsplit runs at ~161 TFLOP/s against 408 at V = 6,890 (H100 profile).
    Splitting each block's keys over s programs fills (blocks * s) / (waves * sms) of the GPU
    (:func:`wave_fill`); the smallest s <= PV_MAX_SPLIT with the best fill is taken when it beats no split by 25 %
    (at V = 6,890, C = 512, 108 blocks fill 82 % at every s: no split), within PV_SPLIT_BYTES of partials."""
    blocks = cdiv(rows, block_m) * cdiv(Cv, block_cv) * g
    cap = max(1, min(PV_MAX_SPLIT, PV_SPLIT_BYTES // (g * rows * Cv * 4)))
    best = max(range(1, cap + 1), key=lambda s: (wave_fill(blocks * s, sms), -s))
    return best if wave_fill(blocks * best, sms) >= 1.25 * wave_fill(blocks, sms) else 1


def stat_tiles(Vp: int) -> int:
    return -(-Vp // STAT_TILE)


def round_up(x: int, m: int) -> int:
    return (x + m - 1) // m * m


def acc_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


def elt(dtype: torch.dtype) -> int:
    return torch.empty((), dtype=dtype).element_size()


def per_row_bytes(Vp: int, C: int, Cv: int, dtype: torch.dtype, backward: bool, fused: bool = False) -> int:
    """Chunk-buffer bytes per query row (one batch element); S and dP are float32 (float64 for float64 inputs)."""
    e, s = elt(dtype), elt(acc_dtype(dtype))
    if backward and fused:
        return Vp * 2 * e + C * e                     # P, dS (input dtype) + dq rows: S, dP stay in registers
    if fused:
        return Vp * e + 2 * 4 * stat_tiles(Vp)       # P' (input dtype) + per-tile max / sum: no S, no output rows
    if backward:
        return Vp * (2 * s + 2 * e) + C * e           # S, dP (float32) + P, dS (input dtype) + dq rows
    return Vp * (s + e) + Cv * e                      # S (float32) + P (input dtype) + output rows


def plan(B: int, C: int, Cv: int, V: int, dtype: torch.dtype, backward: bool = False,
         chunk: Optional[int] = None, fused: bool = False):
    """``(g, n)``: batch elements per group and query rows per chunk.

    ``n`` is a multiple of ``PAD`` such that the chunk buffers of ``g`` batch elements fit :func:`chunk_workspace`; the
    rows are split into chunks of equal size (so no GEMM is a thin tail). When a whole batch element fits, ``g > 1``
    elements share each GEMM (``n = Vp``), which keeps small meshes from being launch-bound. ``chunk`` forces ``n``
    (tests) and then ``g = 1``. A chunk has at least ``PAD`` rows, so beyond V ~ 87,000 (bfloat16 backward)
    the chunk buffers exceed :func:`chunk_workspace` by that floor.

    Full-precision inputs (float32, float64) chunk the forward like the backward: the backward's score GEMMs then
    have the forward's shapes, so cuBLAS picks the same kernel and the recomputed scores are the forward's bit for
    bit. With logits in the hundreds a different summation order alone moves P by ~1e-4 relative, which is the
    size of plain PyTorch's whole error in float32. (On the H100 the float32 large-logit test failed with chunks of
    different sizes, while on the CPU, whose GEMM results do not depend on the chunk shape, errors match plain
    PyTorch; this rule is not yet verified on the GPU.) Half inputs round P to 2^-9 anyway and keep the larger
    forward chunks."""
    Vp = round_up(V, PAD)
    if chunk is not None:
        return 1, max(PAD, min(Vp, round_up(chunk, PAD)))
    per_row = per_row_bytes(Vp, C, Cv, dtype, backward or acc_dtype(dtype) == dtype, fused)
    workspace = chunk_workspace()
    n_max = max(PAD, workspace // per_row // PAD * PAD)
    if n_max >= Vp:
        return max(1, min(B, workspace // (per_row * Vp))), Vp
    pieces = -(-Vp // n_max)
    return 1, round_up(-(-Vp // pieces), PAD)


def workspace_bytes(B: int, C: int, Cv: int, V: int, dtype: torch.dtype, backward: bool = False,
                    chunk: Optional[int] = None, fused: bool = False, channels_last: bool = False) -> int:
    """Upper bound of the memory a launcher allocates beyond its inputs and outputs (lse included), for inputs dense
    along V (``channels_last=False``) or all :func:`channels_last` (``channels_last=True``): the chunk buffers (at
    most :func:`chunk_workspace`) plus, for one group of ``g`` batch elements, the operand copies of inputs that are not
    all channels-last (``fused``: channels-last copies of q, k, v and, backward, dO at any V, in the backward for
    a :func:`copy_group` of elements; the GEMM path:
    zero-padded channels-first copies when ``V % PAD != 0``, or at any V for inputs not dense along V) and, in the
    backward, the dk/dv accumulators ((C + Cv) x Vp channels-first, V x (C + Cv) channels-last, per element; only
    with several chunks, but counted always) and the (B, V) delta. (A channels-last backward whose dO is in another
    layout adds its copy, :func:`copy_group` x Cv x V elements.) ``fused``: the fused score kernels (no float32
    score buffers; see :func:`fused_scores`)."""
    Vp = round_up(V, PAD)
    e = elt(dtype)
    per_row = per_row_bytes(Vp, C, Cv, dtype, backward, fused)
    if fused and not backward:   # n packed rows of all g elements per chunk, and the PV split's float32 partials
        g, n = forward_rows(B, C, Cv, V, dtype, chunk, channels_last)
        total = n * per_row + min(PV_SPLIT_BYTES, PV_MAX_SPLIT * n * Cv * 4)
    else:
        g, n = plan(B, C, Cv, V, dtype, backward, chunk, fused)
        total = g * n * per_row
    operands = (2 * C + 2 * Cv) if backward else (2 * C + Cv)   # channels of q, k, v (and dO)
    if not channels_last and fused:    # the fused kernels' channels-last copies, per copy group, at any V
        total += (copy_group(B, operands, V, dtype, g) if backward else g) * V * e * operands
    elif not channels_last and Vp != V:
        total += g * Vp * e * operands
    if backward:
        total += g * (V if channels_last or fused else Vp) * elt(acc_dtype(dtype)) * (C + Cv) + B * V * 4
    return total


def copy_group(B: int, channels: int, V: int, dtype: torch.dtype, g: int) -> int:
    """Whole batch elements per group of channels-last operand copies (``channels``: the channel count of the
    operands copied, e.g. 2C + Cv for the forward's q, k, v, 2C + 2Cv for the backward's with dO): as many as
    ``COPY_BYTES`` holds, a multiple of the compute group ``g`` and at least ``g``. Each copy is then one launch
    for the group instead of one per element: in the backward at V = 6,890, B = 6 the whole batch at C = 512
    (28 MB per element), four elements at C = 1,024."""
    per_element = max(1, channels * V * elt(dtype))
    return max(g, min(B, COPY_BYTES // per_element) // g * g)


def forward_rows(B: int, C: int, Cv: int, V: int, dtype: torch.dtype, chunk: Optional[int] = None,
                 channels_last: bool = False):
    """``(g, n)`` of the fused forward: batch elements per group and the most packed rows per chunk.

    Each element's query rows are packed to R = V rounded up to ``ROW_BLOCK`` (see :func:`_scores_fwd`), and the
    chunks are cut from the g * R packed rows of a group (:func:`forward_chunks`), so a chunk may hold the end of
    one element and the start of the next. ``n`` is the multiple of ``ROW_BLOCK`` whose P' rows and tile
    statistics fit :func:`chunk_workspace` (``chunk``, rounded up to ``ROW_BLOCK``, forces it: tests). Channels-last
    inputs are read in place, so the group is the whole batch (g = B); other inputs are copied channels-last per
    group, g = the whole elements whose copies fit ``COPY_BYTES`` or whose rows fit one chunk, whichever is more
    (at least one)."""
    rb = ROW_BLOCK.value
    R = round_up(V, rb)
    if chunk is not None:
        n = round_up(max(chunk, 1), rb)
    else:
        per_row = per_row_bytes(round_up(V, PAD), C, Cv, dtype, False, fused=True)
        n = max(rb, chunk_workspace() // per_row // rb * rb)
    g = B if channels_last else max(min(B, n // R), copy_group(B, 2 * C + Cv, V, dtype, 1))
    return g, min(n, g * R)


@functools.lru_cache(maxsize=4096)
def forward_chunks(total: int, n: int, Cv: int, sms: int):
    """The chunks ``((f0, rows), ...)`` of a group's ``total`` packed rows (a multiple of ``ROW_BLOCK``), each at most
    ``n`` rows and a whole number of row blocks. On a GPU (``sms`` > 0) the row blocks per chunk, m, minimise the PV
    kernel's waves, sum over chunks of ceil(rows * Cv / (PV_WAVE_ELEMENTS * sms)) (ties: fewer chunks): each chunk's
    launch ends before the next chunk's scores start, so a chunk of 1.1 waves costs two; then the same number of
    chunks evened out where that costs no wave (fewer distinct chunk shapes to tune, no thin last chunk). At
    V = 6,890, B = 6 on an H100 (132 SMs; the workspace allows 36 blocks of 128 rows) that is m = 33 at C = 1,024
    and 512: ten chunks of 132 or 264 programs (two or one per SM-wave of 128 x 256 or 128 x 128 tiles), where
    whole-element chunks of 27 blocks, 108 or 216 programs, took twelve. ``sms`` = 0 (the CPU, and forced chunks):
    chunks of ``n`` rows."""
    rb = ROW_BLOCK.value
    blocks, m_max = total // rb, max(1, min(n // rb, total // rb))
    m = m_max
    if sms > 0:
        per_wave = PV_WAVE_ELEMENTS * sms

        def waves(m):
            full, rest = divmod(blocks, m)
            return full * -(-m * rb * Cv // per_wave) + (-(-rest * rb * Cv // per_wave) if rest else 0)
        m = min(range(1, m_max + 1), key=lambda m: (waves(m), -m))
        even = -(-blocks // -(-blocks // m))     # as many chunks, of equal size where that costs no wave
        m = even if waves(even) <= waves(m) else m
    step = m * rb
    return tuple((f0, min(step, total - f0)) for f0 in range(0, total, step))

def softmax_fwd_tiles(Vp: int):
    """(ROWS, BLOCK, ONE_PASS, num_warps) of the forward row kernel: one pass while a row fits 32768 float32
    registers of one program; short rows are packed ROWS to a program so that each handles >= 4096 elements."""
    block = next_power_of_2(Vp)
    if block <= ONE_PASS_MAX:
        return max(1, 4096 // block), block, True, max(4, min(16, block // 2048))
    return max(1, 4096 // TWO_PASS_BLOCK), TWO_PASS_BLOCK, False, 8


def softmax_bwd_tiles(Vp: int):
    """(ROWS, BLOCK) of the backward elementwise kernel: 4096-element tiles, at most 1024 columns wide."""
    block = min(1024, next_power_of_2(Vp))
    return 4096 // block, block


# ------------------------------------------------------------------------------------------------------ algorithm

def cudnn_usable(device: torch.device) -> bool:
    """cuDNN's fused attention through torch: a CUDA device of compute capability 8.0 or later."""
    return (device.type == "cuda" and torch.backends.cudnn.is_available()
            and torch.cuda.get_device_capability(device) >= (8, 0))


def forward_algorithm(C: int, Cv: int, V: int, dtype: torch.dtype, device: torch.device) -> str:
    """``"cudnn"``, ``"flash"``, ``"chunked"`` or ``"scaled-half"`` (TF32 on CUDA) for the forward of this problem
    (the measured rule in :mod:`.attention`'s docstring); the backward follows it."""
    if dtype == torch.float32:
        return "scaled-half" if device.type == "cuda" and torch.backends.cuda.matmul.allow_tf32 else "chunked"
    if max(C, Cv) > 256:
        return "chunked"
    # V = 1: cuDNN's frontend refuses it ("s_q = s_kv = 1 is not supported"), so the flash forward runs instead
    # of a refusal and its warning
    return "cudnn" if C == Cv and V > 1 and cudnn_usable(device) else "flash"


def fused_scores(dtype: torch.dtype, device: torch.device) -> bool:
    """Whether the scores stay in registers: the forward as :func:`_scores_fwd` + :func:`_pv_fwd`, the backward as
    :func:`_scores_bwd`, rather than cuBLAS GEMM outputs in float32 and separate softmax kernels. On CUDA for half
    dtypes only. Measured on the H100 (B = 6, V = 6,890, bf16): forward 284 vs 267 TFLOP/s at C = 1024 and 255 vs
    147 at C = 512, backward 376 vs 231 and 290 vs 118. float32 keeps the GEMMs: true float32 because its
    recomputed scores must be the forward's bit for bit (see :func:`plan`), TF32 because the fused kernels measured
    41 against 154 TFLOP/s there (C = 1024) with 2.6x plain TF32's error (the op runs TF32 as scaled float16
    through these kernels instead: :mod:`._scaled_half`). On the CPU the interpreter's bfloat16
    ``tl.dot`` is wrong, so the CPU keeps the GEMMs too (the tests force the fused kernels in float32 and float16)."""
    return device.type == "cuda" and dtype in (torch.float16, torch.bfloat16)


# ------------------------------------------------------------------------------------ autotune candidates, TMA

def tile_config(num_warps, num_stages, **blocks):
    return triton.Config(blocks, num_warps=num_warps, num_stages=num_stages)


def _prune_by_dtype(configs, named_args, **kwargs):
    """float32 inputs (only when a caller forces ``fused=True``, as the tests do) get the last config, whose 4-byte
    tiles fit the H100's 227 KB of shared memory per block (the others need up to 384 KB); half inputs all the
    others. Under the interpreter the PV kernel has one config per dtype, so float32 runs SCALE_P=False with
    128-key steps and float16 P_IN_A with 64-key steps there (a test forces each PV variant in turn); the other
    kernels have one config."""
    if len(configs) == 1:
        return configs
    first = next(a for a in named_args.values() if isinstance(a, torch.Tensor))
    kept = configs[-1:] if first.dtype == torch.float32 else configs[:-1]
    if not kwargs.get("TMA_OK", False):   # a constexpr keyword of the launch (see use_tma)
        kept = [c for c in kept if not c.kwargs.get("TMA", False)]
    return kept


@functools.lru_cache(maxsize=None)
def has_tma(device_index: Optional[int]) -> bool:
    """Compute capability 9.0 or later (asked once per device: launchers call this per batch group)."""
    return torch.cuda.get_device_capability(device_index) >= (9, 0)


def tma_device(device: torch.device) -> bool:
    """Whether a fused kernel on ``device`` can use the Tensor Memory Accelerator: a CUDA device of compute
    capability 9.0 or later and a Triton with device-side tensor descriptors. When it can, the descriptors' global
    scratch (128 bytes per program) must come from an allocator set in the calling context: Triton keeps it in a
    ContextVar, and autograd's backward runs in threads of its own, so it is set here, in the launching thread,
    unless the caller has set one."""
    if _INTERPRET or not hasattr(tl, "make_tensor_descriptor"):
        return False
    if device.type != "cuda" or not has_tma(device.index):
        return False
    from triton.runtime import _allocation
    if isinstance(_allocation._allocator.get(), _allocation.NullAllocator):
        triton.set_allocator(lambda size, alignment, stream: torch.empty(size, dtype=torch.int8, device="cuda"))
    return True


def use_tma(*tensors: torch.Tensor) -> bool:
    """The TMA_OK argument of a fused kernel's launch: whether the TMA can bring in tiles of each tensor (the
    kernel's TMA configs are pruned otherwise): :func:`tma_device`, and per tensor a 16-byte-aligned start, a unit
    stride in one of its last two dimensions and every other stride a multiple of 16 bytes (the descriptor's
    constraints; a batch element's start is then aligned too). Launchers ask once per group of tensors, not per
    chunk."""
    if not tensors or not tma_device(tensors[0].device):
        return False
    for t in tensors:
        if not t.is_cuda or t.data_ptr() % 16:
            return False
        strides = list(t.stride())
        unit = next((d for d in (t.dim() - 1, t.dim() - 2) if strides[d] == 1), None)
        if unit is None or any(st * t.element_size() % 16 for d, st in enumerate(strides) if d != unit):
            return False
    return True


PRUNE_BY_DTYPE = dict(prune_configs_by={"early_config_prune": _prune_by_dtype})


def _with_tma(configs, wanted, tma_only=()):
    """configs (TMA=False) followed by a TMA=True copy of each half-dtype config that ``wanted`` selects and by
    the ``tma_only`` configs (TMA=True only: tiles that fit their registers only through tensor descriptors), the
    float32 config kept last (see :func:`_prune_by_dtype`)."""
    plain = [tile_config(c.num_warps, c.num_stages, **c.kwargs, TMA=False) for c in configs]
    tma = [tile_config(c.num_warps, c.num_stages, **c.kwargs, TMA=True)
           for c in [*filter(wanted, configs[:-1]), *tma_only]]
    return plain[:-1] + tma + plain[-1:]


if _INTERPRET:
    SCORES_BWD_CONFIGS = [tile_config(4, 1, BLOCK_M=32, BLOCK_N=32, BLOCK_C=16, TMA=False)]
    SCORES_FWD_CONFIGS = [tile_config(4, 1, BLOCK_M=32, BLOCK_C=16, KEY_TILES=1, TMA=False)]
    PV_CONFIGS = [tile_config(4, 1, BLOCK_M=32, BLOCK_CV=32, BLOCK_K=k, SCALE_P=p, P_IN_A=a, TMA=False)
                  for k, p, a in ((64, True, True), (128, False, False))]
else:
    # Forward: one float32 S tile of BLOCK_M x STAT_TILE (the key tile is fixed: P' and its statistics share it);
    # the PV kernel holds a BLOCK_CV x BLOCK_M accumulator. The last config of each list is the float32 one (see
    # _prune_by_dtype). The half configs are those the autotuner has chosen on H100s and H200s (in the tuning logs of
    # the GPU runs), and a few not yet tried; a config never chosen is
    # dropped, since every one costs a compile of ~1 s per tuning key on each fresh machine. Forward scores: 128 x 64
    # at 8 warps and 128 x 32; 64-row tiles were never chosen.
    # Two key tiles per program (128 x 256 MMA tiles, not yet measured): a 128 x 128 tile brings in 512 KB of q and k
    # per 33.5 MFLOP at C = 1,024, so at ~450 TFLOP/s the kernel streams ~6.8 TB/s from L2, near Hopper's L2
    # bandwidth; 128 x 256 needs 3/4 of the bytes per FLOP (cuBLAS's tiles for these GEMMs are 128 x 256 and
    # 256 x 128). One program per SM instead of two (registers).
    SCORES_FWD_CONFIGS = [
        tile_config(8, 3, BLOCK_M=128, BLOCK_C=64, KEY_TILES=1),
        tile_config(8, 4, BLOCK_M=128, BLOCK_C=32, KEY_TILES=1),
        tile_config(8, 3, BLOCK_M=128, BLOCK_C=64, KEY_TILES=2),
        tile_config(8, 4, BLOCK_M=128, BLOCK_C=32, KEY_TILES=2),
        tile_config(16, 3, BLOCK_M=128, BLOCK_C=64, KEY_TILES=2),
        tile_config(4, 3, BLOCK_M=64, BLOCK_C=32, KEY_TILES=1),      # float32: 72 KB
    ]
    # PV (SCALE_P, P_IN_A as in _pv_fwd; the P_IN_A ones also with TMA, below): v P'^T scaled after the MMA with
    # 128-key steps (also 64 rows x 128 channels at 8 warps), P scaled before it with a 256-channel tile, and P as
    # wgmma's register operand at 128 x 256, 64 x 256 at 4 warps (chosen with TMA) and 128 x 128 with 128-key steps.
    # Never chosen, so absent: 128 x 128 and 64 x 128 with P scaled before the MMA, 128 x 64 channels, and every
    # 128 x 128 tile with 64-key steps. The P_IN_A kernels take two steps per loop iteration (see _pv_fwd) in 2
    # stages: as many tiles in flight, 148-198 KB of shared memory, no spills (sm_90, triton 3.6; 8 bytes of stack
    # in one launch of 64 x 256 without TMA). Compiled for sm_90 (tests/ptx_attention.py, triton 3.6 and 3.9) every
    # TMA P_IN_A config comes out with its wgmmas serialised by ptxas (each waited for before the next; note
    # C7513), the plain-load ones keep 4-16 in flight (one launch of 128 x 128: 1); the autotuner still chooses
    # 128 x 256 with TMA at C = 1,024 on the H200.
    PV_CONFIGS = [tile_config(w, st, BLOCK_M=m, BLOCK_CV=cv, BLOCK_K=k, SCALE_P=sp, P_IN_A=a)
                  for w, st, m, cv, k, sp, a in (
        (8, 3, 128, 128, 128, False, False),
        (8, 4, 64, 128, 128, False, False),
        (8, 3, 128, 256, 64, True, False),
        (8, 2, 128, 256, 64, True, True),      # P_IN_A at 2 stages: each iteration loads two steps' tiles
        (4, 2, 64, 256, 64, True, True),
        (8, 2, 128, 128, 128, True, True),
        (8, 4, 128, 256, 32, True, True),      # 32-key steps: 4 stages fit (184 KB; 64-key ones need 265 KB)
        (4, 2, 64, 64, 128, True, False),      # float32: 128 KB
    )]
    # Backward scores (~310-340 TFLOP/s at V = 6,890 on the H100): the autotuner takes 64 x 128 at 4 warps almost
    # always, 128 x 64 rarely; 64 x 64 never (absent). 128 x 128 at 8 warps: 226 registers per thread (186 with
    # TMA; sm_90, tests/ptx_attention.py, triton 3.6 and 3.9, bf16, C = 1,024, channels-last); 128 x 256 spills at 8
    # and at 16 warps (272-968 bytes of stack per thread), as does 128 x 128 at 4 warps, so neither is offered.
    # 128 x 128 at 16 warps fits in 115 (103 with TMA): twice the warps per SM, so one warpgroup's exp and P, dS
    # stores can overlap another's MMAs (not yet measured).
    SCORES_BWD_CONFIGS = [
        tile_config(8, 3, BLOCK_M=128, BLOCK_N=128, BLOCK_C=64),
        tile_config(8, 4, BLOCK_M=128, BLOCK_N=64, BLOCK_C=64),
        tile_config(4, 4, BLOCK_M=64, BLOCK_N=128, BLOCK_C=64),
        tile_config(16, 3, BLOCK_M=128, BLOCK_N=128, BLOCK_C=64),
        tile_config(4, 2, BLOCK_M=64, BLOCK_N=64, BLOCK_C=32),       # float32: 64 KB
    ]
    # Each kernel's half tiles also with their operand tiles brought in by the Tensor Memory Accelerator (sm_90+:
    # one descriptor copy per tile instead of per-thread address arithmetic and masks; rows and keys out of range
    # come back as zeros); dropped by _prune_by_dtype where TMA cannot run (see use_tma). In the PV kernel only
    # with P_IN_A (its other variants read transposed P' tiles). On the H100 (V = 6,890, C = 1,024, channels-last,
    # graphed) the forward runs at 458 TFLOP/s with them against 427 without; the PV kernel takes them for most
    # keys, the score kernels never.
    SCORES_FWD_CONFIGS = _with_tma(SCORES_FWD_CONFIGS, lambda c: True)
    PV_CONFIGS = _with_tma(PV_CONFIGS, lambda c: c.kwargs["P_IN_A"])
    # The backward's 64 x 128 tile at 4 warps with TMA takes 140 registers (246 without: its P and dS go out through
    # descriptors; sm_90): three programs per SM fit its registers, and in three stages (72 KB instead of the four
    # stages' 96) their shared memory too; twelve warps per SM instead of eight to overlap one program's exp and
    # stores with another's MMAs (not yet measured).
    SCORES_BWD_CONFIGS = _with_tma(SCORES_BWD_CONFIGS, lambda c: True,
                                   tma_only=[tile_config(4, 3, BLOCK_M=64, BLOCK_N=128, BLOCK_C=64)])


# ------------------------------------------------------------------------------------------------------ PV step

#: The fused forward's PV steps (see :func:`chunked_forward`).
PV_STEPS = ("kernel", "gluon")


def pv_unmet(pv: str, q: torch.Tensor, v: torch.Tensor, fused: bool, in_place: bool,
             od: torch.dtype) -> Optional[str]:
    """Why the PV step ``pv`` cannot run this forward (None: it can). ``in_place``: the fused path reads q, k, v
    where they are (all channels-last); otherwise it reads channels-last copies."""
    if pv == "gluon":
        if not (fused and od == q.dtype):
            return (f"pv='gluon' needs the fused path (fused=True) and out_dtype None "
                    f"(got fused={fused}, out_dtype={od})")
        ok, why = gluon_pv_supported(q, v, in_place)
        if not ok:
            return f"pv='gluon': {why}"
    return None


def default_pv(q: torch.Tensor, v: torch.Tensor, fused: bool, in_place: bool, od: torch.dtype) -> str:
    """The PV step of a forward whose caller names none: ``"gluon"`` where it can run (the fused path, bf16/fp16
    inputs with Cv a multiple of 128, Hopper, a Triton with Gluon), else ``"kernel"``, the Triton PV kernel (the
    fallback for every other forward: the TF32 path's float32 output, no Hopper)."""
    return "gluon" if pv_unmet("gluon", q, v, fused, in_place, od) is None else "kernel"


# ------------------------------------------------------------------------------------------------- Gluon PV step

#: (BLOCK_M, BLOCK_K, BLOCK_CV, NUM_BUF, UNROLL, num_warps) of the Gluon PV kernel, widest first;
#: :func:`gluon_pv_plan` picks one per chunk. The first is the fastest measured at C = 1,024 (192 KB of shared
#: memory: four 128 x 64 P' and 64 x 256 v buffers); the second, with half the channels per program (the same
#: 192 KB in six buffers), gives a chunk twice the programs. UNROLL is lowered to a divisor of every split's step
#: count (see ``_pv_gluon.launch_args``).
GLUON_PV_CONFIGS = ((128, 64, 256, 4, 4, 8), (128, 64, 128, 6, 4, 8))


def gluon_pv_supported(q: torch.Tensor, v: torch.Tensor, in_place: bool = True) -> Tuple[bool, str]:
    """Whether the Gluon PV kernel can run on these operands, and if not, why (for the caller's error message).
    ``in_place``: v is read where it is, so it must be TMA-ready; a channels-last copy is by construction."""
    if not HAS_GLUON:
        return False, f"triton {triton.__version__} has no Gluon for Hopper"
    if not q.is_cuda or torch.cuda.get_device_capability(q.device) != (9, 0):
        return False, "it needs a Hopper GPU (compute capability 9.0: wgmma)"
    if q.dtype not in (torch.bfloat16, torch.float16):
        return False, f"it needs bf16 or fp16 inputs, got {q.dtype}"
    narrowest = min(c[2] for c in GLUON_PV_CONFIGS)
    if v.shape[1] % narrowest:
        return False, f"it needs the value channels Cv to be a multiple of {narrowest}, got {v.shape[1]}"
    if not (use_tma(v) if in_place else tma_device(v.device)):
        return False, "it needs TMA-ready operands (16-byte aligned start and row stride)"
    return True, ""


def gluon_pv_plan(rows: int, Cv: int, sms: int):
    """``(config, split)`` of the Gluon PV kernel for a chunk of ``rows`` packed rows and ``Cv`` value channels on
    ``sms`` multiprocessors: per config of :data:`GLUON_PV_CONFIGS` whose BLOCK_CV divides Cv, the key-range split
    :func:`pv_split` takes for its output blocks (each config runs one program per SM), and of those the config
    whose programs fill the most of the GPU's waves (:func:`wave_fill`); on a tie the wider one (each P' tile read
    for more channels), then the one with fewer splits. In the graphed forward of B = 6 at V = 6,890 (chunks of
    3,456 and 4,224 rows) at C = 512 the 256-channel config split in two took 7 % less time than the 128-channel one
    unsplit (both fill the same waves); at C = 1,024 the 256-channel one unsplit 15 % less. Picks: those two at
    V = 6,890; at V = 27,554 (1,152 rows) three splits of the 256-channel config at C = 1,024 and of the
    128-channel one at C = 512 (the wide one fills less there)."""
    return _gluon_pv_plan(rows, Cv, sms, GLUON_PV_CONFIGS)


@functools.lru_cache(maxsize=1024)     # per chunk of every forward: ~50 us of host time uncached
def _gluon_pv_plan(rows: int, Cv: int, sms: int, configs):
    best = None
    for config in configs:
        bm, bcv = config[0], config[2]
        if Cv % bcv:
            continue
        split = pv_split(rows, Cv, 1, sms, bm, bcv)
        key = (wave_fill(cdiv(rows, bm) * (Cv // bcv) * split, sms), bcv, -split)
        if best is None or key > best[0]:
            best = (key, config, split)
    return best[1], best[2]
