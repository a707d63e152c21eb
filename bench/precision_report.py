"""End-to-end error of each precision policy: AniFormer's output under ``fp32``, ``tf32`` and ``bf16``
(:class:`aniformer.inference.Precision`) against the same weights in float64, on random weights and on a trained
checkpoint.

Reported per policy, over a fixed set of inputs:

* ``rel_max_err``  -- max |out - out64| / max |out64| (the bound the tests use);
* ``rms_err``      -- root-mean-square of out - out64, in the meshes' units;
* ``pmd``          -- (checkpoint only) PMD of the policy's prediction against the ground truth, next to the float64
  model's PMD: the number a user compares to decide whether a policy is safe (units of 1e-4).

The float64 reference runs the reference backend (plain PyTorch ops); the policies run ``--backend`` (default:
auto, i.e. the fused kernels on a GPU). On a CPU ``tf32`` equals ``fp32`` (there is no TF32 there) and only the
reference backend runs.

    python bench/precision_report.py [--checkpoint CKPT] [--device cuda] [--V 6890] [--out DIR]
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from aniformer.inference import PRECISIONS, Precision  # noqa: E402
from bench.harness import device_name, environment, worst_error  # noqa: E402


def _errors(model, model64, batches, policy: Precision, device) -> dict:
    worst, sq, n, ref_max = 0.0, 0.0, 0, 0.0
    preds = []
    for driving, target in batches:
        with torch.no_grad():
            ref = model64(driving.double(), target.double())
            with policy.apply(device.type):
                out = model(driving, target).double()
        worst = worst_error(worst, (out - ref).abs().max().item())
        ref_max = max(ref_max, ref.abs().max().item())
        sq += (out - ref).pow(2).sum().item()
        n += out.numel()
        preds.append((out, ref))
    return {"rel_max_err": worst / ref_max, "rms_err": (sq / n) ** 0.5}, preds


def _random_case(args, device):
    from aniformer.model import AniFormer
    torch.manual_seed(0)
    C = args.width
    model = AniFormer(feat_channels=C, encoder_channels=(C, C // 2, C // 2, C // 4), max_frames=args.frames,
                      backend=args.backend)
    with torch.no_grad():   # the public code starts the gammas and the embedding at 0: make every block count
        for name, p in model.named_parameters():
            if name.endswith("attention.gamma"):
                p.fill_(0.5)
            elif name == "temporal_embed":
                p.normal_(0.0, 0.1)
    g = torch.Generator().manual_seed(1)
    batches = [tuple((0.5 * torch.randn(*s, generator=g)).to(device) for s in
                     ((args.batch, args.frames, 3, args.V), (args.batch, 3, args.V))) for _ in range(2)]
    return model, batches, None


def _checkpoint_case(args, device):
    from aniformer.data import PairDataset
    from aniformer.evaluate import EVAL_SEED, split_members
    from aniformer.train import load_model, make_bodies, shuffles
    model, cfg, _ = load_model(args.checkpoint, device, backend=args.backend)
    bodies = make_bodies(cfg)
    ids, motions = split_members(bodies, "unseen_motions")
    ds = PairDataset(bodies, list(ids), list(motions), frames=cfg.frames, pairs_per_epoch=args.pairs,
                     shuffle_vertices=shuffles(cfg), seed=EVAL_SEED + 1, target_pose=cfg.target_pose)
    ds.set_epoch(0)
    o = torch.tensor(cfg.origin or (0.0, 0.0, 0.0), device=device).view(3, 1)
    batches, gts = [], []
    for i in range(len(ds)):
        s = ds[i]
        batches.append((torch.as_tensor(s["driving"])[None].float().to(device) - o,
                        torch.as_tensor(s["target"])[None].float().to(device) - o))
        gts.append(torch.as_tensor(s["gt"])[None].double().to(device) - o.double())
    return model, batches, gts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=None, help="a checkpoint of `aniformer train` (else random weights)")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--backend", default=None, help="backend of the policies' runs (default: auto)")
    ap.add_argument("--V", type=int, default=None, help="vertices for random weights (default 6890 GPU, 500 CPU)")
    ap.add_argument("--width", type=int, default=None, help="model width for random weights (default 1024 GPU, 64 CPU)")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--pairs", type=int, default=8, help="evaluation pairs of the checkpoint case")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    device = torch.device(args.device)
    gpu = device.type == "cuda"
    args.V = args.V or (6890 if gpu else 500)
    args.width = args.width or (1024 if gpu else 64)
    from aniformer.metrics import in_paper_units, pmd
    model, batches, gts = (_checkpoint_case if args.checkpoint else _random_case)(args, device)
    model = model.to(device).eval()
    model64 = copy.deepcopy(model).double()
    for m in model64.modules():          # the float64 oracle runs the reference ops
        if hasattr(m, "backend"):
            m.backend = "reference"
    rows = []
    for name in PRECISIONS:
        errs, preds = _errors(model, model64, batches, Precision(name), device)
        row = {"policy": name, "weights": "checkpoint" if args.checkpoint else "random", **errs}
        if gts is not None:
            n = len(gts)
            row["pmd_x1e-4"] = in_paper_units(sum(pmd(p, g).mean().item() for (p, _), g in zip(preds, gts)) / n)
            row["pmd64_x1e-4"] = in_paper_units(sum(pmd(r, g).mean().item() for (_, r), g in zip(preds, gts)) / n)
        rows.append(row)
    env = environment(device)
    what = args.checkpoint or f"random weights, width {args.width}, V = {args.V}, B = {args.batch}, T = {args.frames}"
    lines = [f"Precision policies vs float64 ({what}; {env['gpu']}, torch {env['torch']}, commit {env['commit']})", "",
             "| policy | max err / max |ref| | rms err |" + (" PMD ×1e-4 (float64: same inputs) |" if gts else ""),
             "| --- | --- | --- |" + (" --- |" if gts else "")]
    for r in rows:
        extra = f" {r['pmd_x1e-4']:.4f} ({r['pmd64_x1e-4']:.4f}) |" if gts else ""
        lines.append(f"| {r['policy']} | {r['rel_max_err']:.3g} | {r['rms_err']:.3g} |{extra}")
    text = "\n".join(lines)
    print(text)
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        tag = "checkpoint" if args.checkpoint else "random"
        with open(os.path.join(args.out, f"precision_{tag}.json"), "w") as f:
            json.dump({"rows": rows, "env": env, "what": what, "device": device_name(device)}, f, indent=1)
        with open(os.path.join(args.out, f"precision_{tag}.md"), "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
