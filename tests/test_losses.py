"""Losses and PMD against float64 formulas written another way (numpy, explicit loops), and gradcheck."""

import numpy as np
import pytest
import torch

from aniformer.losses import LossWeights, aniformer_loss, edge_loss, motion_loss, reconstruction_loss
from aniformer.metrics import in_paper_units, pmd


def _batch(N=3, T=4, V=9, F=7, seed=0):
    """Random sequences with per-sample face lists (each a random vertex relabelling of one template)."""
    g = torch.Generator().manual_seed(seed)
    gt = torch.randn(N, T, 3, V, generator=g, dtype=torch.float64)
    pred = gt + 0.1 * torch.randn(N, T, 3, V, generator=g, dtype=torch.float64)
    template = torch.stack([torch.randperm(V, generator=g)[:3] for _ in range(F)])
    faces = torch.stack([torch.randperm(V, generator=g)[template] for _ in range(N)])
    return pred, gt, faces


def _np_edge(pred, gt, faces):
    """The public per-sample formula: loop over samples and frames, lengths with numpy, mean over faces."""
    p, g, f = pred.numpy(), gt.numpy(), faces.numpy()
    scores = []
    for n in range(p.shape[0]):
        for t in range(p.shape[1]):
            P, G = p[n, t].T, g[n, t].T                    # (V, 3)
            A, B, C = f[n, :, 0], f[n, :, 1], f[n, :, 2]
            s = np.zeros(len(A))
            for i, j in ((A, B), (B, C), (A, C)):
                s += np.abs(np.sqrt(((P[i] - P[j]) ** 2).sum(1)) / np.sqrt(((G[i] - G[j]) ** 2).sum(1)) - 1)
            scores.append(s.mean())
    return float(np.mean(scores))


def test_reconstruction_matches_numpy():
    pred, gt, _ = _batch()
    want = np.mean((pred.numpy() - gt.numpy()) ** 2)
    assert reconstruction_loss(pred, gt).item() == pytest.approx(want, rel=1e-12)


def test_edge_loss_matches_per_sample_formula_with_per_sample_faces():
    pred, gt, faces = _batch()
    assert edge_loss(pred, gt, faces).item() == pytest.approx(_np_edge(pred, gt, faces), rel=1e-12)
    # A shared (F, 3) face list means the same as that list repeated for every sample.
    shared = faces[0]
    assert edge_loss(pred, gt, shared).item() == pytest.approx(
        _np_edge(pred, gt, shared.expand(pred.shape[0], -1, -1)), rel=1e-12)


def test_edge_loss_zero_at_gt_and_invariant_to_vertex_relabelling():
    pred, gt, faces = _batch()
    assert edge_loss(gt, gt, faces).item() == 0.0
    perm = torch.randperm(gt.shape[-1], generator=torch.Generator().manual_seed(3))
    inv = torch.argsort(perm)                              # new index of each old vertex
    relabelled = edge_loss(pred[..., perm], gt[..., perm], inv[faces])
    assert relabelled.item() == pytest.approx(edge_loss(pred, gt, faces).item(), rel=1e-12)


def test_edge_loss_float32_and_bf16_inputs_are_float32():
    pred, gt, faces = _batch()
    ref = edge_loss(pred, gt, faces).item()
    assert edge_loss(pred.float(), gt.float(), faces).item() == pytest.approx(ref, rel=1e-5)
    out = edge_loss(pred.bfloat16(), gt.float(), faces)
    assert out.dtype == torch.float32 and out.item() == pytest.approx(ref, rel=0.1)


def test_motion_loss_matches_loop_and_vanishes_for_one_frame():
    pred, gt, _ = _batch(T=5)
    p, g = pred.numpy(), gt.numpy()
    terms = [((p[:, t] - p[:, t - 1]) - (g[:, t] - g[:, t - 1])) ** 2 for t in range(1, p.shape[1])]
    assert motion_loss(pred, gt).item() == pytest.approx(np.mean(terms), rel=1e-12)
    # Adding the same per-sample motion to both leaves it unchanged; a constant offset of pred costs nothing.
    assert motion_loss(pred + 3.0, gt).item() == pytest.approx(np.mean(terms), rel=1e-12)
    one = motion_loss(pred[:, :1].clone().requires_grad_(), gt[:, :1])
    assert one.item() == 0.0 and one.requires_grad


def test_total_is_weighted_sum():
    pred, gt, faces = _batch()
    w = LossWeights(rec=2.0, edge=0.5, motion=3.0)
    out = aniformer_loss(pred, gt, faces, w)
    want = 2.0 * out["rec"] + 0.5 * out["edge"] + 3.0 * out["motion"]
    assert out["loss"].item() == pytest.approx(want.item(), rel=1e-12)
    default = aniformer_loss(pred, gt, faces)
    assert default["loss"].item() == pytest.approx(
        (default["rec"] + 5e-4 * default["edge"] + 5e-4 * default["motion"]).item(), rel=1e-12)


def test_gradcheck_all_terms():
    pred, gt, faces = _batch(N=2, T=3, V=6, F=5)
    pred = pred.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda p: reconstruction_loss(p, gt), (pred,))
    assert torch.autograd.gradcheck(lambda p: edge_loss(p, gt, faces), (pred,))
    assert torch.autograd.gradcheck(lambda p: motion_loss(p, gt), (pred,))
    assert torch.autograd.gradcheck(lambda p: aniformer_loss(p, gt, faces)["loss"], (pred,))


def test_shape_errors_name_the_argument():
    pred, gt, faces = _batch()
    with pytest.raises(ValueError, match="pred"):
        reconstruction_loss(pred[:, :, :2], gt)
    with pytest.raises(ValueError, match="faces"):
        edge_loss(pred, gt, faces[:2])


def test_pmd_matches_npt_formula_and_ignores_translation():
    pred, gt, _ = _batch(N=2, T=3, V=50)
    got = pmd(pred, gt)
    assert got.shape == (2, 3)
    for n in range(2):
        for t in range(3):
            P, G = pred[n, t].numpy().T, gt[n, t].numpy().T      # (V, 3), as NPT loads meshes
            Pa = P - (P.max(0) + P.min(0)) / 2
            Ga = G - (G.max(0) + G.min(0)) / 2
            assert got[n, t].item() == pytest.approx(np.mean((Pa - Ga) ** 2), rel=1e-12)
    shifted = pmd(gt + torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)[:, None], gt)
    assert shifted.abs().max().item() < 1e-24
    assert in_paper_units(2.5e-4) == pytest.approx(2.5)
