"""On the GPU, in bf16: the patched public-structure model and ``optimize()`` against float64, each within 2x the
error of the plain model under the same bf16 autocast; ``optimize()``'s graphed training steps equal eager steps.
``python -m pytest -q -m gpu tests/test_patch_gpu.py``."""

import copy

import pytest
import torch
import torch.nn.functional as F

import aniformer_kernels as ak
from aniformer_kernels.graphs import precision_policy
from aniformer_kernels.layout import is_channels_last
from aniformer import public_structure as pub

pytestmark = pytest.mark.gpu
V, WIDTH, N, T = 1000, 256, 2, 3


def _model(seed=0):
    torch.manual_seed(seed)
    return pub.randomize_(pub.Transformer3D(num_points=V, bottleneck_size=WIDTH, video_len=T), seed=seed).cuda()


def _inputs(seed=1):
    g = torch.Generator(device="cuda").manual_seed(seed)
    return (0.5 * torch.randn(N, T, 3, V, generator=g, device="cuda"),
            0.5 * torch.randn(N, 3, V, generator=g, device="cuda"),
            torch.randn(N, T, V, 3, generator=g, device="cuda"))


def _err(a, b):
    return ((a.double() - b.double()).norm() / b.double().norm()).item()


def _bf16(model, driving, target, goal=None):
    model.zero_grad(set_to_none=True)
    with precision_policy("bf16", "cuda"):
        out = model(driving, target)
    if goal is not None:
        F.mse_loss(out.float(), goal).backward()
    return out.float()


#: The attention blocks' gamma: a scalar whose gradient is a sum over every output element with heavy cancellation,
#: so its error against float64 is noise in any precision. Measured on an H200 over 8 seeds x 4 blocks of this
#: model (bench/results/NVIDIA_H200/2026-12-25-cf-copies-73021f3/gamma-gradients.md): plain bf16's relative
#: error 0.009 to 2.5, float32's up to 0.82, the patched model's over plain's 0.14x to 28x. The 2x rule
#: cannot tell a kernel from the seed there; gamma's effect on the output and the loss is checked with the rest.
GAMMA = ".gamma"


def test_patched_bf16_within_twice_plain_bf16_error_against_float64():
    plain = _model()
    exact = copy.deepcopy(plain).double()
    patched = copy.deepcopy(plain)
    assert ak.patch(patched) == 20
    driving, target, goal = _inputs()
    want = exact(driving.double(), target.double())
    F.mse_loss(want, goal.double()).backward()
    for run in (plain, patched):
        _bf16(run, driving, target, goal)                                 # patched: the planning forward
    seen = {}

    def record_layout(module, args, out):                                  # returns None: the output stays
        seen.setdefault("cl", is_channels_last(out))

    h = patched.decoder.conv2.register_forward_hook(record_layout)
    got_plain, got = _bf16(plain, driving, target, goal), _bf16(patched, driving, target, goal)
    h.remove()
    assert seen["cl"], "activations between patched modules are channels-last on CUDA"
    e_plain, e = _err(got_plain, want), _err(got, want)
    assert e <= 2 * e_plain + 1e-4, (e, e_plain)
    worse = []
    for (name, p), q, r in zip(patched.named_parameters(), plain.parameters(), exact.parameters()):
        if (r.grad is None or r.grad.norm() < 1e-6 * max(1.0, r.norm().item()) or name.endswith("key_conv.bias")
                or name.endswith(GAMMA)):
            continue                                                       # unused, ~0, or noise (GAMMA)
        ep, eq = _err(p.grad, r.grad), _err(q.grad, r.grad)
        if ep > 2 * eq + 1e-3:
            worse.append((name, ep, eq))
    assert not worse, worse


def test_optimize_inference_matches_eager_patched():
    model = _model(seed=2)
    exact = copy.deepcopy(model).double().eval()
    plain = copy.deepcopy(model).eval()
    driving, target, _ = _inputs(seed=3)
    fast = ak.optimize(model, (driving, target), precision="bf16", train=False)
    assert fast.fallback is None
    with torch.no_grad():
        want = exact(driving.double(), target.double())
        e_plain = _err(_bf16(plain, driving, target), want)
        for _ in range(2):
            e = _err(fast(driving, target), want)
            assert e <= 2 * e_plain + 1e-4, (e, e_plain)


