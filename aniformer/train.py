"""Training AniFormer: the paper's recipe on the built-in synthetic bodies, one GPU, many GPUs, or a CPU.

Recipe (defaults of :class:`TrainConfig`): Adam, lr 5e-5, batch 2 (per process), windows of T = 3 frames,
8,000 random pairs per epoch, 200 epochs; loss ``rec + 5e-4 edge + 5e-4 motion`` (:mod:`aniformer.losses`; the
edge term's weight is ``edge_weight``), the paper's architecture (``pool=None``: driving and target meshes in one
template vertex order, so pairs are not shuffled; ``pool="max"`` is order-free and trains on independently shuffled
vertex orders), constant learning rate (``lr_schedule="cosine"`` decays it to 0 over the run).
``bf16`` runs the model's forward under ``torch.autocast(bfloat16)``; the losses are computed in float32. ``fp64`` runs
everything (model, data, losses, Adam) in float64: the oracle against which float32 and bf16 training are judged
(how far a path's final PMD moves from float64's is what rounding alone does to a run). ``backend``
``auto`` lets aniformer_kernels take the fused kernels wherever they can run, ``reference`` forces plain PyTorch.
``deterministic`` makes a GPU run repeat itself bit for bit (:func:`deterministic_algorithms`). Without it, two
float32 runs of one seed on H100s log different losses by step 50 and end 0.4-2.0 % apart in PMD. The library's own
kernels use no atomics; torch's CUDA backward of ``index_select`` (the edge loss) does, and PyTorch lists it as
nondeterministic, as are some cuDNN algorithms. CPU runs repeat without it.

What a run writes under ``out``:

* ``log.csv``        -- one row every ``log_every`` steps: step, epoch, the window means of the losses, lr and the
                        wall time since the run started (summed over resumed segments); created with the first
                        checkpoint, so that a run killed before it leaves nothing behind;
* ``loss.png``       -- the loss curve, redrawn at every checkpoint;
* ``checkpoint.pt``  -- model, optimizer, epoch, step, position inside the epoch, RNG state, the config and a
                        checksum of all of it (:func:`save_checkpoint`), written every ``save_every`` steps, at the
                        end of every epoch, at the end of the run and on Ctrl-C. ``resume`` continues exactly where
                        it stopped: the sample order of an epoch is a function of (seed, epoch) only, so the batches
                        already seen are skipped, not redrawn.

What a run guarantees:

* the folder is the run's own (:func:`claim_run_dir`): another run's folder is refused unless resumed or
  overwritten, and a lock refuses a second run into it while one is going;
* only finite, verified checkpoints exist: the weights are checked finite before every save, each file is written
  through ``mkstemp`` in the same folder and moved into place atomically, and :func:`load_checkpoint` refuses a
  file whose content does not match its checksum. A non-finite loss (checked at each log step) or non-finite
  weights (checked at each save) stop the run with :class:`aniformer.errors.DivergedError`, keeping the last good
  checkpoint;
* the first SIGINT of a one-process run finishes the step in flight, writes a checkpoint and returns
  (``summary["interrupted"]``); a second one stops at once.

Multi-GPU: launched by ``torchrun`` (``WORLD_SIZE`` > 1 in the environment) each process takes the GPU
``LOCAL_RANK`` and joins an NCCL group (gloo on the CPU), the model is wrapped in ``DistributedDataParallel`` and
:func:`pair_sampler` splits each epoch's pairs. ``batch_size`` is per process, so N processes take optimizer steps
of N x ``batch_size`` pairs, the same pairs that one process at N x ``batch_size`` would take (DDP averages the
gradients; every loss term is a mean over the batch), in another summation order. What the processes share and what
each does alone:

* pairs: a pair is a function of (seed, epoch, index) alone (:class:`aniformer.data.PairDataset` draws it from its
  own generator), and the sampler deals each epoch's index order out round-robin, so the processes' pairs are
  disjoint and no torch generator state decides which pairs a process sees;
* weights: every process builds the model from the same seed (or loads the same checkpoint) and DDP broadcasts
  rank 0's weights when it wraps the model;
* the run folder: rank 0 alone claims and locks it (:func:`claim_run_dir`), and writes the log, the curve and the
  checkpoints; the others wait for its claim and stop with its error when it fails. Every process checks the
  weights before a save, so a divergence stops them all at the same step;
* ``resume``: every process reads the checkpoint, which records the number of processes that wrote it: the
  position inside an epoch counts batches of ``batch_size`` per process, so a run resumes with that same number;
* ``cuda_graph``: each process captures the model's forward and backward (:func:`aniformer.inference.graphed_for_
  training`) before DDP wraps the graphed module, so DDP's gradient hooks fire after the replayed backward and its
  all-reduce runs eagerly, outside the graphs (PyTorch's partial-network capture; a capture of the collectives
  themselves needs NCCL's asynchronous error handling off and DDP built on a side stream). Where a capture fails
  on any process, they all train eagerly and rank 0 says why in one line.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import math
import os
import pickle
import signal
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, fields
from typing import Dict, Iterable, Iterator, List, Optional, Tuple

import torch
from torch.utils.data import DataLoader, DistributedSampler, Sampler

from .errors import CheckpointError, DivergedError, RunDirectoryError
from .losses import LossWeights, aniformer_loss

#: Columns of ``log.csv``.
LOG_COLUMNS = ("step", "epoch", "loss", "rec", "edge", "motion", "lr", "time")
CHECKPOINT_NAME = "checkpoint.pt"
LOG_NAME = "log.csv"
CURVE_NAME = "loss.png"
#: What a run (and ``aniformer eval``'s default report) writes into its folder; ``--overwrite`` deletes these.
RUN_FILES = (CHECKPOINT_NAME, LOG_NAME, CURVE_NAME, "eval.json")
#: The lock file of a run folder, held (``flock``) while a run writes into it.
LOCK_NAME = ".lock"


@dataclass
class TrainConfig:
    """Everything a run depends on; stored in every checkpoint so that eval/animate rebuild the same model and data."""
    # data (SyntheticBodies is deterministic given these)
    kind: str = "humanoid"
    vertices: int = 6890
    sequence_frames: int = 30
    data_seed: int = 0
    frames: int = 3
    pairs_per_epoch: int = 8000
    shuffle_vertices: Optional[bool] = None    # None: shuffle exactly when the model is order-free (pool="max")
    target_pose: str = "random"                # target mesh: a random pose of a seen motion, or "rest"
    origin: Optional[Tuple[float, ...]] = None # model frame origin; None: measured from the training identities
    # model
    feat_channels: int = 1024
    encoder_channels: Tuple[int, ...] = (1024, 512, 512, 256)
    pool: Optional[str] = None
    checkpoint_encoders: bool = False
    backend: str = "auto"
    cuda_graph: bool = False                   # replay the model's forward and backward from CUDA graphs
    # optimisation
    lr: float = 5e-5
    lr_schedule: str = "constant"              # or "cosine": lr * (1 + cos(pi * step / total)) / 2
    edge_weight: float = 5e-4                  # weight of the edge-length loss (the paper's lambda_a)
    batch_size: int = 2
    epochs: int = 200
    steps: Optional[int] = None                # stop after this many optimizer steps in total (None: run all epochs)
    bf16: bool = False
    fp64: bool = False                         # the whole run in float64 (slow; see the module docstring)
    deterministic: bool = False                # bitwise repeatable GPU runs (see deterministic_algorithms)
    seed: int = 0
    # run
    device: str = "auto"
    workers: int = 0
    out: str = "runs/aniformer"
    log_every: int = 10
    save_every: int = 1000
    progress: bool = True

    def to_dict(self) -> dict:
        d = asdict(self)
        d["encoder_channels"] = list(self.encoder_channels)
        d["origin"] = None if self.origin is None else list(self.origin)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        known = {f.name for f in fields(cls)}
        cfg = cls(**{k: v for k, v in d.items() if k in known})
        cfg.encoder_channels = tuple(cfg.encoder_channels)
        cfg.origin = None if cfg.origin is None else tuple(cfg.origin)
        return cfg


LR_SCHEDULES = ("constant", "cosine")


def lr_at(cfg: "TrainConfig", step: int, total: int) -> float:
    """The learning rate of optimizer step ``step`` (0-based) of ``total``: ``cfg.lr`` throughout (the paper's
    recipe), or a cosine decay from ``cfg.lr`` towards 0 at ``total`` (a run's last checkpoint then sits at a
    converged point rather than wherever the loss happened to swing: what compares two runs fairly). A function
    of the step alone, so a resumed run continues the same curve."""
    if cfg.lr_schedule == "constant":
        return cfg.lr
    if cfg.lr_schedule == "cosine":
        return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * min(step, total) / max(total, 1)))
    raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {cfg.lr_schedule!r}")


def resolve_device(name: str) -> torch.device:
    """``auto``: the GPU if there is one, else the CPU; otherwise the named device, which must exist here."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda":
        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if n == 0 or (device.index is not None and device.index >= n):
            raise ValueError(f"device {name!r} is not available: this machine has {n} CUDA device(s)")
    return device


