"""The drop-in modules carry the public code's parameter names, and ``patch()`` swaps them into a model with the
public structure (aniformer/public_structure.py, written independently of the library) without changing its outputs,
its gradients or its Parameter objects."""

import copy

import pytest
import torch
from torch import nn

import aniformer_kernels as ak
from aniformer_kernels.config import ENV_VAR
from aniformer import public_structure as pub

REF = "reference"


def _randn(*shape, seed=0, dtype=torch.float32):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)


def _public_model(V=9, width=128, T=2, seed=0, dtype=torch.float32):
    torch.manual_seed(seed)
    return pub.randomize_(pub.Transformer3D(num_points=V, bottleneck_size=width, video_len=T), seed=seed).to(dtype)


def _inputs(N=2, T=2, V=9, dtype=torch.float32):
    return _randn(N, T, 3, V, seed=1, dtype=dtype), _randn(N, 3, V, seed=2, dtype=dtype)


# ---------------------------------------------------------------- modules: names and math

@pytest.mark.parametrize("ours,theirs,call", [
    (lambda: ak.VertexSelfAttention(16, backend=REF), lambda: pub.AttentionBlock(16), "x"),
    (lambda: ak.SPAdaIN(3, 16, backend=REF), lambda: pub.SPAdaIN(nn.InstanceNorm1d, 3, 16), "xc"),
    (lambda: ak.SPAdaINResBlock(3, 16, backend=REF), lambda: pub.SPAdaINResBlock(3, 16), "xc"),
])
def test_module_state_dict_equals_public(ours, theirs, call):
    mine, public = ours(), pub.randomize_(theirs().double())
    assert [(k, v.shape) for k, v in mine.state_dict().items()] == \
           [(k, v.shape) for k, v in public.state_dict().items()]
    mine.load_state_dict(public.state_dict())                   # strict: a public checkpoint loads unchanged
    mine.double()
    x, cond = _randn(2, 16, 11, seed=3, dtype=torch.float64), _randn(2, 3, 11, seed=4, dtype=torch.float64)
    args = (x,) if call == "x" else (x, cond)
    torch.testing.assert_close(mine(*args), public(*args), rtol=1e-12, atol=1e-12)


def test_fresh_attention_block_is_identity():
    block = ak.VertexSelfAttention(8, backend=REF)
    assert block.gamma.shape == (1,) and block.gamma.item() == 0.0
    x = _randn(2, 8, 5)
    torch.testing.assert_close(block(x), x, rtol=0, atol=0)


def _vertex_norm_pair(V, seed=5):
    """(nn.LayerNorm(V), the VertexLayerNorm that patch() makes of it): float64, random affine, same Parameters."""
    norm = nn.LayerNorm(V).double()
    with torch.no_grad():
        norm.weight.copy_(_randn(V, seed=seed, dtype=torch.float64))
        norm.bias.copy_(_randn(V, seed=seed + 1, dtype=torch.float64))
    holder = nn.Sequential(copy.deepcopy(norm))
    ak.patch(holder, backend=REF)
    assert type(holder[0]) is ak.VertexLayerNorm
    return norm, holder[0]


@pytest.mark.parametrize("V", [1, 7, 37])
@pytest.mark.parametrize("layout", ["channels_first", "channels_last", "strided"])
def test_vertex_layer_norm_equals_layer_norm_float64(V, layout):
    norm, ours = _vertex_norm_pair(V)
    base = _randn(3, 5, 2 * V, seed=7, dtype=torch.float64) * 3 + 1
    x = {"channels_first": base[:, :, :V].contiguous(),
         "channels_last": base[:, :, :V].transpose(1, 2).contiguous().transpose(1, 2),
         "strided": base[:, :, ::2]}[layout].requires_grad_()
    g = _randn(3, 5, V, seed=8, dtype=torch.float64)
    want = norm(x)
    got = ours(x)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    grads = torch.autograd.grad(got, (x, ours.weight, ours.bias), g)
    wanted = torch.autograd.grad(want, (x, norm.weight, norm.bias), g)
    for name, a, b in zip(("x", "weight", "bias"), grads, wanted):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10, msg=name)