def test_optimize_training_steps_match_eager_steps():
    """Graphed steps follow the eager patched steps no further than the eager patched steps follow plain PyTorch's
    (other kernels, so other bf16 roundings: the floor a parameter's trajectory cannot be asked to beat)."""
    graphed_model, eager_model, plain_model = _model(seed=4), _model(seed=4), _model(seed=4)
    ak.patch(eager_model)
    driving, target, goal = _inputs(seed=5)
    fast = ak.optimize(graphed_model, (driving, target), precision="bf16", train=True)
    assert fast.fallback is None
    start = [p.detach().clone() for p in eager_model.parameters()]
    opts = [torch.optim.SGD(m.parameters(), lr=0.05) for m in (graphed_model, eager_model, plain_model)]
    for step in range(3):
        losses = []
        for run, opt in ((fast, opts[0]), (eager_model, opts[1]), (plain_model, opts[2])):
            opt.zero_grad(set_to_none=step != 1)                           # both ways of zeroing
            with precision_policy("bf16", "cuda"):
                out = run(driving, target)
            loss = F.mse_loss(out.float(), goal)
            loss.backward()
            opt.step()
            losses.append(loss.item())
        assert abs(losses[0] - losses[1]) <= 1e-2 * losses[1], (step, losses)
    for (name, p), q, r, s in zip(graphed_model.named_parameters(), eager_model.parameters(),
                                  plain_model.parameters(), start):
        if name.endswith(GAMMA):
            continue                                                       # its gradient is noise (GAMMA)
        moved, floor = (q - s).abs().max().item(), (r - q).abs().max().item()
        assert (p - q).abs().max().item() <= 2 * floor + 0.05 * moved + 1e-6, (name, floor, moved)
    with pytest.warns(UserWarning, match="differ from the example"):
        fast(driving[:1], target[:1])                                      # another shape: eager, saying why


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16, torch.float32])
@pytest.mark.parametrize("channels_last", [False, True])
def test_vertex_layer_norm_within_twice_torchs_error(dtype, channels_last):
    """The public extractor's widest norm (B·T = 6, C = 1,024, V = 6,890): output and gradients of x, weight and
    bias against float64, each within 2x the error of torch's layer norm on the same half inputs."""
    g = torch.Generator(device="cuda").manual_seed(3)
    Vn = 6890
    norm = torch.nn.LayerNorm(Vn).cuda()
    with torch.no_grad():
        norm.weight.copy_(1 + 0.3 * torch.randn(Vn, generator=g, device="cuda"))
        norm.bias.copy_(0.3 * torch.randn(Vn, generator=g, device="cuda"))
    holder = torch.nn.Sequential(copy.deepcopy(norm))
    ak.patch(holder)
    ours = holder[0]
    x = (2 + 3 * torch.randn(6, 1024, Vn, generator=g, device="cuda")).to(dtype)
    if channels_last:
        x = x.transpose(1, 2).contiguous().transpose(1, 2)
    grad = torch.randn(6, 1024, Vn, generator=g, device="cuda").to(dtype)
    exact = copy.deepcopy(norm).double()
    results = {}
    for name, mod, inp, gr in (("exact", exact, x.double(), grad.double()), ("torch", norm, x, grad),
                               ("ours", ours, x, grad)):
        inp = inp.detach().requires_grad_()
        y = mod(inp)
        results[name] = (y, *torch.autograd.grad(y, (inp, mod.weight, mod.bias), gr.to(y.dtype)))
    assert results["ours"][0].dtype == dtype
    for i, what in enumerate(("y", "dx", "dweight", "dbias")):
        ours_err, torch_err = (_err(results[k][i], results["exact"][i]) for k in ("ours", "torch"))
        assert ours_err <= 2 * torch_err + 1e-6, (what, ours_err, torch_err)