def model_backend(cfg: TrainConfig) -> Optional[str]:
    """``auto`` means: let aniformer_kernels pick the fused kernels where they can run (None)."""
    return None if cfg.backend == "auto" else cfg.backend


def build_model(cfg: TrainConfig):
    from .model import AniFormer
    return AniFormer(feat_channels=cfg.feat_channels, encoder_channels=tuple(cfg.encoder_channels),
                     max_frames=cfg.frames, pool=cfg.pool, backend=model_backend(cfg),
                     checkpoint_encoders=cfg.checkpoint_encoders)


def data_origin(bodies) -> Tuple[float, float, float]:
    """The mean bounding-box centre of the training identities' rest meshes.

    The model's head ends in ``2 * tanh``, so its outputs lie within 2 units of the origin of whatever frame it sees.
    The synthetic bodies stand on y = 0 and the tallest are over 2 units tall, so the model works in a frame whose
    origin is this point: inputs are shifted by ``-origin`` and outputs back by ``+origin`` (:func:`predict`).
    """
    import numpy as np
    centres = [(r.max(0) + r.min(0)) / 2 for r in (bodies.rest(i) for i in bodies.train_identities)]
    return tuple(float(c) for c in np.mean(centres, axis=0))


def predict(model, driving: torch.Tensor, target: torch.Tensor, origin) -> torch.Tensor:
    """``model(driving, target)`` (any callable of the two) in the frame centred on ``origin`` (see
    :func:`data_origin`); world coordinates
    in and out: driving (N, T, 3, Vd), target (N, 3, Vt) -> (N, T, 3, Vt)."""
    o = torch.as_tensor(origin or (0.0, 0.0, 0.0), dtype=target.dtype, device=target.device).view(3, 1)
    return model(driving - o, target - o) + o


