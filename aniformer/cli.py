"""The ``aniformer`` command: ``train``, ``eval``, ``animate`` and ``demo`` (``aniformer <command> --help``).

Every argument is checked by the parser (counts at least 1, rates positive and finite): a bad value is a one-line
``error:`` and exit status 2. An expected failure while running (a missing or damaged file, meshes that do not fit
together, a checkpoint that does not fit the flags, a run folder in use) prints one line naming the file and the
problem and exits with status 1; ``--debug`` shows the traceback instead. A training run stopped by Ctrl-C writes a
checkpoint and exits with status 130.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from typing import List, Optional, Set

from .errors import AniformerError
from .train import LR_SCHEDULES, TrainConfig

#: Template vertex counts of the synthetic bodies when --vertices is not given (SMPL's and SMAL's).
DEFAULT_VERTICES = {"humanoid": 6890, "quadruped": 3889}
#: Kernel backends a run may ask for (aniformer_kernels; "auto" lets it choose).
BACKENDS = ("auto", "reference", "triton", "cuda")
#: Exit status of a run stopped by SIGINT after writing its checkpoint (128 + SIGINT, the shell's convention).
EXIT_INTERRUPTED = 130
#: Failures printed as one line (AniformerError and what the loaders and the model raise for bad input).
EXPECTED_FAILURES = (AniformerError, OSError, ValueError, KeyError, FloatingPointError, ImportError)


def _int_at_least(minimum: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}, got {value}")
        return value
    parse.__name__ = f"int >= {minimum}"
    return parse


count = _int_at_least(1)
non_negative = _int_at_least(0)


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def rate(text: str) -> float:
    """A positive, finite float (a learning rate)."""
    value = _number(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text}")
    return value


def weight(text: str) -> float:
    """A non-negative, finite float (a loss weight)."""
    value = _number(text)
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a non-negative finite number, got {text}")
    return value


def device_name(text: str) -> str:
    """``auto`` or a torch device string (cpu, cuda, cuda:1, mps, ...)."""
    if text == "auto":
        return text
    import torch
    try:
        torch.device(text)
    except (RuntimeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected auto or a torch device such as cpu, cuda or cuda:1, "
                                         f"got {text!r}") from None
    return text


def _pool(value: str) -> Optional[str]:
    if value not in ("none", "max"):
        raise argparse.ArgumentTypeError(f"--pool must be 'none' or 'max', got {value!r}")
    return None if value == "none" else value


class _Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are one line: ``<prog>: error: <message> (see <prog> --help)``,
    exit status 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _common(p) -> None:
    # SUPPRESS: the subcommand's --debug/--verbose must not reset one given before the subcommand
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                   help="show the traceback of a failure instead of one line")
    p.add_argument("--verbose", action="store_true", default=argparse.SUPPRESS,
                   help="show the details: warp's start-up banner and kernel load times")


class _Help(argparse.ArgumentDefaultsHelpFormatter):
    """Shows an option's default, except where there is none to show (a flag, a default of None) or its help
    already says it."""

    def _get_help_string(self, action):
        text = action.help or ""
        if (action.default is None or action.default is False or action.default is argparse.SUPPRESS
                or "default" in text or not action.option_strings):
            return text
        if isinstance(action.default, (list, tuple)):
            return f"{text} (default: {' '.join(map(str, action.default))})"
        return super()._get_help_string(action)


#: ``train --schedule``: TrainConfig values of each named schedule (flags given on the command line win).
#: ``paper`` is the paper's recipe (the defaults); ``cpu`` and ``quick`` are the demo's (:data:`aniformer.demo.SCHEDULES`).
def train_schedules() -> dict:
    from .demo import SCHEDULES
    return {"paper": {}, "cpu": dict(SCHEDULES["cpu"][0]), "quick": dict(SCHEDULES["quick"][0])}


SCHEDULE_NAMES = ("paper", "cpu", "quick")


def _train_parser(sub) -> None:
    d = TrainConfig()
    p = sub.add_parser("train", help="train AniFormer (paper recipe by default) on the synthetic bodies",
                       formatter_class=_Help,
                       description="Train AniFormer on the built-in synthetic bodies. The defaults shown are the "
                                   "paper schedule's; --schedule cpu or quick changes them, and a flag given here "
                                   "overrides the schedule.")
    p.add_argument("--schedule", choices=SCHEDULE_NAMES, default="paper",
                   help="paper: 6,890 vertices, width 1024, Adam 5e-5, 200 epochs x 8,000 pairs (a GPU's weeks); "
                        "cpu: 400 vertices, width 64, 1,000 steps (2 minutes on a CPU, the demo's); "
                        "quick: toy sizes, 3 steps (seconds: a smoke test)")
    p.add_argument("--out", default=d.out, help="run directory: log.csv, loss.png, checkpoint.pt")
    p.add_argument("--resume", nargs="?", const="", default=None, metavar="CKPT",
                   help="continue from CKPT (no value: OUT/checkpoint.pt) with the run's command (its --schedule "
                        "and --steps set how far it goes); flags that would change its data, model or recipe are "
                        "refused")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the run in OUT (without it, a folder holding a run is refused)")
    p.add_argument("--kind", choices=("humanoid", "quadruped"), default=d.kind, help="synthetic body kind")
    p.add_argument("--vertices", type=count, default=None,
                   help="template vertex count (default: 6890 for humanoids, 3889 for quadrupeds)")
    p.add_argument("--sequence-frames", type=count, default=d.sequence_frames, help="frames per synthetic motion")
    p.add_argument("--data-seed", type=int, default=d.data_seed, help="seed of the synthetic bodies")
    p.add_argument("--frames", type=count, default=d.frames, help="T, frames per training window")
    p.add_argument("--pairs-per-epoch", type=count, default=d.pairs_per_epoch,
                   help="(driving, target) pairs drawn per epoch")
    p.add_argument("--shuffle", choices=("auto", "yes", "no"), default="auto",
                   help="shuffle vertex orders (driving and target independently); auto: yes exactly with --pool max")
    p.add_argument("--target-pose", choices=("random", "rest"), default=d.target_pose,
                   help="the target mesh's pose: a random frame of a seen motion, or the rest pose")
    p.add_argument("--feat-channels", type=count, default=d.feat_channels,
                   help="width of the driving-motion features (the model's C)")
    p.add_argument("--encoder-channels", type=count, nargs=4, default=list(d.encoder_channels), metavar="C",
                   help="widths of the four target-encoder stages")
    p.add_argument("--pool", type=_pool, default="none", metavar="{none,max}",
                   help="none: driving and target share one vertex order (the paper's); max: order-free")
    p.add_argument("--checkpoint-encoders", action="store_true", help="recompute encoders in the backward")
    p.add_argument("--cuda-graph", action="store_true",
                   help="replay the model's forward and backward from CUDA graphs (CUDA, one process)")
    p.add_argument("--backend", choices=BACKENDS, default=d.backend,
                   help="auto: the fused kernels where available; reference: plain PyTorch")
    p.add_argument("--lr", type=rate, default=d.lr, help="Adam's learning rate")
    p.add_argument("--lr-schedule", choices=LR_SCHEDULES, default=d.lr_schedule,
                   help="constant (the paper's) or cosine decay to 0 over the run's steps")
    p.add_argument("--edge-weight", type=weight, default=d.edge_weight,
                   help="weight of the edge-length loss against the reconstruction's 1 (the paper's 5e-4)")
    p.add_argument("--batch-size", type=count, default=d.batch_size, help="pairs per step, per process")
    p.add_argument("--epochs", type=count, default=d.epochs, help="epochs of --pairs-per-epoch pairs")
    p.add_argument("--steps", type=count, default=None,
                   help="stop after this many optimizer steps in total (default: all epochs)")
    p.add_argument("--bf16", action="store_true", help="bfloat16 autocast for the model's forward")
    p.add_argument("--fp64", action="store_true", help="the whole run in float64 (the precision oracle; slow)")
    p.add_argument("--deterministic", action="store_true",
                   help="deterministic algorithms only, so a GPU run of one seed repeats itself bit for bit")
    p.add_argument("--seed", type=int, default=d.seed, help="seed of the model's initialisation and the pair order")
    p.add_argument("--device", type=device_name, default=d.device, help="auto, cpu, cuda, cuda:1, ...")
    p.add_argument("--workers", type=non_negative, default=d.workers, help="DataLoader worker processes")
    p.add_argument("--log-every", type=count, default=d.log_every, help="steps per row of log.csv")
    p.add_argument("--save-every", type=count, default=d.save_every,
                   help="steps between checkpoints (one is also written at each epoch's end and the run's)")
    p.add_argument("--no-progress", action="store_true", help="no progress report")
    _common(p)


#: train's options that are not TrainConfig fields of the same name.
_OPTION_FIELDS = {"shuffle": "shuffle_vertices", "no_progress": "progress"}
_NOT_CONFIG = ("command", "resume", "overwrite", "debug", "verbose", "schedule")


def config_from_args(a: argparse.Namespace, given: Optional[Set[str]] = None) -> TrainConfig:
    """The run's config: the values of ``a``, where ``a.schedule`` supplies those of the fields not in ``given``
    (the fields set on the command line; default: none)."""
    cfg = _config_from_values(a)
    for name, value in train_schedules()[getattr(a, "schedule", "paper")].items():
        if name not in (given or ()):
            setattr(cfg, name, value)
    return cfg


def _config_from_values(a: argparse.Namespace) -> TrainConfig:
    return TrainConfig(
        kind=a.kind, vertices=a.vertices or DEFAULT_VERTICES[a.kind], sequence_frames=a.sequence_frames,
        data_seed=a.data_seed, frames=a.frames, pairs_per_epoch=a.pairs_per_epoch,
        shuffle_vertices={"auto": None, "yes": True, "no": False}[a.shuffle], target_pose=a.target_pose,
        feat_channels=a.feat_channels, encoder_channels=tuple(a.encoder_channels), pool=a.pool,
        checkpoint_encoders=a.checkpoint_encoders, cuda_graph=a.cuda_graph,
        backend=a.backend, lr=a.lr, lr_schedule=a.lr_schedule, edge_weight=a.edge_weight,
        batch_size=a.batch_size, epochs=a.epochs,
        steps=a.steps, bf16=a.bf16, fp64=a.fp64, deterministic=a.deterministic,
        seed=a.seed, device=a.device, workers=a.workers, out=a.out, log_every=a.log_every,
        save_every=a.save_every, progress=not a.no_progress)


def given_fields(argv: List[str]) -> Set[str]:
    """The TrainConfig fields set by options present on the command line ``argv`` (default values excluded)."""
    parser = build_parser()
    for action in _all_actions(parser):
        if action.dest != "command":
            action.default = argparse.SUPPRESS
    given = vars(parser.parse_args(argv))
    return {_OPTION_FIELDS.get(k, k) for k in given if k not in _NOT_CONFIG}


def _all_actions(parser: argparse.ArgumentParser):
    for action in parser._actions:
        yield action
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _all_actions(sub)


def _cmd_train(a, argv: List[str]) -> int:
    from .train import CHECKPOINT_NAME, train
    given = given_fields(argv)
    cfg = config_from_args(a, given)
    resume = None if a.resume is None else (a.resume or os.path.join(cfg.out, CHECKPOINT_NAME))
    if resume is None and int(os.environ.get("RANK", "0")) == 0:
        warn_if_too_big_for_a_cpu(cfg)
    summary = train(cfg, resume=resume, overwrite=a.overwrite, given=given)
    if int(os.environ.get("RANK", "0")) == 0:
        if summary["interrupted"]:
            print(f"interrupted at step {summary['step']} (epoch {summary['epoch']}); checkpoint: "
                  f"{summary['checkpoint']}; continue with --resume", file=sys.stderr)
            return EXIT_INTERRUPTED
        print(f"trained to step {summary['step']} (epoch {summary['epoch']}) on {summary['device']}"
              f" x{summary['world_size']}; last losses {summary['last']}")
        print(f"checkpoint: {summary['checkpoint']}\nlog:        {summary['log']}\ncurve:      {summary['curve']}")
    return 0


#: A model at least this wide, or a template at least this large, is paper-sized: on a CPU one step of it takes
#: tens of seconds to minutes (170 s measured for the paper's 6,890 vertices at width 1024 on 2 cores).
PAPER_SIZED_CHANNELS, PAPER_SIZED_VERTICES = 512, 3000


def warn_if_too_big_for_a_cpu(cfg: TrainConfig) -> None:
    """Say so on stderr, with the command of a run that fits, when a paper-sized model is about to train on a CPU."""
    from .train import resolve_device
    try:
        on_cpu = resolve_device(cfg.device).type == "cpu"
    except (RuntimeError, ValueError):
        return      # an unavailable device is train()'s error to report
    if on_cpu and (cfg.feat_channels >= PAPER_SIZED_CHANNELS or cfg.vertices >= PAPER_SIZED_VERTICES):
        print(f"aniformer train: warning: a paper-sized model ({cfg.vertices} vertices, width {cfg.feat_channels}) "
              f"on a CPU takes minutes per step; a run of minutes: aniformer train --schedule cpu --out "
              f"runs/cpu", file=sys.stderr)


def _cmd_eval(a, argv) -> int:
    from .evaluate import evaluate_checkpoint, format_report
    out = a.out or os.path.join(os.path.dirname(os.path.abspath(a.checkpoint)), "eval.json")
    report = evaluate_checkpoint(a.checkpoint, out=out, pairs=a.pairs, batch_size=a.batch_size, device=a.device,
                                 backend=a.backend, precision=a.precision)
    print(format_report(report["splits"]))
    print(f"report: {out}")
    return 0


def _cmd_animate(a, argv) -> int:
    from .animate import animate_files
    driving = a.driving[0] if len(a.driving) == 1 else a.driving
    res = animate_files(a.target, driving, a.checkpoint, a.out, fmt=a.format, device=a.device,
                        backend=a.backend, max_rows=a.rows, precision=a.precision, cuda_graph=a.cuda_graph,
                        overwrite=a.overwrite)
    print(f"{len(res['meshes'])} frames written to {os.path.abspath(a.out)}; preview: {res['preview']}")
    return 0


def _cmd_demo(a, argv) -> int:
    from .demo import run_demo
    res = run_demo(a.out, quick=a.quick, device=a.device, seed=a.seed, steps=a.steps, overwrite=a.overwrite)
    if a.json:
        print(json.dumps(res, indent=2, default=str))
    return 0


def _add_precision(p) -> None:
    from .inference import PRECISIONS
    p.add_argument("--precision", choices=PRECISIONS, default="fp32",
                   help="precision policy (aniformer.inference.Precision)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="aniformer", description="AniFormer on aniformer-kernels: train, evaluate (PMD), "
                     "animate meshes, or run the end-to-end demo.")
    parser.add_argument("--debug", action="store_true", help="show the traceback of a failure instead of one line")
    parser.add_argument("--verbose", action="store_true",
                        help="show the details: warp's start-up banner and kernel load times")
    sub = parser.add_subparsers(dest="command", required=True)
    _train_parser(sub)

    p = sub.add_parser("eval", help="PMD of a checkpoint on seen/unseen motions and identities, plus the baseline",
                       formatter_class=_Help)
    p.add_argument("--checkpoint", required=True, help="a checkpoint.pt of aniformer train")
    p.add_argument("--out", default=None, help="JSON report (default: eval.json next to the checkpoint)")
    p.add_argument("--pairs", type=count, default=256, help="pairs per split")
    p.add_argument("--batch-size", type=count, default=8, help="pairs per forward pass")
    p.add_argument("--device", type=device_name, default="auto", help="auto, cpu, cuda, cuda:1, ...")
    p.add_argument("--backend", choices=BACKENDS, default=None, help="override the checkpoint's backend")
    _add_precision(p)
    _common(p)

    p = sub.add_parser("animate", help="pose a target mesh with a driving sequence; meshes + preview PNG",
                       formatter_class=_Help)
    p.add_argument("--target", required=True, help="target mesh (OBJ/PLY/OFF) in its rest pose")
    p.add_argument("--driving", required=True, nargs="+", help="a directory of frames or the frame files in order")
    p.add_argument("--checkpoint", required=True, help="a checkpoint.pt of aniformer train")
    p.add_argument("--out", required=True, help="output directory (new or empty)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the frames and preview of an earlier animation in OUT")
    p.add_argument("--format", choices=("obj", "ply"), default="obj", help="format of the frames written")
    p.add_argument("--rows", type=count, default=6, help="frames shown in the preview")
    p.add_argument("--device", type=device_name, default="auto", help="auto, cpu, cuda, cuda:1, ...")
    p.add_argument("--backend", choices=BACKENDS, default=None, help="override the checkpoint's backend")
    _add_precision(p)
    p.add_argument("--cuda-graph", action="store_true", help="replay each window from a CUDA graph (CUDA only)")
    _common(p)

    p = sub.add_parser("demo", help="synthetic data -> short training -> PMD vs baseline -> animation + preview",
                       formatter_class=_Help)
    p.add_argument("--out", default="aniformer_demo", help="output directory (new or empty)")
    p.add_argument("--overwrite", action="store_true", help="replace the outputs of an earlier demo in OUT")
    p.add_argument("--quick", action="store_true", help="tiny sizes, seconds not minutes (a smoke test)")
    p.add_argument("--device", type=device_name, default="auto", help="auto, cpu, cuda, cuda:1, ...")
    p.add_argument("--seed", type=int, default=0, help="seed of the training run")
    p.add_argument("--steps", type=count, default=None, help="override the schedule's number of steps")
    p.add_argument("--json", action="store_true", help="also print the summary as JSON")
    _common(p)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    if args.verbose:
        from .console import set_verbose
        set_verbose(True)
    command = {"train": _cmd_train, "eval": _cmd_eval, "animate": _cmd_animate, "demo": _cmd_demo}[args.command]
    try:
        return command(args, argv)
    except EXPECTED_FAILURES as exc:
        if args.debug:
            raise
        print(f"aniformer {args.command}: error: {one_line(exc)}", file=sys.stderr)
        return 1


def one_line(exc: BaseException) -> str:
    """The message of an expected failure on one line (a KeyError's without its quotes)."""
    text = str(exc.args[0]) if isinstance(exc, KeyError) and exc.args else str(exc)
    text = " ".join(text.split()) or type(exc).__name__
    return text if not isinstance(exc, OSError) or exc.filename is None or str(exc.filename) in text \
        else f"{exc.filename}: {text}"


if __name__ == "__main__":
    sys.exit(main())
