"""The precision policy and CUDA-graph inference (aniformer.inference)."""

import copy

import pytest
import torch

from aniformer import public_structure as pub
from aniformer import from_public_checkpoint
from aniformer.inference import GraphedModel, PolicyForward, Precision, graphed_for_training, own_grads
from aniformer.model import AniFormer


def _model(backend="reference", C=32):
    torch.manual_seed(0)
    m = AniFormer(feat_channels=C, encoder_channels=(C, C // 2, C // 2, C // 2), max_frames=4, backend=backend)
    with torch.no_grad():   # the gammas start at 0: make the attention reach the output
        for name, p in m.named_parameters():
            if name.endswith("attention.gamma"):
                p.fill_(0.5)
            elif name == "temporal_embed":
                p.normal_(0.0, 0.1)
    return m.eval()


def _inputs(V=37, N=1, T=2, device="cpu", seed=1):
    g = torch.Generator().manual_seed(seed)
    return (0.5 * torch.randn(N, T, 3, V, generator=g)).to(device), (0.5 * torch.randn(N, 3, V, generator=g)).to(device)


def test_unknown_precision_is_named():
    with pytest.raises(ValueError, match="'fp16'"):
        Precision("fp16")


def test_flags_are_restored():
    old_mm, old_conv = torch.get_float32_matmul_precision(), torch.backends.cudnn.allow_tf32
    with Precision("tf32").flags():
        assert torch.get_float32_matmul_precision() == "high" and torch.backends.cudnn.allow_tf32
    with Precision("fp32").flags():
        assert torch.get_float32_matmul_precision() == "highest" and not torch.backends.cudnn.allow_tf32
    assert (torch.get_float32_matmul_precision(), torch.backends.cudnn.allow_tf32) == (old_mm, old_conv)


@pytest.mark.parametrize("policy", ["fp32", "bf16"])
def test_end_to_end_error_against_float64(policy):
    """The whole model's output under each policy against the same weights in float64 (error relative to max |ref|):
    fp32 within 1e-5; bf16 at most twice the error of the public structure in plain PyTorch under the same policy
    (the peer, same weights through the converter), and of bf16's size (the policy really ran in bf16)."""
    V, T = 37, 2
    torch.manual_seed(0)
    public = pub.randomize_(pub.Transformer3D(num_points=V, bottleneck_size=128, video_len=T), seed=0)
    model = from_public_checkpoint(public.state_dict(), backend="reference")
    driving, target = _inputs(V=V, T=T)

    def err(m):
        ref = copy.deepcopy(m).double()(driving.double(), target.double())
        with torch.no_grad(), Precision(policy).apply("cpu"):
            out = m(driving, target)
        assert torch.isfinite(out).all()
        return ((out.double() - ref).abs().max() / ref.abs().max()).item()

    ours, peer = err(model), err(public)   # (max-abs errors: the two output layouts do not matter)
    if policy == "fp32":
        assert ours <= 1e-5, ours
    else:
        assert 1e-4 < ours <= 2 * peer, (ours, peer)
    print(f"{policy}: ours {ours:.3g}, plain {peer:.3g}")


def test_graphed_model_needs_cuda():
    if torch.cuda.is_available():
        pytest.skip("CUDA present")
    with pytest.raises(RuntimeError, match="CUDA"):
        GraphedModel(_model())


def test_graphed_training_takes_cuda_tensors_only():
    with pytest.raises(ValueError, match="CUDA tensors"):
        graphed_for_training(_model(), *_inputs())


class _StaticGradScale(torch.autograd.Function):
    """``x * w`` whose backward writes ``w``'s gradient into one persistent buffer and returns a view of it, as a
    backward replayed by ``torch.cuda.make_graphed_callables`` does."""

    @staticmethod
    def forward(ctx, x, w, buf):
        ctx.save_for_backward(x)
        ctx.buf = buf
        return x * w

    @staticmethod
    def backward(ctx, g):
        (x,) = ctx.saved_tensors
        ctx.buf.copy_((g * x).sum(0))
        return None, ctx.buf.detach(), None


@pytest.mark.parametrize("hooked", [False, True])
def test_own_grads_keeps_grads_apart_from_a_static_buffer(hooked):
    """Without own_grads, autograd keeps the returned view as .grad: zeroing it and replaying then doubles the
    gradient, and two backwards accumulate the second twice. With it, the sums are
    right whether .grad is zeroed, set to None, or accumulated."""
    mod = torch.nn.Module()
    mod.w = torch.nn.Parameter(torch.randn(5))
    buf = torch.zeros(5)
    if hooked:
        own_grads(mod)
        own_grads(mod)   # a second call adds no second hook
    x1, x2 = torch.randn(2, 3, 5).unbind(0)
    grads = {}
    _StaticGradScale.apply(x1, mod.w, buf).sum().backward()   # .grad was None
    mod.w.grad.zero_()
    _StaticGradScale.apply(x1, mod.w, buf).sum().backward()
    grads["zeroed"] = mod.w.grad.clone()
    mod.w.grad = None
    _StaticGradScale.apply(x1, mod.w, buf).sum().backward()
    _StaticGradScale.apply(x2, mod.w, buf).sum().backward()
    grads["accumulated"] = mod.w.grad.clone()
    want = {"zeroed": x1.sum(0), "accumulated": x1.sum(0) + x2.sum(0)}
    for k, g in grads.items():
        if hooked:
            torch.testing.assert_close(g, want[k], msg=lambda m, k=k: f"{k}: {m}")
        else:   # the Function reproduces the hazard (else the hooked case would prove nothing)
            assert not torch.allclose(g, want[k]), k


@pytest.mark.gpu
@pytest.mark.parametrize("set_to_none", [False, True])
def test_graphed_training_step_matches_eager(set_to_none):
    """Forward and backward replayed from CUDA graphs give eager's loss and gradients, step after step (the
    parameters change in place between replays), with gradients zeroed in place or set to None between steps
    (zeroed in place without own_grads, the second step's graphed gradients would be eager's doubled)."""
    torch.manual_seed(3)
    eager = _model(backend=None, C=64).cuda().train()
    graphed_src = copy.deepcopy(eager)
    driving, target = _inputs(V=6890, N=2, T=3, device="cuda", seed=1)
    graphed = graphed_for_training(graphed_src, driving, target, "fp32")
    # Eager under the same policy: torch's default runs cuDNN convolutions in TF32 (cudnn.allow_tf32), the fp32
    # policy does not (on the H200 that difference alone moved the loss by 2.4e-5 relative).
    eager_fp32 = PolicyForward(eager, "fp32")
    # SGD, not Adam: Adam's first step is lr * g / (|g| + eps), about lr * sign(g), so an element whose gradient
    # is at float-noise level (temporal_embed starts at zero) would step by +-lr in directions that can differ
    # between the two runs. SGD keeps parameter differences at lr times the gradient differences, which are
    # compared first against the largest gradient of the model.
    opts = [torch.optim.SGD(m.parameters(), lr=1e-2, momentum=0.9) for m in (eager, graphed_src)]
    for step in range(3):
        # Both models step from eager's parameters, copied in place (which the replays must see): float32 noise
        # between the two models' parameters would otherwise grow step by step (by step 2 a graphed gradient of
        # extractor.conv1.weight drifts 2.8e-5 off eager's, 8e-5 of the largest gradient).
        with torch.no_grad():
            for a, b in zip(eager.parameters(), graphed_src.parameters()):
                b.copy_(a)
        d, t = _inputs(V=6890, N=2, T=3, device="cuda", seed=10 + step)
        losses = []
        for m, opt in zip((eager_fp32, graphed), opts):
            opt.zero_grad(set_to_none=set_to_none)
            loss = m(d, t).square().mean()
            loss.backward()
            losses.append(loss.item())
        assert abs(losses[0] - losses[1]) <= 1e-5 * abs(losses[0]), (step, losses)
        scale = max(p.grad.abs().max().item() for p in eager.parameters())
        for (name, a), b in zip(eager.named_parameters(), graphed_src.parameters()):
            torch.testing.assert_close(b.grad, a.grad, rtol=1e-4, atol=1e-5 * scale,
                                       msg=lambda m, name=name, step=step: f"step {step}, grad of {name}: {m}")
        for opt in opts:
            opt.step()
        for (name, a), b in zip(eager.named_parameters(), graphed_src.parameters()):
            torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5,
                                       msg=lambda m, name=name, step=step: f"step {step}, {name}: {m}")


@pytest.mark.gpu
@pytest.mark.parametrize("policy", ["fp32", "bf16"])
def test_graphed_model_matches_eager(policy):
    model = _model(backend=None, C=64).cuda()
    graphed = GraphedModel(model, policy)
    for seed in (1, 2):   # the second call replays the captured graph on new inputs
        driving, target = _inputs(V=6890, N=2, T=3, device="cuda", seed=seed)
        with torch.no_grad(), Precision(policy).apply("cuda"):
            eager = model(driving, target).float()
        out = graphed(driving, target).float()
        tol = 1e-5 if policy == "fp32" else 2e-2
        assert torch.allclose(out, eager, atol=tol * eager.abs().max().item(), rtol=0), (policy, seed)
    assert len(graphed._graphs) == 1
