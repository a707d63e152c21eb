"""The AniFormer model: Table 4 shapes, the max-pool variant, dependence on the driving motion, vertex-order
symmetry, torch.compile, encoder checkpointing, and the converter from the public code's checkpoints."""

import pytest
import torch

import aniformer_kernels as ak
from aniformer_kernels.layout import is_channels_last, to_channels_last
from aniformer import public_structure as pub
from aniformer import AniFormer, convert_public_state_dict, from_public_checkpoint

REF = "reference"
PAPER = (1024, 512, 512, 256)


def _randn(*shape, seed=0, dtype=torch.float32):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)


def _small(seed=0, gammas=0.3, **kw):
    """A reduced-width model (the CPU demo's kind) with nonzero attention gammas and temporal embeddings."""
    torch.manual_seed(seed)
    kw = {"feat_channels": 32, "encoder_channels": (32, 16, 16, 8), "max_frames": 4, "backend": REF, **kw}
    model = AniFormer(**kw)
    with torch.no_grad():
        for block in model.encoders:
            block.attention.gamma.fill_(gammas)
        model.temporal_embed.normal_(0, 0.5 if gammas else 0.0)
    return model


def _mesh_pair(N=2, T=3, Vd=10, Vt=None, seed=1, dtype=torch.float32):
    return _randn(N, T, 3, Vd, seed=seed, dtype=dtype), _randn(N, 3, Vt or Vd, seed=seed + 1, dtype=dtype)


# ---------------------------------------------------------------- shapes (supplement Table 4)

def _recorded_shapes(model, driving, target):
    shapes = {}
    hooks = [model.extractor.register_forward_hook(lambda m, i, o: shapes.__setitem__("extractor", tuple(o.shape)))]
    for n, block in enumerate(model.encoders):
        hooks.append(block.register_forward_hook(
            lambda m, i, o, n=n: shapes.__setitem__(f"encoder{n + 1}", tuple(o.shape))))
    with torch.no_grad():
        out = model(driving, target)
    for h in hooks:
        h.remove()
    return out, shapes


@pytest.mark.parametrize("V", [7, 37])
def test_table4_shapes(V):
    model = AniFormer(max_frames=3, backend=REF)
    assert [b.conv.weight.shape[:2] for b in model.encoders] == [(1024, 1024), (512, 1024), (512, 512), (256, 512)]
    assert [b.attention.channels for b in model.encoders] == list(PAPER)
    assert model.head.weight.shape[:2] == (3, 256) and model.temporal_embed.shape == (1, 3, 1024, 1)
    driving, target = _mesh_pair(N=2, T=3, Vd=V)
    out, shapes = _recorded_shapes(model, driving, target)
    B = 2 * 3
    assert shapes == {"extractor": (B, 1024, V), "encoder1": (B, 1024, V), "encoder2": (B, 512, V),
                      "encoder3": (B, 512, V), "encoder4": (B, 256, V)}
    assert out.shape == (2, 3, 3, V) and out.dtype == torch.float32
    assert torch.isfinite(out).all() and out.abs().max() <= 2


def test_smpl_size_forward():
    """One forward at V = 6,890 (SMPL) with the paper's widths: the reference attention runs in query chunks."""
    model = AniFormer(max_frames=1, backend=REF).eval()
    with torch.no_grad():
        for block in model.encoders:
            block.attention.gamma.fill_(0.1)                     # the attention reaches the output
    driving, target = _mesh_pair(N=1, T=1, Vd=6890, seed=3)
    out, shapes = _recorded_shapes(model, driving, target)
    assert out.shape == (1, 1, 3, 6890) and torch.isfinite(out).all()
    assert shapes["encoder1"] == (1, 1024, 6890) and shapes["encoder4"] == (1, 256, 6890)
    assert out.std() > 1e-3


# ---------------------------------------------------------------- the max-pool variant and the motion

def test_maxpool_different_vertex_counts():
    model = _small(pool="max")
    driving, target = _mesh_pair(N=2, T=3, Vd=9, Vt=13)
    out = model(driving, target)
    assert out.shape == (2, 3, 3, 13) and torch.isfinite(out).all()
    out.square().mean().backward()
    assert all(p.grad is not None for n, p in model.named_parameters() if not n.endswith("key_conv.bias"))
    with pytest.raises(ValueError, match=r"driving has Vd=9 vertices but target has Vt=13"):
        _small()(driving, target)