def test_vertex_layer_norm_gradcheck():
    _, ours = _vertex_norm_pair(6)
    x = _randn(2, 3, 6, seed=9, dtype=torch.float64).requires_grad_()
    assert torch.autograd.gradcheck(lambda x, w, b: ak.VertexLayerNorm.forward(ours, x), (x, ours.weight, ours.bias))


def test_vertex_layer_norm_other_inputs_take_layer_norm():
    norm, ours = _vertex_norm_pair(7)
    for shape in [(4, 7), (2, 3, 5, 7)]:
        x = _randn(*shape, seed=10, dtype=torch.float64)
        torch.testing.assert_close(ours(x), norm(x), rtol=0, atol=0)
    with pytest.raises(RuntimeError, match="normalized_shape"):
        ours(_randn(2, 3, 8, dtype=torch.float64))              # torch's own error, as the original's


def test_vertex_layer_norm_keeps_a_half_input_dtype():
    """Under autocast torch's layer norm returns float32; the fused op keeps x's dtype (statistics in float32)."""
    norm, ours = _vertex_norm_pair(37)
    norm.float(), ours.float()
    x = _randn(2, 16, 37, seed=11).bfloat16()
    got = ours(x)
    assert got.dtype == torch.bfloat16
    torch.testing.assert_close(got.float(), norm(x.float()), rtol=2 ** -7, atol=2 ** -7 * 4)


def test_patch_swaps_only_plain_layer_norms_over_one_axis():
    class MyNorm(nn.LayerNorm):
        pass
    holder = nn.Sequential(nn.LayerNorm(9), nn.LayerNorm((4, 9)), nn.LayerNorm(9, elementwise_affine=False),
                           nn.LayerNorm(9, bias=False), MyNorm(9))
    ak.patch(holder)
    assert [type(m) for m in holder] == [ak.VertexLayerNorm, nn.LayerNorm, nn.LayerNorm, nn.LayerNorm, MyNorm]


# ---------------------------------------------------------------- patch()

N_PATCHED = 4 + 4 + 4 * 3       # attention blocks, residual blocks, and the three SPAdaINs of each residual block


def test_patch_keeps_outputs_count_and_parameters():
    model = _public_model()
    driving, target = _inputs()
    with torch.no_grad():
        before = model(driving, target)
    params_before = dict(model.named_parameters())
    keys_before = list(model.state_dict())

    assert ak.patch(model, backend=REF) == N_PATCHED
    assert ak.patch(model, backend=REF) == 0                     # a second patch finds nothing left to replace

    kinds = [type(m) for m in model.modules()]
    assert kinds.count(ak.VertexSelfAttention) == 4 and kinds.count(ak.SPAdaINResBlock) == 4
    assert kinds.count(ak.SPAdaIN) == 12 and pub.AttentionBlock not in kinds and pub.SPAdaIN not in kinds
    assert list(model.state_dict()) == keys_before
    after_params = dict(model.named_parameters())
    assert after_params.keys() == params_before.keys()
    assert all(after_params[n] is p for n, p in params_before.items())     # the very same Parameter objects

    with torch.no_grad():
        after = model(driving, target)
    assert after.shape == before.shape == (2, 2, 9, 3)
    assert (after - before).abs().max().item() <= 1e-5
    assert before.std() > 0.05                                   # a meaningful output, not a constant


def test_patch_full_width_float64():
    """The public widths (1024, 512, 512, 256) in float64: the patched model equals the original to rounding."""
    model = _public_model(V=6, width=1024, T=1, dtype=torch.float64)
    driving, target = _inputs(N=1, T=1, V=6, dtype=torch.float64)
    with torch.no_grad():
        before = model(driving, target)
        assert ak.patch(model, backend=REF) == N_PATCHED
        after = model(driving, target)
    torch.testing.assert_close(after, before, rtol=1e-10, atol=1e-10)


