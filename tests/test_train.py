"""aniformer.train below the command: one training step (``train_step``) on a tiny model on the CPU, and the loop
that calls it."""

import copy

import pytest
import torch

from aniformer import train as train_mod
from aniformer.data import PairDataset, SyntheticBodies
from aniformer.losses import aniformer_loss
from aniformer.train import TrainConfig, batch_on, build_model, lr_at, predict, read_log, train_step

ORIGIN = (0.0, 0.9, 0.0)


@pytest.fixture(autouse=True)
def reference_ops(monkeypatch):
    """The training step is under test, not the kernels: the reference ops (fast on the CPU)."""
    monkeypatch.setenv("ANIFORMER_KERNELS_BACKEND", "reference")


def tiny_config(**kw) -> TrainConfig:
    base = dict(vertices=200, sequence_frames=6, feat_channels=8, encoder_channels=(8, 8, 8, 8), pairs_per_epoch=6,
                batch_size=2, pool="max", device="cpu", progress=False, log_every=1)
    base.update(kw)
    return TrainConfig(**base)


def tiny_batch(seed=0):
    bodies = SyntheticBodies(n_vertices=200, n_frames=6)
    ds = PairDataset(bodies, list(bodies.train_identities), list(bodies.seen_motions), frames=3, pairs_per_epoch=2,
                     shuffle_vertices=True, seed=seed)
    ds.set_epoch(0)
    batch = torch.utils.data.default_collate([ds[0], ds[1]])
    return batch_on(batch, torch.device("cpu"), torch.float32)


def tiny_model(seed=0):
    torch.manual_seed(seed)
    model = build_model(tiny_config()).train()
    with torch.no_grad():   # gamma starts at 0: give the attention a share of the gradient
        for m in model.modules():
            if hasattr(m, "gamma"):
                m.gamma.fill_(0.1)
    return model


def _loss(model, batch) -> float:
    driving, target, gt, faces = batch
    with torch.no_grad():
        return aniformer_loss(predict(model, driving, target, ORIGIN), gt, faces)["loss"].item()


def test_train_step_is_the_hand_written_step():
    """forward in the origin's frame, the paper's loss, backward, Adam at the given lr: the same parameters bit for
    bit as the step written out, and the returned losses are those of the weights before the step."""
    batch = tiny_batch()
    driving, target, gt, faces = batch
    model = tiny_model()
    by_hand = copy.deepcopy(model)
    opt = torch.optim.Adam(model.parameters(), lr=5e-5)
    opt_hand = torch.optim.Adam(by_hand.parameters(), lr=5e-5)
    for step in range(2):
        lr = 1e-3 / (step + 1)
        before = _loss(model, batch)
        losses = train_step(model, opt, driving, target, gt, faces, lr=lr, origin=ORIGIN)
        assert set(losses) == {"loss", "rec", "edge", "motion"}
        assert not losses["loss"].requires_grad and losses["loss"].item() == pytest.approx(before, rel=1e-6)

        o = torch.tensor(ORIGIN).view(3, 1)
        pred = by_hand(driving - o, target - o) + o
        want = aniformer_loss(pred, gt, faces)
        opt_hand.zero_grad()
        want["loss"].backward()
        opt_hand.param_groups[0]["lr"] = lr
        opt_hand.step()
        for k in losses:
            assert torch.equal(losses[k], want[k].detach()), k
        for (name, a), b in zip(model.named_parameters(), by_hand.parameters()):
            assert torch.equal(a, b), (step, name)
    assert opt.param_groups[0]["lr"] == pytest.approx(5e-4)


def test_train_step_lowers_the_loss_and_never_accumulates_gradients():
    """A step lowers the loss of its batch; a stale ``.grad`` left on the parameters changes nothing (gradients are
    reset before the backward, as the CUDA-graphed forward needs)."""
    batch = tiny_batch()
    model = tiny_model()
    stale = copy.deepcopy(model)
    for p in stale.parameters():
        p.grad = torch.full_like(p, 1e3)
    before = _loss(model, batch)
    for m in (model, stale):
        train_step(m, torch.optim.Adam(m.parameters()), *batch, lr=1e-3, origin=ORIGIN)
    assert _loss(model, batch) < before
    assert all(torch.equal(a, b) for a, b in zip(model.parameters(), stale.parameters()))


def test_train_step_takes_any_forward_and_autocasts_it_under_bf16():
    """``forward`` is any callable of (driving, target) with autograd history (the graphed module's contract): it
    sees the inputs shifted into the origin's frame, under a bf16 autocast only with ``bf16=True``; the losses stay
    float32."""
    batch = tiny_batch()
    driving, target = batch[0], batch[1]
    model = tiny_model()
    seen = []

    def forward(d, t):
        seen.append((torch.is_autocast_enabled("cpu"), torch.get_autocast_dtype("cpu"), d, t))
        return model(d, t)

    opt = torch.optim.Adam(model.parameters())
    for bf16 in (False, True):
        losses = train_step(forward, opt, *batch, lr=1e-3, origin=ORIGIN, bf16=bf16)
        assert losses["loss"].dtype == torch.float32 and torch.isfinite(losses["loss"])
        enabled, dtype, d, t = seen[-1]
        assert enabled == bf16 and (not bf16 or dtype == torch.bfloat16)
        o = torch.tensor(ORIGIN).view(3, 1)
        torch.testing.assert_close(d, driving - o)
        torch.testing.assert_close(t, target - o)


def test_the_training_loop_takes_every_step_through_train_step(tmp_path, monkeypatch):
    """``train`` runs each optimizer step through ``train_step``, at ``lr_at``'s rate with the config's edge weight,
    and logs the losses it returns (log_every=1: a row per step)."""
    calls = []
    real = train_mod.train_step

    def recording(forward, optimizer, *tensors, lr, origin, bf16, weights):
        losses = real(forward, optimizer, *tensors, lr=lr, origin=origin, bf16=bf16, weights=weights)
        calls.append((lr, origin, losses["loss"].item(), weights.edge))
        return losses

    monkeypatch.setattr(train_mod, "train_step", recording)
    cfg = tiny_config(out=str(tmp_path), steps=4, lr=1e-3, lr_schedule="cosine", edge_weight=0.25)
    summary = train_mod.train(cfg)
    assert summary["step"] == 4 and len(calls) == 4
    assert [c[0] for c in calls] == pytest.approx([lr_at(cfg, s, 4) for s in range(4)])
    assert all(c[1] == cfg.origin and c[3] == 0.25 for c in calls)
    assert [r["loss"] for r in read_log(tmp_path / "log.csv")] == pytest.approx([c[2] for c in calls], rel=1e-6)


def test_resume_conflicts_are_the_run_defining_fields_that_differ():
    """Without ``given``, the fields set away from the defaults count as given; how far to go and how to run
    (steps, device, ...) may always change."""
    from aniformer.train import resume_conflicts
    stored = tiny_config(lr=1e-3)
    assert resume_conflicts(tiny_config(lr=1e-3, steps=9, backend="reference", log_every=5), stored) == []
    assert resume_conflicts(tiny_config(lr=2e-3, feat_channels=16), stored) == ["feat_channels", "lr"]
    assert resume_conflicts(tiny_config(), stored) == []                     # lr at its default: not given
    assert resume_conflicts(tiny_config(), stored, given=["lr", "steps"]) == ["lr"]   # given on purpose