@pytest.mark.parametrize("pool", [None, "max"])
@pytest.mark.parametrize("gammas", [0.0, 0.3])
def test_output_depends_on_driving_motion(pool, gammas):
    """At initialisation (gammas 0, embeddings 0) too: nothing that carries the motion may be erased by a norm."""
    model = _small(pool=pool, gammas=gammas)
    Vt = 12 if pool else 10
    driving, target = _mesh_pair(N=1, T=3, Vd=10, Vt=Vt)
    other = driving.clone()
    other[:, 1] = _randn(1, 3, 10, seed=7)                       # a different pose in frame 1 only
    with torch.no_grad():
        a, b = model(driving, target), model(other, target)
    assert (a[:, 1] - b[:, 1]).abs().max() > 1e-3
    torch.testing.assert_close(a[:, [0, 2]], b[:, [0, 2]])       # frames are independent of each other
    assert (a[:, 0] - a[:, 2]).abs().max() > 1e-3                # two poses, two outputs


@pytest.mark.parametrize("pool", [None, "max"])
def test_temporal_embedding_reaches_output(pool):
    driving, target = _mesh_pair(N=2, T=3, Vd=10, Vt=11 if pool else 10)
    driving = driving[:, :1].expand(2, 3, 3, 10).contiguous()     # the same pose in every frame
    model = _small(pool=pool, gammas=0.0)                        # embeddings zero: nothing tells the frames apart
    with torch.no_grad():
        out = model(driving, target)
        torch.testing.assert_close(out[:, 1], out[:, 0], rtol=1e-6, atol=1e-6)
        model.temporal_embed.normal_(0, 0.5)                     # gammas still zero: the embedding must get through
        out = model(driving, target)
    assert (out[:, 1] - out[:, 0]).abs().max() > 1e-3


def _extractor_formula(ex, frames, embed):
    """relu(InstanceNorm1d(conv3(h)) + E[b % T]) written out with torch's own ops (the module as it was before
    the tail became a SPAdaIN with a one-hot frame condition)."""
    F = torch.nn.functional
    h = F.relu(ex.norm2(ex.conv2(F.relu(ex.norm1(ex.conv1(frames))))))
    return F.relu(F.instance_norm(ex.conv3(h), eps=ex.norm3.eps) + embed.repeat(frames.shape[0] // embed.shape[0],
                                                                                  1)[:, :, None])


