"""``optimize()``: on the CPU it falls back to the eager patched model, says why, and trains exactly as eager does.
The CUDA-graph path is checked on the GPU (tests/test_patch_gpu.py)."""

import copy

import pytest
import torch
import torch.nn.functional as F

import aniformer_kernels as ak
from aniformer import public_structure as pub


def _model(seed=0):
    torch.manual_seed(seed)
    return pub.randomize_(pub.Transformer3D(num_points=8, bottleneck_size=32, video_len=2), seed=seed)


def _randn(*shape, seed):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed))


def test_cpu_fallback_equals_eager_and_says_why():
    model, twin = _model(), _model()
    driving, target, goal = _randn(2, 2, 3, 8, seed=1), _randn(2, 3, 8, seed=2), _randn(2, 2, 8, 3, seed=3)
    ak.patch(twin, backend="reference")
    with pytest.warns(UserWarning, match="on cpu: CUDA graphs need CUDA tensors; running eagerly"):
        fast = ak.optimize(model, (driving, target), precision="fp32", backend="reference")
    assert "CUDA graphs need CUDA" in fast.fallback and model.training
    assert {id(p) for p in fast.parameters()} == {id(p) for p in model.parameters()}
    assert list(fast.state_dict()) == list(model.state_dict())
    opts = [torch.optim.SGD(m.parameters(), lr=0.02, momentum=0.9) for m in (model, twin)]
    for _ in range(2):
        for run, opt in ((fast, opts[0]), (twin, opts[1])):
            opt.zero_grad()
            F.mse_loss(run(driving, target), goal).backward()
            opt.step()
    for p, q in zip(model.parameters(), twin.parameters()):
        torch.testing.assert_close(p, q, rtol=0, atol=0)


def test_optimize_refuses_an_unknown_precision():
    with pytest.raises(ValueError, match="precision must be one of"):
        ak.optimize(_model(), (torch.zeros(1, 1, 3, 8), torch.zeros(1, 3, 8)), precision="fp8")