def make_bodies(cfg: TrainConfig):
    from .data import SyntheticBodies
    return SyntheticBodies(kind=cfg.kind, n_vertices=cfg.vertices, n_frames=cfg.sequence_frames,
                           seed=cfg.data_seed)


def shuffles(cfg: TrainConfig) -> bool:
    """Whether pairs get shuffled vertex orders. PairDataset permutes the driving mesh and the target independently,
    which only an order-free model can learn from: with ``pool=None`` driving vertex v is read as target vertex v
    (the public architecture, both meshes in one template order), so the orders are kept."""
    if cfg.shuffle_vertices is None:
        return cfg.pool == "max"
    if cfg.shuffle_vertices and cfg.pool is None:
        raise ValueError("shuffle_vertices=True needs pool='max': with pool=None the model reads driving vertex v as "
                         "target vertex v, and shuffling gives the two meshes unrelated vertex orders")
    return bool(cfg.shuffle_vertices)


def training_set(cfg: TrainConfig, bodies):
    from .data import PairDataset
    return PairDataset(bodies, list(bodies.train_identities), list(bodies.seen_motions), frames=cfg.frames,
                       pairs_per_epoch=cfg.pairs_per_epoch, shuffle_vertices=shuffles(cfg),
                       seed=cfg.seed, target_pose=cfg.target_pose)


#: Version of the checkpoint layout: 2 adds the ``checksum`` entry (:func:`state_digest`).
CHECKPOINT_FORMAT = 2


def state_digest(obj) -> str:
    """SHA-256 of a checkpoint's content: every tensor's dtype, shape and bytes and every other value's repr, in an
    order fixed by the dict keys, so the digest of what ``torch.load`` gives back equals that of what was saved."""
    h = hashlib.sha256()
    _feed(h, obj)
    return h.hexdigest()


def _feed(h, obj) -> None:
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous().reshape(-1)
        h.update(f"T{t.dtype}{tuple(obj.shape)}:".encode())
        h.update(t.view(torch.uint8).numpy())
    elif isinstance(obj, dict):
        h.update(f"D{len(obj)}:".encode())
        for k in sorted(obj, key=repr):
            _feed(h, k)
            _feed(h, obj[k])
    elif isinstance(obj, (list, tuple)):
        h.update(f"{type(obj).__name__[0]}{len(obj)}:".encode())
        for x in obj:
            _feed(h, x)
    else:
        h.update(f"{type(obj).__name__}:{obj!r};".encode())


def nonfinite_tensors(tensors: Dict[str, torch.Tensor]) -> List[str]:
    """Names of the floating-point tensors of a state dict holding a NaN or an infinity (one device sync)."""
    named = [(k, v) for k, v in tensors.items() if isinstance(v, torch.Tensor) and v.is_floating_point()]
    if not named:
        return []
    finite = torch.stack([torch.isfinite(v).all().to(named[0][1].device) for _, v in named]).tolist()
    return [k for (k, _), ok in zip(named, finite) if not ok]


def _nonfinite_message(bad: List[str], total: int) -> str:
    more = ", ..." if len(bad) > 3 else ""
    return f"{len(bad)} of {total} weight tensors are non-finite ({', '.join(bad[:3])}{more})"


@contextlib.contextmanager
def atomic_write(path: str) -> Iterator:
    """A binary file object whose content replaces ``path`` when the block ends without error: a temporary file from
    ``mkstemp`` in the same folder (a name nobody can predict, so a planted symlink is never followed), flushed to
    disk, then ``os.replace``-d over ``path``. Readers see the old file or the new one, never part of one."""
    folder, name = os.path.split(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise


def save_checkpoint(path: str, payload: dict) -> None:
    """Write a training checkpoint: its model weights checked finite (else :class:`DivergedError`), its checksum
    (:func:`state_digest`) stored with it, through :func:`atomic_write`, so ``path`` always holds a complete
    checkpoint."""
    bad = nonfinite_tensors(payload["model"])
    if bad:
        raise DivergedError(f"refusing to write {path}: {_nonfinite_message(bad, len(payload['model']))}")
    payload = dict(payload, format=CHECKPOINT_FORMAT)
    payload.pop("checksum", None)
    payload["checksum"] = state_digest(payload)
    with atomic_write(path) as f:
        torch.save(payload, f)


@contextlib.contextmanager
def claim_run_dir(out: str, *, resume: Optional[str] = None, overwrite: bool = False) -> Iterator[None]:
    """Own the run folder ``out`` while the block runs: create it, take its lock, and make sure it holds no other
    run.

    The lock is an exclusive ``flock`` on ``out/.lock``, which the operating system drops when the process ends, so a
    killed run never leaves a stale lock; a second run into ``out`` meanwhile fails at once, naming the process that
    holds it. A folder holding a run (a checkpoint or a log) is refused unless ``resume`` names that run's own
    checkpoint, or ``overwrite`` is given, which deletes that run's files (:data:`RUN_FILES`) and says so on
    stderr."""
    os.makedirs(out, exist_ok=True)
    lock = _RunLock(os.path.join(out, LOCK_NAME))
    lock.acquire()
    try:
        own = os.path.join(out, CHECKPOINT_NAME)
        continues = resume is not None and os.path.exists(own) and os.path.samefile(resume, own)
        if overwrite and continues:
            raise RunDirectoryError(f"--overwrite would delete {own}, the checkpoint --resume continues from: give "
                                    f"one of the two")
        held = [n for n in (CHECKPOINT_NAME, LOG_NAME) if os.path.exists(os.path.join(out, n))]
        if held and not continues:
            if not overwrite:
                what = "holds a run" if resume is None else "holds another run than --resume's checkpoint"
                raise RunDirectoryError(f"{out} {what} ({', '.join(held)}): continue it with --resume, replace it "
                                        f"with --overwrite, or choose another --out")
            removed = [n for n in RUN_FILES if os.path.exists(os.path.join(out, n))]
            for n in removed:
                os.remove(os.path.join(out, n))
            print(f"--overwrite: deleted the previous run's {', '.join(removed)} in {out}", file=sys.stderr)
        yield
    finally:
        lock.release()


class _RunLock:
    """An exclusive, non-blocking ``flock`` on a file holding the owner's process id (POSIX; elsewhere no lock)."""

    def __init__(self, path: str):
        self.path, self.fd = path, None

    def acquire(self) -> None:
        try:
            import fcntl
        except ImportError:   # no flock on this platform: runs are not protected from each other
            return
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            owner = os.read(fd, 64).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise RunDirectoryError(f"{os.path.dirname(self.path)} is in use by another run (process {owner} holds "
                                    f"{self.path}): wait for it to end or choose another --out") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self.fd = fd

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)   # closing the descriptor drops the flock
            self.fd = None