def test_patch_training_optimizer_built_before_patch():
    model = _public_model(seed=5)
    twin = copy.deepcopy(model)                                  # stays unpatched
    opt = torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9)
    opt_twin = torch.optim.SGD(twin.parameters(), lr=0.1, momentum=0.9)
    assert ak.patch(model, backend=REF) == N_PATCHED
    model.train()
    assert all(m.training for m in model.modules())
    driving, target = _inputs()
    goal = _randn(2, 2, 9, 3, seed=6)
    for _ in range(2):
        for m, o in ((model, opt), (twin, opt_twin)):
            o.zero_grad()
            loss = ((m(driving, target) - goal) ** 2).mean()
            loss.backward()
            o.step()
        for (name, p), q in zip(model.named_parameters(), twin.parameters()):
            if name.startswith("decoder.norm"):
                continue                                         # unused by the public forward: no gradient
            if name.endswith("key_conv.bias"):
                # folded away by VertexSelfAttention (softmax ignores q_i . b): gradient exactly 0, the public one ~0
                assert not p.grad.any() and q.grad.abs().max() <= 1e-6, name
                torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6, msg=name)
                continue
            assert p.grad is not None, name
            torch.testing.assert_close(p.grad, q.grad, rtol=1e-4, atol=1e-6, msg=name)
            torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6, msg=name)
    # key_conv.bias adds q_i . b to every logit of row i: softmax ignores it, so its gradient is exactly zero; the
    # bias of a conv that a norm over V follows (SPAdaIN's instance norm, LayerNorm(V)) has a zero gradient too,
    # which rounding makes ~1e-9 or exactly 0 depending on the kernels: "used" is what the unpatched twin's
    # gradient says moves.
    twin_grads = dict(twin.named_parameters())
    used = [(n, p) for n, p in model.named_parameters()
            if not n.startswith("decoder.norm") and not n.endswith("key_conv.bias")
            and twin_grads[n].grad.abs().max() > 1e-6]
    initial = dict(_public_model(seed=5).named_parameters())
    moved = [n for n, p in used if not torch.equal(p.detach(), initial[n])]
    assert len(moved) == len(used), sorted(set(n for n, _ in used) - set(moved))  # every used parameter stepped
    assert any("att_block" in n for n in moved) and any("conv_weight" in n for n in moved)


def test_patched_model_runs_through_the_dispatcher(monkeypatch):
    model = _public_model(width=64)
    assert ak.patch(model) == N_PATCHED                          # backend=None: the environment decides per call
    driving, target = _inputs()
    monkeypatch.setenv(ENV_VAR, "reference")
    model(driving, target)
    monkeypatch.setenv(ENV_VAR, "no-such-backend")
    with pytest.raises(ValueError, match=ENV_VAR):
        model(driving, target)
    monkeypatch.setenv(ENV_VAR, " ")                          # blank, as `VAR= cmd` leaves it: auto
    assert ak._dispatch.requested_backend() == "auto"
    model(driving, target)


