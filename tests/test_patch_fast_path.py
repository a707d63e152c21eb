"""``patch()`` puts a public-structure model on the fast path end to end: its 1x1 convs become ``Conv1x1`` and its
``LayerNorm(V)``s ``VertexLayerNorm``, holding the same Parameters, and activations stay channels-last between the
modules it placed (planned on the first forward, forced on the CPU here with ``channels_last=True``) while the
model's own code and its output see channels-first tensors. Same outputs, gradients and optimizer steps as the
original in float32."""

import copy

import pytest
import torch
import torch.nn.functional as F
from torch import nn

import aniformer_kernels as ak
from aniformer_kernels.layout import is_channels_last, to_channels_last
from aniformer import public_structure as pub

REF = "reference"
TOL = dict(rtol=1e-5, atol=1e-5)


def _randn(*shape, seed=0, dtype=torch.float32):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)


def _model(seed=0, width=64, V=9, T=2):
    torch.manual_seed(seed)
    return pub.randomize_(pub.Transformer3D(num_points=V, bottleneck_size=width, video_len=T), seed=seed)


def _inputs(N=2, T=2, V=9):
    return _randn(N, T, 3, V, seed=1), _randn(N, 3, V, seed=2)


def _layouts(model, run):
    """{module path: whether its output was channels-last} over one call of ``run``."""
    seen, handles = {}, []

    def hook(name, out):
        if isinstance(out, torch.Tensor) and out.dim() == 3:
            seen.setdefault(name, is_channels_last(out))

    for name, m in model.named_modules():
        if name:
            handles.append(m.register_forward_hook(lambda mod, a, out, name=name: hook(name, out)))
    try:
        run()
    finally:
        for h in handles:
            h.remove()
    return seen


def test_patched_public_model_is_channels_last_between_its_modules():
    model = _model()
    twin = copy.deepcopy(model)
    params = dict(model.named_parameters())
    keys = list(model.state_dict())
    assert ak.patch(model, backend=REF, channels_last=True) == 20
    assert list(model.state_dict()) == keys
    assert all(p is params[n] for n, p in model.named_parameters())
    convs = [n for n, m in model.named_modules() if isinstance(m, nn.Conv1d)]
    weights_only = ("query_conv", "key_conv", "value_conv", "conv_weight", "conv_bias")   # read as weights by the ops
    called = [n for n in convs if not n.endswith(weights_only)]
    assert len(called) == 3 + 5 + 4 * 3 and all(type(model.get_submodule(n)) is ak.Conv1x1 for n in called)
    driving, target = _inputs()
    with torch.no_grad():
        want = twin(driving, target)
        first = _layouts(model, lambda: model(driving, target))          # the planning forward: the original's
        assert not any(first.values())
        seen = _layouts(model, lambda: model(driving, target))
        got = model(driving, target)
    torch.testing.assert_close(got, want, **TOL)
    for i in range(1, 5):
        assert seen[f"decoder.conv{i}"] and seen[f"decoder.att_block{i}"], i
    for i in range(1, 4):
        assert seen[f"decoder.spadain_block{i}"], i
    assert seen["decoder.spadain_block4"]                               # read by conv5 only
    norms = [n for n, m in model.named_modules() if isinstance(m, nn.LayerNorm)]
    assert len(norms) == 6 and all(type(model.get_submodule(n)) is ak.VertexLayerNorm for n in norms)
    for i in range(1, 4):
        assert seen[f"encoder.conv{i}"], i                              # read by its VertexLayerNorm only
        assert not seen[f"encoder.norm{i}"], i                          # read by the model's own ReLU
    assert not seen["decoder.conv5"]                                    # read by the model's own code
    assert got.is_contiguous() == want.is_contiguous()


def test_gradients_and_optimizer_steps_equal_the_original():
    model = _model(seed=3)
    twin = copy.deepcopy(model)
    # SGD: Adam would turn the ~0 gradients of biases that a norm over V removes into full steps of noise
    opt, opt_twin = (torch.optim.SGD(m.parameters(), lr=0.02, momentum=0.9) for m in (model, twin))
    ak.patch(model, backend=REF, channels_last=True)
    driving, target = _inputs()
    goal = _randn(2, 2, 9, 3, seed=6)
    for _ in range(3):
        for m, o in ((model, opt), (twin, opt_twin)):
            o.zero_grad()
            F.mse_loss(m(driving, target), goal).backward()
            o.step()
        for (name, p), q in zip(model.named_parameters(), twin.parameters()):
            if p.grad is not None and not name.endswith("key_conv.bias"):   # folded: exactly 0, the original's ~0
                torch.testing.assert_close(p.grad, q.grad, **TOL, msg=name)
            torch.testing.assert_close(p, q, **TOL, msg=name)