def load_checkpoint(path: str, map_location="cpu") -> dict:
    """A training checkpoint, read with ``weights_only=True`` (tensors and plain containers only: a pickle that
    would run code is refused). A file that is not one fails with :class:`CheckpointError` naming it."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint {path!r} does not exist")
    with open(path, "rb") as f:
        if f.read(4) != b"PK\x03\x04":
            raise CheckpointError(f"{path!r} is not a checkpoint: not a torch.save file (a zip archive)")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        raise CheckpointError(f"{path!r} holds objects other than tensors and plain containers, which "
                              f"torch.load(weights_only=True) refuses to unpickle") from exc
    except Exception as exc:  # noqa: BLE001 - torch.load raises many types for a damaged archive
        first = " ".join(str(exc).split("\n")[0].split())[:200]
        raise CheckpointError(f"{path!r} is damaged: torch.load cannot read it ({type(exc).__name__}: "
                              f"{first})") from exc
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path!r} is not an aniformer training checkpoint (it holds a {type(ckpt).__name__})")
    for key in ("model", "config", "step"):
        if key not in ckpt:
            raise CheckpointError(f"{path!r} is not an aniformer training checkpoint (no {key!r} entry)")
    if int(ckpt.get("format", 1)) >= 2:
        stored = ckpt.pop("checksum", None)
        if stored != state_digest(ckpt):
            raise CheckpointError(f"{path!r} is damaged: its content does not match the checksum stored with it"
                                  if stored is not None else f"{path!r} is damaged: its checksum entry is missing")
    bad = nonfinite_tensors(ckpt["model"])
    if bad:
        raise CheckpointError(f"{path!r} is unusable: {_nonfinite_message(bad, len(ckpt['model']))}")
    return ckpt


def load_model(path: str, device="cpu", backend: Optional[str] = None):
    """The model of a checkpoint, in eval mode, and its config. ``backend`` overrides the trained one."""
    ckpt = load_checkpoint(path)
    cfg = TrainConfig.from_dict(ckpt["config"])
    if backend is not None:
        cfg.backend = backend
    model = build_model(cfg)
    model.load_state_dict(ckpt["model"])
    return model.to(device).eval(), cfg, ckpt


def plot_curve(csv_path: str, png_path: str) -> None:
    """Loss (and its reconstruction term) against step, log scale, from ``log.csv``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = read_log(csv_path)
    if not rows:
        return
    steps = [r["step"] for r in rows]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    ax.plot(steps, [r["loss"] for r in rows], label="total")
    ax.plot(steps, [r["rec"] for r in rows], label="reconstruction", alpha=0.7)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    with atomic_write(png_path) as f:
        fig.savefig(f, format="png")
    plt.close(fig)


def read_log(csv_path: str) -> List[Dict[str, float]]:
    """The rows of ``log.csv`` as numbers. A last row cut short (a run killed while writing it) is dropped; a bad
    row elsewhere is a ``ValueError`` naming the file and line."""
    if not os.path.isfile(csv_path):
        return []
    with open(csv_path, newline="") as f:
        lines = list(csv.reader(f))
    if lines and lines[0] != list(LOG_COLUMNS):
        raise ValueError(f"{csv_path}: line 1 is not the header of an aniformer log ({','.join(LOG_COLUMNS)})")
    rows = []
    for i, line in enumerate(lines[1:], start=2):
        try:
            if len(line) != len(LOG_COLUMNS):
                raise ValueError
            rows.append({k: float(v) for k, v in zip(LOG_COLUMNS, line)})
        except ValueError:
            if i == len(lines):
                break
            raise ValueError(f"{csv_path}: line {i} is not a row of {len(LOG_COLUMNS)} numbers: {line}") from None
    return rows


