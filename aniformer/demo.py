"""``aniformer demo``: the whole pipeline end to end, sized for the machine it runs on.

1. generate synthetic bodies (:class:`aniformer.data.SyntheticBodies`);
2. train a short schedule (:func:`aniformer.train.train`), writing ``train/{checkpoint.pt, log.csv, loss.png}``;
3. evaluate PMD on the four splits against the unposed-target baseline (``eval.json``);
4. animate and score one clip per unseen motion, each posing an unseen identity by the performance of another
   (:func:`score_clips`), and show the median one (:func:`median_clip`): no single clip stands for the model, and the
   clips' PMDs spread widely (on the CPU schedule 8 to 167 x1e-4: an arm circle barely moves the body, a turn is the
   hardest). It goes through the same file path as ``aniformer animate`` (``driving/*.obj``, ``target.obj`` in;
   ``animation/frame_*.obj`` and ``animation/preview.png`` out); ``eval.json`` lists every clip's PMD;
5. print where everything went.

Schedules (:func:`demo_config`, :data:`SCHEDULES`). All use the paper's architecture (``pool=None``, driving and
target in the template's vertex order), windows of T = 3 and a rest-pose target (what ``animate`` is given). On a
CPU the paper's model and recipe (6,890 vertices, width 1024, lr 5e-5, 800k steps) would take weeks, so the CPU
schedule shrinks everything: a 400-vertex template, widths 64/(64, 64, 32, 32), 1,000 steps of batch 2 at lr 4e-3
(80x the paper's) decaying to 0 (cosine), and an edge-loss weight of 1e-2 (20x the paper's 5e-4). Measured on a
2-core machine with torch's default two threads: 152 s in all (119 s of training, 27 s of evaluation, 4 s for the
clips); unseen-motion PMD 65.0 against a baseline of 388.5 (x1e-4), the animated clip 23.1 against 407.0. On a GPU
the demo uses the full template and model with the fused kernels (backend ``auto``), lr 2e-4, 3,000 steps.
``quick`` is a smoke test of the pipeline at toy sizes (seconds; its PMD means nothing).
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from dataclasses import replace
from typing import Optional

import numpy as np
import torch

from .errors import refuse_unowned_outputs
from .train import TrainConfig, resolve_device

#: name -> (TrainConfig overrides, eval pairs per split)
#: 256 eval pairs on the CPU as on the GPU (~20 s there): on 32 the unseen-motion PMDs of this schedule's checkpoints
#: lie 27-77 % above their 1,024-pair values.
#: The CPU schedule's edge weight: at the paper's 5e-4 (lr 2e-3, 500 steps of batch 4) the surfaces come out crumpled
#: and torn (thin detached arms, a spiky head), the edge term ending at 0.61 (each edge 20 % off its length on
#: average); at 1e-2 with the lr and batch below they are smooth (edge term 0.23) and the PMD is lower on every split
#: (unseen motions 70.6 -> 65.0, x1e-4). Unseen-motion PMDs of the runs behind it (one thread, which sums in another
#: order than two: the final schedule gives 68.5 there): at 500 steps of batch 4, lr 2e-3, edge weight 5e-3 75.0,
#: 1e-2 77.7, 2e-2 83.0 (smooth), 5e-2 150.7 (too stiff); edge 2e-2 at lr 1e-3 95.2, 4e-3 75.7, 8e-3 94.0; at lr 4e-3
#: the same 2,000 pairs as 1,000 steps of batch 2: edge 2e-2 70.9, 1e-2 68.5; as 2,000 of batch 1 (edge 2e-2) 72.0.
#: The GPU schedule trains in bf16 with the fused kernels: with the cosine schedule its fit matches the float32
#: reference ops' within 2 %, and at 2,048 vertices the cosine decay lowers every split's PMD against a constant lr
#: (unseen motions 61.9 -> 54.0, fused bf16).
SCHEDULES = {
    "gpu": (dict(vertices=6890, feat_channels=1024, encoder_channels=(1024, 512, 512, 256), batch_size=2,
                 lr=2e-4, lr_schedule="cosine", bf16=True, steps=3000, pairs_per_epoch=8000, save_every=1000,
                 target_pose="rest"), 256),
    "cpu": (dict(vertices=400, feat_channels=64, encoder_channels=(64, 64, 32, 32), batch_size=2, lr=4e-3,
                 lr_schedule="cosine", edge_weight=1e-2, steps=1000, pairs_per_epoch=2000, save_every=10_000,
                 target_pose="rest"), 256),
    "quick": (dict(vertices=200, sequence_frames=8, feat_channels=8, encoder_channels=(8, 8, 8, 8), batch_size=2,
                   lr=1e-3, steps=3, pairs_per_epoch=6, save_every=10_000, target_pose="rest", log_every=1), 2),
}


def demo_config(out: str, device: torch.device, *, quick: bool = False, seed: int = 0,
                steps: Optional[int] = None) -> "tuple[TrainConfig, int, str]":
    """(training config, eval pairs per split, schedule name) for this device."""
    name = "quick" if quick else ("gpu" if device.type == "cuda" else "cpu")
    overrides, eval_pairs = SCHEDULES[name]
    cfg = replace(TrainConfig(), **overrides, seed=seed, device=str(device), out=os.path.join(out, "train"))
    if steps is not None:
        cfg.steps = steps
    return cfg, eval_pairs, name


#: What the demo writes into its folder; ``overwrite`` deletes exactly these.
DEMO_OUTPUTS = ("train", "driving", "animation", "target.obj", "eval.json")


def clear_earlier_demo(out: str, overwrite: bool) -> None:
    """Make ``out`` ready for a demo: new or empty, or holding an earlier demo's outputs, which ``overwrite``
    deletes (saying so). A folder holding anything else is refused."""
    if not os.path.isdir(out):
        return
    entries = sorted(os.listdir(out))
    refuse_unowned_outputs(out, entries, DEMO_OUTPUTS.__contains__, "the demo",
                           f"an earlier demo ({', '.join(entries)})", overwrite)
    for e in entries:
        path = os.path.join(out, e)
        if os.path.isdir(path):
            shutil.rmtree(path)
        else:
            os.remove(path)
    if entries:
        print(f"[demo] --overwrite: deleted the earlier demo's {', '.join(entries)} in {out}", file=sys.stderr)


def clip_pmd(result: np.ndarray, bodies, target_id: int, motion: int) -> "tuple[float, float]":
    """(PMD, baseline PMD) in units of 1e-4 of an animated sequence ``result`` (T, V, 3) of identity ``target_id``
    performing ``motion``, against its ground truth; the baseline is the rest-pose target held still."""
    from .metrics import in_paper_units, pmd
    gt = torch.from_numpy(bodies.sequence(target_id, motion)).transpose(1, 2)
    rest = torch.from_numpy(bodies.rest(target_id)).T.expand_as(gt)
    return (in_paper_units(pmd(torch.from_numpy(result).transpose(1, 2), gt).mean().item()),
            in_paper_units(pmd(rest, gt).mean().item()))


def score_clips(model, bodies, cfg: TrainConfig, device: torch.device) -> "list[dict]":
    """The demo's candidate clips, each animated whole and scored: one per unseen motion, the k-th posing test
    identity k (cyclically) by the motion of test identity k + 1, from the rest pose (what ``animate`` is given)."""
    from .animate import animate
    ids = list(bodies.test_identities)
    clips = []
    for k, motion in enumerate(bodies.unseen_motions):
        target_id, driver_id = ids[k % len(ids)], ids[(k + 1) % len(ids)]
        result = animate(model, bodies.sequence(driver_id, motion), bodies.rest(target_id), window=cfg.frames,
                         device=device, origin=cfg.origin)
        p, base = clip_pmd(result, bodies, target_id, motion)
        clips.append({"target": int(target_id), "driver": int(driver_id), "motion": int(motion),
                      "motion_name": bodies.motion_name(motion), "pmd_x1e-4": p, "baseline_pmd_x1e-4": base})
    return clips


def median_clip(clips: "list[dict]") -> dict:
    """The clip of median PMD; of an even number, the worse of the two middle ones."""
    return sorted(clips, key=lambda c: c["pmd_x1e-4"])[len(clips) // 2]


def run_demo(out: str = "aniformer_demo", *, quick: bool = False, device: str = "auto", seed: int = 0,
             steps: Optional[int] = None, overwrite: bool = False) -> dict:
    """Run the demo into directory ``out`` (new, empty, or an earlier demo's with ``overwrite``); returns a summary
    (paths, PMDs, timings) and prints it."""
    from .animate import animate_files, write_mesh, write_meshes
    from .evaluate import evaluate, format_report
    from .train import load_model, make_bodies, shuffles, train

    t_start = time.time()
    dev = resolve_device(device)
    cfg, eval_pairs, schedule = demo_config(out, dev, quick=quick, seed=seed, steps=steps)
    clear_earlier_demo(out, overwrite)
    os.makedirs(out, exist_ok=True)
    print(f"[demo] schedule {schedule!r} on {dev}: {cfg.vertices} vertices, width {cfg.feat_channels}/"
          f"{list(cfg.encoder_channels)}, {cfg.steps} steps of batch {cfg.batch_size}, lr {cfg.lr:g}")

    t = time.time()
    bodies = make_bodies(cfg)
    print(f"[demo] synthetic {cfg.kind} bodies: {bodies.n_vertices} vertices, {len(bodies.train_identities)} "
          f"train / {len(bodies.test_identities)} test identities, {len(bodies.seen_motions)} seen / "
          f"{len(bodies.unseen_motions)} unseen motions ({time.time() - t:.1f} s)")

    t = time.time()
    summary = train(cfg)
    t_train = time.time() - t
    print(f"[demo] trained {summary['step']} steps in {t_train:.1f} s; final loss {summary['last'].get('loss')}")

    model, cfg, _ = load_model(summary["checkpoint"], dev)
    t = time.time()
    splits = evaluate(model, bodies, frames=cfg.frames, pairs=eval_pairs, batch_size=8, device=dev,
                      shuffle_vertices=shuffles(cfg), target_pose=cfg.target_pose, origin=cfg.origin)
    print(f"[demo] PMD (units of 1e-4; {eval_pairs} pairs per split, {time.time() - t:.1f} s):")
    print(format_report(splits))

    # Animation: the median of one scored clip per unseen motion (unseen target and driver identities).
    t = time.time()
    clips = score_clips(model, bodies, cfg, dev)
    clip = median_clip(clips)
    t_clips = time.time() - t
    target_id, driver_id, motion = clip["target"], clip["driver"], clip["motion"]
    driving = bodies.sequence(driver_id, motion)
    target = bodies.rest(target_id)
    faces = np.asarray(bodies.faces)
    driving_paths = write_meshes(os.path.join(out, "driving"), driving, faces, "obj")
    target_path = os.path.join(out, "target.obj")
    write_mesh(target_path, target, faces)
    anim = animate_files(target_path, os.path.join(out, "driving"), summary["checkpoint"],
                         os.path.join(out, "animation"), device=str(dev))
    anim_pmd, anim_base = clip_pmd(anim["result"], bodies, target_id, motion)
    eval_path = os.path.join(out, "eval.json")
    with open(eval_path, "w") as f:
        json.dump({"schedule": schedule, "splits": splits, "clips": clips, "animated_clip": clip,
                   "config": cfg.to_dict()}, f, indent=2)

    total = time.time() - t_start
    unseen = splits["unseen_motions"]
    beats = all(r["pmd"] < r["baseline_pmd"] for r in splits.values())
    ranked = sorted(c["pmd_x1e-4"] for c in clips)
    print(f"[demo] animation: the median of {len(clips)} clips (one per unseen motion, unseen identities; "
          f"{t_clips:.1f} s): identity {target_id} with {clip['motion_name']!r} driven by identity {driver_id}, "
          f"PMD {anim_pmd:.3f} vs baseline {anim_base:.3f} (x1e-4; the clips' PMDs run from {ranked[0]:.1f} to "
          f"{ranked[-1]:.1f}, mean {np.mean(ranked):.1f})")
    print(f"[demo] unseen motions: PMD {unseen['pmd_x1e-4']:.3f} vs baseline {unseen['baseline_pmd_x1e-4']:.3f} "
          f"(x1e-4) -> {'below the baseline on every split' if beats else 'NOT below the baseline everywhere'}")
    print(f"[demo] outputs in {os.path.abspath(out)}:\n"
          f"  preview     {anim['preview']}\n"
          f"  animation   {os.path.dirname(anim['meshes'][0])}/frame_*.obj ({len(anim['meshes'])} frames)\n"
          f"  inputs      {target_path}, {os.path.dirname(driving_paths[0])}/\n"
          f"  evaluation  {eval_path}\n"
          f"  training    {summary['checkpoint']}, {summary['log']}, {summary['curve']}\n"
          f"[demo] done in {total:.0f} s")
    return {"schedule": schedule, "device": str(dev), "seconds": total, "train_seconds": t_train,
            "splits": splits, "beats_baseline": beats, "animation_pmd_x1e-4": anim_pmd,
            "animation_baseline_pmd_x1e-4": anim_base, "clips": clips, "animated_clip": clip,
            "preview": anim["preview"], "animation": anim["meshes"],
            "eval": eval_path, "checkpoint": summary["checkpoint"], "log": summary["log"],
            "curve": summary["curve"]}