@pytest.mark.parametrize("T", [1, 3, 10, 20])   # 10: past the CUDA kernels' condition channels; 20: the Triton ones
@pytest.mark.parametrize("channels_last", [False, True], ids=["cfirst", "clast"])
@pytest.mark.parametrize("backend", [REF, "triton"])
def test_extractor_frame_embed_matches_formula(backend, channels_last, T, monkeypatch):
    """The extractor's tail (the frame's embedding added after the last instance norm, then the ReLU) through the
    SPAdaIN op against the same math in torch's ops: float64 for the reference op; float32 for the Triton kernels
    (the interpreter on CPU), within 2x plain float32's error against float64, and the embedding's gradient too.
    The tail is one SPAdaIN call wherever the backend takes T condition channels (the reference: any T), else
    torch's ops."""
    import aniformer.model as model_module
    calls = []
    monkeypatch.setattr(model_module, "spadain", lambda *a, **k: calls.append(1) or ak.spadain(*a, **k))
    model = _small(backend=backend, max_frames=4)
    ex, dtype = model.extractor, (torch.float64 if backend == REF else torch.float32)
    frames = _randn(2 * T, 3, 37, seed=3)
    embed = _randn(T, 32, seed=4)
    want = _extractor_formula(ex.double(), frames.double(), embed.double())
    e = embed.double().requires_grad_()
    _extractor_formula(ex, frames.double(), e).square().sum().backward()
    g64 = e.grad
    ex.to(dtype)
    e = embed.to(dtype).clone().requires_grad_()
    got = ex(frames.to(dtype), e, channels_last=channels_last)
    got.square().sum().backward()
    from aniformer_kernels.triton.spadain import MAX_COND_CHANNELS
    assert len(calls) == (backend == REF or T <= MAX_COND_CHANNELS)
    if dtype == torch.float64:
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(e.grad, g64, rtol=1e-10, atol=1e-10)
        return
    e32 = embed.clone().requires_grad_()  # embed itself never requires grad
    plain = _extractor_formula(ex, frames, e32)
    plain.square().sum().backward()
    assert (got.double() - want).abs().max() <= 2 * (plain.double() - want).abs().max() + 1e-6
    assert (e.grad.double() - g64).abs().max() <= 2 * (e32.grad.double() - g64).abs().max() + 1e-5


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=str)
def test_gpu_extractor_frame_embed_channels_last(dtype):
    """On CUDA at the paper's width and V = 6,890, B = 6 (T = 3): the channels-last tail writes channels-last
    features, within 2x plain PyTorch's error (same dtype, autocast for the half types) against float64, and so
    does the embeddings' gradient (norm-wise)."""
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    model = _small(feat_channels=1024, encoder_channels=PAPER, backend=None).cuda()
    ex = model.extractor
    frames, embed = _randn(6, 3, 6890, seed=3).cuda(), _randn(3, 1024, seed=4).cuda()
    e64 = embed.double().requires_grad_()
    ex64 = AniFormer(feat_channels=1024, encoder_channels=PAPER, backend=REF).extractor.cuda().double()
    ex64.load_state_dict(ex.state_dict())
    want = _extractor_formula(ex64, frames.double(), e64)
    want.square().sum().backward()
    want, g64 = want.detach(), e64.grad
    half = dtype != torch.float32
    errs = []
    for run in (lambda e: ex(frames, e, channels_last=True), lambda e: _extractor_formula(ex, frames, e)):
        e = embed.clone().requires_grad_()
        with torch.autocast("cuda", dtype=dtype, enabled=half):
            out = run(e)
        out.float().square().sum().backward()
        errs.append(((out.double() - want).abs().max().item(), ((e.grad.double() - g64).norm() / g64.norm()).item(),
                     out))
    (err, gerr, out), (perr, pgerr, _) = errs
    if half:
        assert is_channels_last(out)
    assert err <= 2 * perr + 1e-6, (err, perr)
    assert gerr <= 2 * pgerr + 1e-6, (gerr, pgerr)


@pytest.mark.slow
def test_extractor_frame_embed_gradcheck():
    """gradcheck (float64) of the extractor's output in its input frames and the frame embeddings."""
    model = _small(max_frames=4).double()
    frames = _randn(4, 3, 7, seed=5, dtype=torch.float64).requires_grad_()
    embed = _randn(2, 32, seed=6, dtype=torch.float64).requires_grad_()
    assert torch.autograd.gradcheck(lambda f, e: model.extractor(f, e), (frames, embed))


@pytest.mark.parametrize("kw,pattern", [
    (dict(embed=(2, 32), B=3), "T dividing"),
    (dict(embed=(3, 16), B=3), "C the channels"),
])
def test_extractor_bad_frame_embed(kw, pattern):
    model = _small()
    with pytest.raises(ValueError, match=pattern):
        model.extractor(_randn(kw["B"], 3, 7), _randn(*kw["embed"]))


# ---------------------------------------------------------------- vertex-order symmetry