def _truncate_log(csv_path: str, last_step: int) -> None:
    """On resume, drop rows logged after the checkpoint (a crashed run may have logged past its last save)."""
    rows = [r for r in read_log(csv_path) if r["step"] <= last_step]
    with open(csv_path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(LOG_COLUMNS)
        for r in rows:
            w.writerow([int(r["step"]), int(r["epoch"])] + [r[k] for k in LOG_COLUMNS[2:]])


def pair_sampler(dataset, cfg: TrainConfig, rank: int, world: int) -> DistributedSampler:
    """The indices of ``dataset`` process ``rank`` of ``world`` trains on, epoch by epoch (``set_epoch``).

    One permutation per (seed, epoch), the same on every process and for every ``world``; process ``rank`` takes its
    positions ``rank, rank + world, ...`` (the tail that does not fill a round is dropped). Batch ``k`` of size b
    on the N processes together is therefore positions ``[k N b, (k + 1) N b)`` of the permutation: the same pairs
    as batch ``k`` of one process at batch N b, dealt out disjointly."""
    return DistributedSampler(dataset, num_replicas=world, rank=rank, shuffle=True, seed=cfg.seed, drop_last=True)


class _SkipSampler(Sampler):
    """The base sampler's order for this epoch, minus its first ``skip`` indices (resuming mid-epoch)."""

    def __init__(self, base: Sampler, skip: int):
        self.base, self.skip = base, skip

    def __iter__(self) -> Iterator[int]:
        return iter(list(self.base)[self.skip:])

    def __len__(self) -> int:
        return max(0, len(self.base) - self.skip)


def _distributed() -> Tuple[int, int, int]:
    """(rank, local_rank, world_size) from torchrun's environment; (0, 0, 1) without it."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 0, 1
    return int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0")), world


def train(cfg: TrainConfig, resume: Optional[str] = None, *, overwrite: bool = False,
          given: Optional[Iterable[str]] = None) -> dict:
    """Run (or continue, from checkpoint path ``resume``) a training run; returns a summary dict.

    The run owns ``cfg.out`` (:func:`claim_run_dir`): a folder that holds another run is refused unless
    ``overwrite`` (which deletes that run's files) or ``resume`` from its checkpoint, and a lock refuses a second
    run into it while this one is going. On resume, the fields named in ``given`` (those the caller set on purpose;
    default: those that differ from :class:`TrainConfig`'s defaults) must agree with the checkpoint's config
    wherever they define the run (data, model, recipe; see :func:`resume_conflicts`)."""
    rank, local_rank, world = _distributed()
    device = resolve_device(cfg.device)
    if world > 1:
        import torch.distributed as dist
        if device.type == "cuda":
            device = torch.device("cuda", local_rank)
            torch.cuda.set_device(device)
        if device.type == "cuda":
            dist.init_process_group("nccl", device_id=device)
        else:
            dist.init_process_group("gloo")
    try:
        with deterministic_algorithms(cfg.deterministic):
            summary = _train(cfg, resume, rank, world, device, overwrite, given)
        if world > 1:
            # Leave together: rank 0 still writes the checkpoint and the curve when the others are done, and a gloo
            # rank that tears its group down while a peer is busy can abort ("terminate called without an active
            # exception") on a loaded CPU.
            dist.barrier()
        return summary
    finally:
        if world > 1:
            dist.destroy_process_group()


_RUNTIME_FIELDS = ("epochs", "steps", "device", "backend", "cuda_graph", "out", "log_every", "save_every", "progress",
                   "workers", "deterministic")


@contextlib.contextmanager
def deterministic_algorithms(enabled: bool) -> Iterator[None]:
    """While active (``enabled``), torch runs only deterministic algorithms (``torch.use_deterministic_algorithms``:
    an op that has none raises, naming itself) and cuDNN does not benchmark algorithms against each other (its
    choice could change with the load on the card); ``CUBLAS_WORKSPACE_CONFIG`` is set to ``:4096:8`` if unset, which
    cuBLAS needs for repeatable results and which must be in place before the process's first cuBLAS call (the
    ``aniformer`` command's is inside this block). The previous settings come back on exit; the environment
    variable stays, as cuBLAS has read it."""
    if not enabled:
        yield
        return
    before = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled(),
              torch.backends.cudnn.benchmark)
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.use_deterministic_algorithms(True)
    torch.backends.cudnn.benchmark = False
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before[0], warn_only=before[1])
        torch.backends.cudnn.benchmark = before[2]


def _check_cuda_graph(cfg: TrainConfig, device: torch.device, world: int) -> None:
    """``cuda_graph`` replays the model's forward and backward (``aniformer.inference.graphed_for_training``: one
    capture at the first batch's shapes, which drop_last keeps fixed); the losses, DDP's all-reduce (``world`` > 1)
    and the Adam step stay eager. Combinations it was not built for fail here, before any data is made."""
    if not cfg.cuda_graph:
        return
    if device.type != "cuda":
        raise ValueError(f"cuda_graph needs a CUDA device, the run is on {device}")
    if cfg.checkpoint_encoders:
        raise ValueError("cuda_graph and checkpoint_encoders together are not supported (never tested together)")


def _ddp(module: torch.nn.Module, device: torch.device) -> torch.nn.Module:
    from torch.nn.parallel import DistributedDataParallel
    return DistributedDataParallel(module, device_ids=[device.index] if device.type == "cuda" else None)


def _graphed_forward(model: torch.nn.Module, driving: torch.Tensor, target: torch.Tensor, cfg: TrainConfig,
                     world: int, device: torch.device, main: bool) -> torch.nn.Module:
    """The model's forward and backward captured for these batch shapes, wrapped in DDP when ``world`` > 1 (after
    the capture, so that DDP's hooks stay out of the graphs). A capture that fails on any process leaves every
    process on the eager model, rank 0 saying why; alone, a failed capture is the run's error."""
    from .inference import graphed_for_training
    # The precision policies of aniformer.inference: "bf16" is the eager path's autocast (plus TF32 for what stays
    # float32); "fp32" turns TF32 off in cuDNN convs too, which torch's default (the eager path) leaves on.
    policy = "bf16" if cfg.bf16 else "fp32"
    if world == 1:
        return graphed_for_training(model, driving, target, policy)
    graphed, reason = None, None
    try:
        graphed = graphed_for_training(model, driving, target, policy)
    except RuntimeError as exc:
        reason = " ".join(str(exc).split())[:300]
    if _all_agree(graphed is not None, device):
        return _ddp(graphed, device)
    if main:
        why = reason or "the capture failed on another process"
        print(f"cuda_graph: training eagerly, the CUDA-graph capture failed: {why}", file=sys.stderr)
    return _ddp(model, device)


def batch_on(batch: Dict[str, torch.Tensor], device: torch.device, dtype: torch.dtype
             ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(driving, target, gt, faces) of a :class:`aniformer.data.PairDataset` batch on ``device``, the coordinates in
    ``dtype`` (faces stay int64)."""
    return (batch["driving"].to(device, dtype, non_blocking=True), batch["target"].to(device, dtype, non_blocking=True),
            batch["gt"].to(device, dtype, non_blocking=True), batch["faces"].to(device, non_blocking=True))


def train_step(forward, optimizer: torch.optim.Optimizer, driving: torch.Tensor, target: torch.Tensor,
               gt: torch.Tensor, faces: torch.Tensor, *, lr: float, origin=None, bf16: bool = False,
               weights: LossWeights = LossWeights()) -> Dict[str, torch.Tensor]:
    """One optimizer step: forward, loss, backward, the parameters updated at learning rate ``lr``.

    ``forward(driving, target)`` returns the prediction with autograd history and its backward fills the ``.grad`` of
    the parameters ``optimizer`` holds: the model itself, its ``DistributedDataParallel`` wrapper, or the module of
    :func:`aniformer.inference.graphed_for_training` (which replays the captured forward and backward). The forward
    runs in the frame centred on ``origin`` (:func:`predict`), under a bf16 autocast when ``bf16``; the losses
    (:func:`aniformer.losses.aniformer_loss`, weighted by ``weights``) are computed outside the autocast. Gradients
    are reset to None before the backward, so nothing accumulates across steps. Returns the detached loss terms
    ``{"loss", "rec", "edge", "motion"}`` (0-d tensors on the device: reading them is left to the caller, so a step
    does not wait for the GPU)."""
    with torch.autocast(device_type=driving.device.type, dtype=torch.bfloat16, enabled=bf16):
        pred = predict(forward, driving, target, origin)
    losses = aniformer_loss(pred, gt, faces, weights)
    optimizer.zero_grad(set_to_none=True)
    losses["loss"].backward()
    for group in optimizer.param_groups:
        group["lr"] = lr
    optimizer.step()
    return {k: v.detach() for k, v in losses.items()}


LOSS_TERMS = ("loss", "rec", "edge", "motion")


class _LossWindow:
    """Sums of the loss terms of the steps since the last log row; at a log step their means over those steps
    (averaged over the processes too). A resumed run's first window holds only the steps after the resume."""

    def __init__(self):
        self.sums: Dict[str, torch.Tensor] = {}
        self.n = 0

    def add(self, losses: Dict[str, torch.Tensor]) -> None:
        for k in LOSS_TERMS:
            self.sums[k] = self.sums.get(k, 0.0) + losses[k]
        self.n += 1

    def means(self, world: int) -> Dict[str, float]:
        means = torch.stack([self.sums[k] for k in LOSS_TERMS]) / self.n
        if world > 1:
            import torch.distributed as dist
            dist.all_reduce(means)
            means /= world
        self.sums, self.n = {}, 0
        return dict(zip(LOSS_TERMS, means.tolist()))


class _Interrupt:
    """While active, the first SIGINT (Ctrl-C) only sets ``requested``: the loop then writes a checkpoint after the
    step in flight and returns. A second SIGINT raises ``KeyboardInterrupt`` at once. Installed only in the main
    thread of a single-process run (the processes of a torchrun job would stop at different steps)."""

    def __init__(self, enabled: bool):
        self.enabled = enabled and threading.current_thread() is threading.main_thread()
        self.requested, self._previous = False, None

    def _handle(self, signum, frame):
        if os.getpid() != self._pid:   # a forked DataLoader worker inherited the handler: the main process acts
            return
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print("\ninterrupt: writing a checkpoint after this step (Ctrl-C again to stop at once)", file=sys.stderr)

    def __enter__(self):
        if self.enabled:
            self._pid = os.getpid()
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc):
        if self.enabled:
            signal.signal(signal.SIGINT, self._previous)


@dataclass
class _Position:
    """Where a run stands: optimizer steps taken, the epoch and the batches of it already trained on, and the wall
    time of earlier segments of a resumed run."""
    step: int = 0
    epoch: int = 0
    done_in_epoch: int = 0
    elapsed: float = 0.0


def _option(name: str) -> str:
    """The ``aniformer train`` option of a TrainConfig field."""
    return {"shuffle_vertices": "--shuffle", "progress": "--no-progress"}.get(name, "--" + name.replace("_", "-"))


def resume_conflicts(cfg: TrainConfig, stored: TrainConfig, given: Optional[Iterable[str]] = None) -> List[str]:
    """The fields of ``given`` (default: those of ``cfg`` that differ from the defaults) that define a run (all but
    how far to go and how to run it) and whose value in ``cfg`` differs from the checkpoint's ``stored`` config."""
    default = TrainConfig()
    if given is None:
        given = [f.name for f in fields(TrainConfig) if getattr(cfg, f.name) != getattr(default, f.name)]
    identity = {f.name for f in fields(TrainConfig)} - set(_RUNTIME_FIELDS)
    return sorted(name for name in set(given) & identity
                  if TrainConfig.to_dict(cfg)[name] != TrainConfig.to_dict(stored)[name])


def _resume_state(cfg: TrainConfig, resume: Optional[str], given: Optional[Iterable[str]],
                  world: int = 1) -> Optional[dict]:
    """The checkpoint to continue from, with ``cfg`` set to its run's identity. The data, the model and the recipe
    come from the checkpoint; only how far to go (epochs, steps) and how to run it (device, kernel backend, output,
    logging, workers) may change on resume: a given field that would change the run is refused, naming it, and so
    is another number of processes (``world``) than the one that wrote the checkpoint (its steps and its position
    in the epoch count batches of that many processes)."""
    if resume is None:
        return None
    state = load_checkpoint(resume)
    wrote = int(state.get("world_size", world))
    if wrote != world:
        how = "one process" if wrote == 1 else f"torchrun --nproc_per_node {wrote}"
        raise CheckpointError(
            f"--resume {resume}: the checkpoint was written by a run of {wrote} process(es), this one has {world}; "
            f"resume it with {how} (an optimizer step is {wrote} x batch_size pairs in that run)")
    stored = TrainConfig.from_dict(state["config"])
    conflicts = resume_conflicts(cfg, stored, given)
    if conflicts:
        stored_d, asked_d = stored.to_dict(), cfg.to_dict()
        raise CheckpointError(
            f"--resume {resume}: " + "; ".join(f"{_option(n)} {asked_d[n]!r} contradicts the checkpoint's "
                                               f"{n}={stored_d[n]!r}" for n in conflicts)
            + " (a resumed run keeps its data, model and recipe: drop these flags, or start a new run in another "
              "--out)")
    for f in fields(TrainConfig):
        if f.name not in _RUNTIME_FIELDS:
            setattr(cfg, f.name, getattr(stored, f.name))
    return state


def _epoch_loader(dataset, sampler, cfg: TrainConfig, at: _Position, device: torch.device) -> DataLoader:
    """The batches of epoch ``at.epoch`` not yet trained on (the order is a function of the seed and the epoch)."""
    dataset.set_epoch(at.epoch)
    sampler.set_epoch(at.epoch)
    return DataLoader(dataset, batch_size=cfg.batch_size, drop_last=True, num_workers=cfg.workers,
                      sampler=_SkipSampler(sampler, at.done_in_epoch * cfg.batch_size),
                      pin_memory=device.type == "cuda")


class _RunLog:
    """``log.csv``, written by the main process only (elsewhere every call does nothing). A fresh run keeps its rows
    in memory until its first checkpoint, which creates the file, and then writes each row as it comes; so a run
    killed before its first checkpoint leaves no log (nor anything else) to refuse the next run into its folder. A
    resumed run keeps the rows up to its checkpoint's step (a killed run may have logged past its last save) and
    appends."""

    def __init__(self, path: str, resume_step: Optional[int], enabled: bool):
        self.path, self.enabled, self.pending = path, enabled, []
        self.file = self.writer = None
        if enabled and resume_step is not None:
            _truncate_log(path, resume_step)
            self._open()

    def _open(self) -> None:
        self.file = open(self.path, "a", newline="")
        self.writer = csv.writer(self.file)
        if self.file.tell() == 0:
            self.writer.writerow(LOG_COLUMNS)

    def row(self, at: _Position, last: Dict[str, float], lr: float, elapsed: float) -> None:
        if not self.enabled:
            return
        row = [at.step, at.epoch] + [last[k] for k in LOSS_TERMS] + [lr, elapsed]
        if self.writer is None:
            self.pending.append(row)
        else:
            self.writer.writerow(row)
            self.file.flush()

    def flush(self) -> None:
        """At a checkpoint: the log is on disk up to it."""
        if not self.enabled:
            return
        if self.writer is None:
            self._open()
        self.writer.writerows(self.pending)
        self.pending.clear()
        self.file.flush()

    def close(self) -> None:
        if self.file is not None:
            self.file.close()


def _train(cfg: TrainConfig, resume: Optional[str], rank: int, world: int, device: torch.device,
           overwrite: bool, given: Optional[Iterable[str]]) -> dict:
    lr_at(cfg, 0, 1)   # an unknown schedule fails here, before any data is made
    _check_cuda_graph(cfg, device, world)
    if cfg.fp64 and (cfg.bf16 or cfg.cuda_graph):
        raise ValueError("fp64 is the float64 oracle run: it cannot be combined with bf16 or cuda_graph")
    state = _resume_state(cfg, resume, given, world)
    with contextlib.ExitStack() as stack:
        failure = None
        if rank == 0:
            try:
                stack.enter_context(claim_run_dir(cfg.out, resume=resume, overwrite=overwrite))
            except RunDirectoryError as exc:
                failure = exc
        if world > 1:
            failure = _from_rank0(failure, device)
        if failure is not None:
            raise failure
        return _run(cfg, state, resume, rank, world, device)


def _from_rank0(obj, device: torch.device):
    """``obj`` of rank 0, on every process (a collective: every process calls it at the same point)."""
    import torch.distributed as dist
    box = [obj]
    dist.broadcast_object_list(box, src=0, device=device if device.type == "cuda" else None)
    return box[0]


def _all_agree(ok: bool, device: torch.device) -> bool:
    """Whether ``ok`` holds on every process (a collective)."""
    import torch.distributed as dist
    flag = torch.tensor([1 if ok else 0], dtype=torch.int32, device=device)
    dist.all_reduce(flag, op=dist.ReduceOp.MIN)
    return bool(flag.item())


def _run(cfg: TrainConfig, state: Optional[dict], resume: Optional[str], rank: int, world: int,
         device: torch.device) -> dict:
    dtype = torch.float64 if cfg.fp64 else torch.float32
    main = rank == 0
    ckpt_path = os.path.join(cfg.out, CHECKPOINT_NAME)
    csv_path = os.path.join(cfg.out, LOG_NAME)
    png_path = os.path.join(cfg.out, CURVE_NAME)

    torch.manual_seed(cfg.seed)
    bodies = make_bodies(cfg)
    if cfg.origin is None:
        cfg.origin = data_origin(bodies)
    dataset = training_set(cfg, bodies)
    model = build_model(cfg).to(device=device, dtype=dtype)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    at = _Position()
    if state is not None:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        at = _Position(int(state["step"]), int(state["epoch"]), int(state["batch_in_epoch"]),
                       float(state.get("elapsed", 0.0)))
        torch.set_rng_state(state["torch_rng"])
    # cuda_graph: DDP wraps the graphed module once it is captured, at the first batch (module docstring)
    net = _ddp(model, device) if world > 1 and not cfg.cuda_graph else model

    sampler = pair_sampler(dataset, cfg, rank, world)
    per_epoch = len(sampler) // cfg.batch_size
    if per_epoch == 0:
        raise ValueError(f"pairs_per_epoch={cfg.pairs_per_epoch} gives no full batch of {cfg.batch_size} "
                         f"on each of {world} processes")
    total = cfg.epochs * per_epoch if cfg.steps is None else min(cfg.steps, cfg.epochs * per_epoch)

    log = _RunLog(csv_path, None if state is None else at.step, main)
    bar = None
    if main and cfg.progress:
        from .console import progress
        bar = progress(total, initial=at.step, desc="train")
    t0 = time.time()

    saved = None if state is None else (resume, at.step)     # the last good checkpoint of this run and its step

    def diverged(what: str) -> DivergedError:
        kept = (f"the last good checkpoint, {saved[0]} at step {saved[1]}, is kept" if saved is not None
                else "no checkpoint was written")
        return DivergedError(f"training diverged at step {at.step}: {what}; {kept} (a lower --lr may help)")

    def checkpoint():
        nonlocal saved
        weights = model.state_dict()
        bad = nonfinite_tensors(weights)   # on every process: they hold the same weights and stop together
        if bad:
            raise diverged(_nonfinite_message(bad, len(weights)))
        if not main:
            saved = (ckpt_path, at.step)   # rank 0's, so that every process names the kept checkpoint
            return
        save_checkpoint(ckpt_path, {
            "model": weights, "optimizer": optimizer.state_dict(), "step": at.step,
            "epoch": at.epoch, "batch_in_epoch": at.done_in_epoch, "elapsed": at.elapsed + time.time() - t0,
            "torch_rng": torch.get_rng_state(), "config": cfg.to_dict(), "world_size": world})
        saved = (ckpt_path, at.step)
        log.flush()
        plot_curve(csv_path, png_path)

    forward = None if cfg.cuda_graph else net   # cuda_graph: the graphed model, captured at the first batch
    window, last = _LossWindow(), {}
    weights = LossWeights(edge=cfg.edge_weight)
    model.train()
    try:
        with _Interrupt(world == 1) as interrupt:
            while at.epoch < cfg.epochs and at.step < total and not interrupt.requested:
                if at.done_in_epoch >= per_epoch:
                    at.epoch, at.done_in_epoch = at.epoch + 1, 0
                    continue
                for batch in _epoch_loader(dataset, sampler, cfg, at, device):
                    driving, target, gt, faces = batch_on(batch, device, dtype)
                    if forward is None:
                        forward = _graphed_forward(model, driving, target, cfg, world, device, main)
                    window.add(train_step(forward, optimizer, driving, target, gt, faces,
                                          lr=lr_at(cfg, at.step, total), origin=cfg.origin, bf16=cfg.bf16,
                                          weights=weights))
                    at.step += 1
                    at.done_in_epoch += 1
                    if at.step % cfg.log_every == 0 or at.step == total:
                        last = window.means(world)
                        if not all(math.isfinite(v) for v in last.values()):
                            raise diverged(f"non-finite loss {last}")
                        log.row(at, last, optimizer.param_groups[0]["lr"], at.elapsed + time.time() - t0)
                        if bar is not None:
                            bar.set_postfix(loss=f"{last['loss']:.3g}", epoch=at.epoch)
                    if bar is not None:
                        bar.update(1)
                    if at.step >= total or interrupt.requested:
                        break
                    if at.step % cfg.save_every == 0 and at.done_in_epoch < per_epoch:
                        checkpoint()
                if at.done_in_epoch >= per_epoch:
                    at.epoch, at.done_in_epoch = at.epoch + 1, 0
                checkpoint()
    finally:
        if bar is not None:
            bar.close()
        log.close()
    return {"step": at.step, "epoch": at.epoch, "checkpoint": ckpt_path, "log": csv_path, "curve": png_path,
            "last": last, "seconds": time.time() - t0, "device": str(device), "world_size": world,
            "interrupted": interrupt.requested}