def test_state_dict_round_trip_and_patching_twice():
    model, fresh = _model(seed=4), _model(seed=9)
    driving, target = _inputs()
    with torch.no_grad():
        want = model(driving, target)
    ak.patch(model, backend=REF, channels_last=True)
    fresh.load_state_dict(model.state_dict())                          # patched -> original, strict
    patched_fresh = _model(seed=11)
    ak.patch(patched_fresh, backend=REF, channels_last=True)
    patched_fresh.load_state_dict(_model(seed=4).state_dict())         # original -> patched, strict
    assert ak.patch(model, backend=REF, channels_last=True) == 0        # twice: nothing more to replace
    with torch.no_grad():
        for m in (fresh, patched_fresh, model):
            for _ in range(2):                                           # the planning forward and a planned one
                torch.testing.assert_close(m(driving, target), want, **TOL)


class _Mixed(nn.Module):
    """Parts patch() cannot take (a SAGAN block, a dilated conv, a GroupNorm) and model code that reads a conv's
    result itself (``.view`` needs it channels-first) beside an attention block that reads it too."""

    def __init__(self, c=16):
        super().__init__()
        from test_modules_patch import _SAGAN
        self.inp = nn.Conv1d(3, c, 1)
        self.att = pub.AttentionBlock(c)
        self.sagan = _SAGAN(c)
        self.wide = nn.Conv1d(c, c, 3, padding=2, dilation=2)
        self.gn = nn.GroupNorm(4, c)
        self.res = pub.SPAdaINResBlock(3, c)
        self.out = nn.Conv1d(c, 3, 1)
        with torch.no_grad():
            self.att.gamma.fill_(0.8)
            self.sagan.gamma.fill_(0.6)

    def forward(self, x, cond):
        h = self.inp(x)
        flat = h.view(h.shape[0], -1)                                     # needs a contiguous h
        a = self.att(h) + flat.mean(1)[:, None, None]
        a = self.res(self.gn(self.wide(self.sagan(a))), cond)
        return self.out(self.res(a, cond))


def test_model_with_parts_we_cannot_patch_keeps_working():
    torch.manual_seed(0)
    model = _Mixed()
    twin = copy.deepcopy(model)
    x, cond = _randn(2, 3, 10, seed=5), _randn(2, 3, 10, seed=6)
    with pytest.warns(UserWarning, match="left sagan"):
        assert ak.patch(model, backend=REF, channels_last=True) == 1 + 4
    assert model.sagan is not None and type(model.wide) is nn.Conv1d and type(model.sagan.query_conv) is nn.Conv1d
    for _ in range(3):
        seen = _layouts(model, lambda: model(x, cond).sum().backward())
        torch.testing.assert_close(model(x, cond), twin(x, cond), **TOL)
    assert not seen["inp"]                                               # the model's code reads it: channels-first
    assert seen["res"]                                                   # read by res (the second call) and out
    twin(x, cond).sum().backward()


def test_default_plan_is_channels_first_on_the_cpu(capsys):
    model = _model()
    ak.patch(model, backend=REF, verbose=True)
    driving, target = _inputs()
    with torch.no_grad():
        model(driving, target)
        assert not any(_layouts(model, lambda: model(driving, target)).values())
    out = capsys.readouterr().out
    assert "replaced 20 blocks" in out and "decoder.conv1" in out and "layout plan for cpu: channels-last out of 0" in out


@pytest.mark.parametrize("cl_in", [False, True])
@pytest.mark.parametrize("layout", [None, "channels_last", "channels_first"])
def test_layout_helpers_preserve_values_float64(cl_in, layout):
    from aniformer_kernels.functional import _pointwise_conv
    x = _randn(3, 6, 11, seed=7, dtype=torch.float64)
    w, b, r = (_randn(*s, seed=8 + i, dtype=torch.float64) for i, s in enumerate([(5, 6), (5,), (3, 5, 11)]))
    xin = to_channels_last(x) if cl_in else x
    assert is_channels_last(xin) == cl_in and torch.equal(xin, x)
    assert torch.equal(to_channels_last(to_channels_last(x)), x)
    want = F.conv1d(x, w[..., None], b) + r
    for res in (r, to_channels_last(r)):
        got = _pointwise_conv(xin, w, b, res, layout)
        torch.testing.assert_close(got, want, rtol=1e-14, atol=1e-14)
        if layout is not None:
            assert is_channels_last(got) == (layout == "channels_last")
    conv = ak.Conv1x1(6, 5).double()
    conv.out_layout = layout
    torch.testing.assert_close(conv(xin), F.conv1d(x, conv.weight, conv.bias), rtol=1e-14, atol=1e-14)