def test_vertex_order_equivariance():
    model = _small().double()
    driving, target = _mesh_pair(N=2, T=3, Vd=10, dtype=torch.float64)
    perm = torch.randperm(10, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        out = model(driving, target)
        out_p = model(driving[..., perm], target[..., perm])     # both meshes share one vertex order
    torch.testing.assert_close(out_p, out[..., perm], rtol=1e-10, atol=1e-10)


def test_maxpool_vertex_order():
    model = _small(pool="max").double()
    driving, target = _mesh_pair(N=2, T=3, Vd=9, Vt=13, dtype=torch.float64)
    gen = torch.Generator().manual_seed(5)
    pd, pt = torch.randperm(9, generator=gen), torch.randperm(13, generator=gen)
    with torch.no_grad():
        out = model(driving, target)
        torch.testing.assert_close(model(driving, target[..., pt]), out[..., pt], rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(model(driving[..., pd], target), out, rtol=1e-10, atol=1e-10)


# ---------------------------------------------------------------- torch.compile and checkpointing

@pytest.mark.parametrize("norm", ["instance", "layer"])
def test_torch_compile_fullgraph(norm):
    """Inductor on CPU, one graph for the whole model (the ops' fake impls; their autograd under AOTAutograd is
    covered by the opchecks in test_reference_ops.py), with either extractor norm."""
    options = dict(extractor_norm="layer", n_vertices=9) if norm == "layer" else {}
    model = _small(encoder_channels=(32, 16, 16, 16), **options)
    driving, target = _mesh_pair(N=2, T=2, Vd=9)
    compiled = torch.compile(model, fullgraph=True)
    with torch.no_grad():
        torch.testing.assert_close(compiled(driving, target), model(driving, target), rtol=1e-5, atol=1e-5)


def test_attention_block_training_step_compiles_fullgraph():
    """The block's backward (the projection's split backward, pointwise_conv_split, and the attention op's) under
    torch.compile with fullgraph: gradients equal eager ones in float64."""
    torch.manual_seed(0)
    block = ak.VertexSelfAttention(16, backend="reference").double()
    with torch.no_grad():
        block.gamma.fill_(0.5)
    x = torch.randn(2, 16, 9, dtype=torch.float64, requires_grad=True)
    leaves = [x] + list(block.parameters())

    def loss(x):
        return block(x).square().sum()
    want = torch.autograd.grad(loss(x), leaves)
    got = torch.autograd.grad(torch.compile(loss, fullgraph=True)(x), leaves)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_checkpoint_encoders_same_outputs_and_grads():
    plain = _small(pool="max")
    ckpt = _small(pool="max", checkpoint_encoders=True)
    ckpt.load_state_dict(plain.state_dict())
    driving, target = _mesh_pair(N=2, T=2, Vd=9, Vt=11)
    results = []
    for model in (plain, ckpt):
        d, t = driving.clone().requires_grad_(), target.clone().requires_grad_()
        out = model(d, t)
        out.square().sum().backward()
        results.append((out.detach(), d.grad, t.grad, [p.grad for p in model.parameters()]))
    (o1, d1, t1, g1), (o2, d2, t2, g2) = results
    torch.testing.assert_close(o2, o1, rtol=0, atol=0)
    torch.testing.assert_close(d2, d1, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(t2, t1, rtol=1e-6, atol=1e-7)
    for a, b in zip(g2, g1):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("backend", [REF, "triton"])
def test_encoder_on_channels_last_activations(backend):
    """An encoder (conv, attention, SPAdaIN block) on channels-last activations, as the model runs them on CUDA:
    the same outputs and gradients as on channels-first ones, and the layout is kept to the end. CPU: the reference
    ops, and the Triton kernels under the interpreter (float32; the conv GEMM rule is CUDA's, so the 1x1 convs are
    conv1d here and the output layout comes from them)."""
    torch.manual_seed(0)
    block = AniFormer(feat_channels=32, encoder_channels=(32, 32, 32, 32), backend=backend).encoders[1]
    with torch.no_grad():
        block.attention.gamma.fill_(0.5)
    x, cond = _randn(3, 32, 37, seed=1), _randn(3, 3, 37, seed=2)
    results = []
    for inp in (x, to_channels_last(x)):
        inp = inp.detach().requires_grad_()
        block.zero_grad()
        out = block(inp, cond)
        out.square().sum().backward()
        results.append((out.detach(), inp.grad, [p.grad.clone() for p in block.parameters()]))
    (o1, d1, g1), (o2, d2, g2) = results
    torch.testing.assert_close(o2, o1, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(d2, d1, rtol=1e-4, atol=1e-5)
    for a, b in zip(g2, g1):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


def test_encoder_compiles_on_channels_last_activations(monkeypatch):
    """torch.compile (fullgraph) of an encoder on channels-last activations with the 1x1 convs on their GEMM path
    (CUDA's rule, forced here): the ops' fake impls promise the layouts the kernels return (a wrong promise fails
    Inductor's stride asserts), the result equals eager and stays channels-last."""
    from aniformer_kernels import functional
    monkeypatch.setattr(functional, "_pointwise_as_gemm", lambda x, w: True)
    torch.manual_seed(0)
    block = AniFormer(feat_channels=32, encoder_channels=(32, 32, 32, 32), backend=REF).encoders[1]
    with torch.no_grad():
        block.attention.gamma.fill_(0.5)
    x, cond = to_channels_last(_randn(3, 32, 37, seed=1)), _randn(3, 3, 37, seed=2)
    with torch.no_grad():
        want = block(x, cond)
        torch._dynamo.reset()
        got = torch.compile(block, fullgraph=True)(x, cond)
    assert is_channels_last(want)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
def test_gpu_channels_last_model_matches_channels_first(dtype):
    """Channels-last activations against channels-first ones (the same weights, V = 6,890, the paper's widths):
    each within the 2x rule of the other's error against float64, forward and input gradient. The gradient errors
    are norm-wise (||g - g64|| / ||g64||): in bf16 a few of the 124,020 gradient entries sit where a ReLU or a
    rounding flips between two evaluation orders (measured on the H100: 23 entries off by up to 4.6x between the
    layouts), which no element-wise bound on the difference of two low-precision results can tell from a bug."""
    torch.manual_seed(0)
    cl = _small(feat_channels=1024, encoder_channels=PAPER, backend=None, channels_last=True).cuda()
    cf = _small(feat_channels=1024, encoder_channels=PAPER, backend=None, channels_last=False).cuda()
    cf.load_state_dict(cl.state_dict())
    ref = _small(feat_channels=1024, encoder_channels=PAPER, backend=REF).cuda().double()
    ref.load_state_dict(cl.state_dict())
    driving, target = (t.cuda() for t in _mesh_pair(N=2, T=3, Vd=6890))
    d64 = driving.double().requires_grad_()
    want = ref(d64, target.double())
    want.square().sum().backward()
    want, g64 = want.detach(), d64.grad
    errs = []
    for m in (cl, cf):
        d = driving.clone().requires_grad_()
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=dtype == torch.bfloat16):
            out = m(d, target)
        out.float().square().sum().backward()
        errs.append(((out.double() - want).abs().max().item(),
                     ((d.grad.double() - g64).norm() / g64.norm()).item()))
    (e_cl, ge_cl), (e_cf, ge_cf) = errs
    assert e_cl <= 2 * e_cf + 1e-6 and e_cf <= 2 * e_cl + 1e-6, (e_cl, e_cf)
    assert ge_cl <= 2 * ge_cf + 1e-6 and ge_cf <= 2 * ge_cl + 1e-6, (ge_cl, ge_cf)


# ---------------------------------------------------------------- options and errors

def test_backend_is_passed_through():
    model = _small()
    assert model.extractor.backend == REF
    for block in model.encoders:
        assert block.attention.backend == REF
        assert all(s.backend == REF for s in (block.spadain_block.spadain1, block.spadain_block.spadain2,
                                              block.spadain_block.spadain_res))
    if "cuda" in ak.available_backends():
        pytest.skip("the cuda backend is available here")
    with pytest.raises(ak.BackendUnavailableError, match="cuda"):
        _small(backend="cuda")(*_mesh_pair())


@pytest.mark.parametrize("make,exc,pattern", [
    (lambda: (_randn(2, 3, 10), _randn(2, 3, 10)), ValueError, r"^driving must have shape \(N, T, 3, Vd\)"),
    (lambda: (_randn(2, 3, 4, 10), _randn(2, 3, 10)), ValueError, r"^driving must have shape"),
    (lambda: (_randn(2, 3, 3, 10), _randn(2, 3, 10, 1)), ValueError, r"^target must have shape \(N, 3, Vt\)"),
    (lambda: (_randn(2, 3, 3, 10), _randn(3, 3, 10)), ValueError, r"^target has batch size 3 but driving has 2"),
    (lambda: (_randn(2, 5, 3, 10), _randn(2, 3, 10)), ValueError, r"^driving has T=5 frames"),
    (lambda: (torch.ones(2, 3, 3, 10, dtype=torch.int64), _randn(2, 3, 10)), TypeError, r"^driving must be"),
    (lambda: (_randn(2, 3, 3, 10), torch.ones(2, 3, 10, dtype=torch.int32)), TypeError, r"^target must be"),
])
def test_bad_model_inputs_name_the_argument(make, exc, pattern):
    with pytest.raises(exc, match=pattern):
        _small()(*make())


@pytest.mark.parametrize("kw,pattern", [
    (dict(pool="mean"), "pool"),
    (dict(extractor_norm="batch"), "extractor_norm"),
    (dict(extractor_norm="layer"), "n_vertices"),
    (dict(pool="max", n_vertices=10), "n_vertices"),
    (dict(encoder_channels=(8, 8, 8)), "encoder_channels"),
    (dict(max_frames=0), "max_frames"),
])
def test_bad_options(kw, pattern):
    with pytest.raises(ValueError, match=pattern):
        AniFormer(**{"feat_channels": 8, "encoder_channels": (8, 8, 8, 8), **kw})


# ---------------------------------------------------------------- converter from the public code

def _public(V, width, T, dtype=torch.float32, seed=0):
    torch.manual_seed(seed)
    return pub.randomize_(pub.Transformer3D(num_points=V, bottleneck_size=width, video_len=T), seed=seed).to(dtype)


def test_convert_public_checkpoint_reproduces_outputs():
    V, T = 11, 3
    public = _public(V, 128, T)
    model = from_public_checkpoint(public.state_dict(), backend=REF)
    assert (model.extractor_norm, model.n_vertices, model.max_frames) == ("layer", V, T)
    assert model.encoder_channels == (128, 64, 64, 32)
    driving, target = _mesh_pair(N=2, T=T, Vd=V, seed=8)
    with torch.no_grad():
        expect = public(driving, target).transpose(3, 2)        # the public output is (N, T, V, 3)
        out = model(driving, target)
    assert expect.std() > 0.05
    assert (out - expect).abs().max().item() <= 1e-5
    with pytest.raises(ValueError, match="n_vertices=11"):      # the V-tied parameters fix V
        model(*_mesh_pair(N=1, T=T, Vd=12))


def test_convert_public_full_width_float64():
    V, T = 6, 2
    public = _public(V, 1024, T, dtype=torch.float64, seed=1)
    model = from_public_checkpoint(public.state_dict(), backend=REF).double()
    assert model.encoder_channels == PAPER and model.feat_channels == 1024
    driving, target = _mesh_pair(N=1, T=T, Vd=V, seed=9, dtype=torch.float64)
    with torch.no_grad():
        torch.testing.assert_close(model(driving, target), public(driving, target).transpose(3, 2),
                                   rtol=1e-10, atol=1e-10)


def test_convert_training_script_checkpoint_formats():
    public = _public(7, 64, 2)
    sd = public.state_dict()
    kwargs, state = convert_public_state_dict(sd)
    wrapped = {"epoch": 3, "model_state_dict": {"module." + k: v for k, v in sd.items()}}   # DataParallel + dict
    kwargs2, state2 = convert_public_state_dict(wrapped)
    assert kwargs == kwargs2 and state.keys() == state2.keys()
    assert all(torch.equal(state[k], state2[k]) for k in state)
    assert set(state) == set(AniFormer(**kwargs).state_dict())   # decoder.norm1..3 (unused) are dropped
    assert state["encoders.2.attention.gamma"] is sd["decoder.att_block3.gamma"]
    with pytest.raises(KeyError, match="decoder.att_block5.gamma"):
        convert_public_state_dict({**sd, "decoder.att_block5.gamma": torch.zeros(1)})
    missing = {k: v for k, v in sd.items() if k != "decoder.conv2.bias"}
    with pytest.raises(RuntimeError, match=r"encoders\.1\.conv\.bias"):
        from_public_checkpoint(missing)


def test_public_checkpoints_load_with_weights_only(tmp_path):
    """The README's ``from_public_checkpoint(torch.load(path, map_location="cpu", weights_only=True))``: a public
    training-script checkpoint (weights, optimizer state, epoch) unpickles without code and converts."""
    public = _public(7, 64, 2)
    opt = torch.optim.Adam(public.parameters())
    public(*_mesh_pair(N=1, T=2, Vd=7)).square().mean().backward()   # gives Adam a state
    opt.step()
    path = tmp_path / "x.model"
    torch.save({"epoch": 3, "model_state_dict": public.state_dict(), "optimizer_state_dict": opt.state_dict()}, path)
    model = from_public_checkpoint(torch.load(path, map_location="cpu", weights_only=True), backend=REF)
    driving, target = _mesh_pair(N=1, T=2, Vd=7, seed=4)
    with torch.no_grad():
        torch.testing.assert_close(model(driving, target), public(driving, target).transpose(3, 2),
                                   rtol=1e-5, atol=1e-5)


def test_package_import_is_light():
    """``import aniformer`` (what ``aniformer.data`` and the CLI pay) loads neither torch nor the kernels."""
    import pathlib
    import subprocess
    import sys
    code = "import sys, aniformer; assert not {'torch', 'aniformer_kernels'} & set(sys.modules), sorted(sys.modules)"
    root = pathlib.Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, "-c", code], check=True, cwd=root)