def test_patch_recognises_structure_not_names():
    class NotOneByOne(pub.AttentionBlock):
        def __init__(self):
            super().__init__(4)
            self.key_conv = nn.Conv1d(4, 4, kernel_size=3, padding=1)   # a 3-tap conv is not vertex attention

    class AffineNorm(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv_weight, self.conv_bias = nn.Conv1d(3, 4, 1), nn.Conv1d(3, 4, 1)
            self.norm = nn.InstanceNorm1d(4, affine=True)            # extra parameters SPAdaIN does not have

    class Holder(nn.Module):
        def __init__(self):
            super().__init__()
            self.a, self.b = NotOneByOne(), AffineNorm()
            self.c = nn.Sequential(pub.SPAdaIN(nn.InstanceNorm1d, 3, 4))   # nested and unrelated names: found

    holder = Holder()
    with pytest.warns(UserWarning) as record:
        assert ak.patch(holder, backend=REF) == 1
    assert sorted(str(w.message).split()[2] for w in record) == ["a", "b"]   # each left block named
    assert isinstance(holder.a, NotOneByOne) and isinstance(holder.b, AffineNorm)
    assert isinstance(holder.c[0], ak.SPAdaIN)


def test_patch_leaves_blocks_whose_activation_or_softmax_differ():
    """Same children names, other math: replacing them would change the outputs silently."""
    leaky = pub.SPAdaINResBlock(3, 4)
    leaky.relu = nn.LeakyReLU(0.2)                               # the public block's activation is a plain ReLU
    column = pub.AttentionBlock(4)
    column.softmax = nn.Softmax(dim=1)                           # normalised over the queries, not the keys
    holder = nn.Sequential(leaky, column, pub.SPAdaIN(nn.InstanceNorm1d, 3, 4))
    with pytest.warns(UserWarning) as record:
        assert ak.patch(holder, backend=REF) == 1                # the plain SPAdaIN beside them only
    messages = [str(w.message) for w in record]
    assert len(messages) == 2 and "left 0 (SPAdaINResBlock" in messages[0] and "left 1 (AttentionBlock" in messages[1]
    assert holder[0] is leaky and holder[0].relu is leaky.relu and holder[1] is column
    assert type(leaky.spadain1) is pub.SPAdaIN                   # nothing inside a block left as is is touched
    assert isinstance(holder[2], ak.SPAdaIN)


# ---------------------------------------------------------------- patch() checks maths before it swaps

class _SAGAN(nn.Module):
    """SAGAN's attention: queries and keys projected to C/8."""

    def __init__(self, c):
        super().__init__()
        self.query_conv, self.key_conv = nn.Conv1d(c, c // 8, 1), nn.Conv1d(c, c // 8, 1)
        self.value_conv = nn.Conv1d(c, c, 1)
        self.gamma = nn.Parameter(torch.zeros(1))

    def forward(self, x):
        energy = torch.bmm(self.query_conv(x).transpose(1, 2), self.key_conv(x))
        return x + self.gamma * torch.bmm(self.value_conv(x), energy.softmax(-1).transpose(1, 2))


class _ScaledAttention(pub.AttentionBlock):
    def forward(self, x):
        energy = torch.bmm(self.query_conv(x).transpose(1, 2), self.key_conv(x)) / x.shape[1] ** 0.5
        return x + self.gamma * torch.bmm(self.value_conv(x), energy.softmax(-1).transpose(1, 2))


class _OnePlusGamma(pub.SPAdaIN):
    def forward(self, x, addition):
        return (1 + self.conv_weight(addition)) * self.norm(x) + self.conv_bias(addition)


class _LeakyInForward(pub.SPAdaINResBlock):
    def forward(self, x, addition):
        act = lambda t: torch.nn.functional.leaky_relu(t, 0.2)     # noqa: E731
        out = self.conv2(act(self.spadain2(self.conv1(act(self.spadain1(x, addition))), addition)))
        return out + self.conv_res(act(self.spadain_res(x, addition)))


@pytest.mark.parametrize("make,why", [
    (lambda: _SAGAN(16), "query/key widths 2/2"),
    (lambda: _ScaledAttention(16), "other maths"),
    (lambda: _OnePlusGamma(nn.InstanceNorm1d, 3, 16), "other maths"),
    (lambda: _LeakyInForward(3, 16), "other maths"),
])
def test_patch_leaves_other_maths_with_a_warning(make, why):
    block = make()
    holder = nn.Sequential(nn.Identity(), block)
    x, cond = _randn(2, 16, 7, seed=3), _randn(2, 3, 7, seed=4)
    args = (x,) if hasattr(block, "query_conv") else (x, cond)
    with torch.no_grad():
        block.gamma.fill_(0.7) if hasattr(block, "gamma") else None
        before = block(*args)
    with pytest.warns(UserWarning, match=rf"left 1 \({type(block).__name__}.*{why}"):
        assert ak.patch(holder, backend=REF) == 0
    assert holder[1] is block and all(type(m).__module__ != "aniformer_kernels.modules" for m in holder.modules())
    with torch.no_grad():
        torch.testing.assert_close(holder[1](*args), before, rtol=0, atol=0)   # untouched, and still runs


def test_patch_full_public_model_without_warnings(recwarn):
    model = _public_model(width=64)
    driving, target = _inputs()
    with torch.no_grad():
        before = model(driving, target)
    assert ak.patch(model, backend=REF) == N_PATCHED
    assert not [w for w in recwarn if "aniformer_kernels.patch" in str(w.message)]
    with torch.no_grad():
        assert (model(driving, target) - before).abs().max().item() <= 1e-5
