"""Test inputs for relu'd SPAdaIN away from the relu's kink.

Where the pre-activation ``xhat * gamma + beta`` of an element is within float32 rounding of 0, float32 codes may
disagree with the float64 oracle about whether the ReLU passes it, and one such element moves that row's dx, the
vertex's dcond and the channel's parameter gradients by O(1): seen on the H100 and under the interpreter at C = 256,
V = 6,890 (one pre-activation of 8.7e-9; the error was 0.24 in that row and at plain PyTorch's level, 5.7e-6,
everywhere else). float32 inputs are therefore nudged until every pre-activation, computed in float64 from the
values as rounded to float32, is at least ``margin`` from 0 (in half precision plain PyTorch's own rounding of the
pre-activation, ~1e-2, dominates the 2x rule, and moving x cannot clear kinks where gamma is ~0 at that precision).

Also the ``triton_path`` fixture that runs a Triton SPAdaIN test through each code path of the row kernels.
"""

import pytest
import torch


@pytest.fixture(params=["registers", "chunked", "split", "split-acc-tiles"])
def triton_path(request, monkeypatch):
    """The code paths of the Triton row kernels: whole rows in registers, V walked in chunks of 4 (the sums kept
    as tiles across the chunks on channels-last x, ``_ACC_TILES``, per chunk otherwise), or V cut into slices of
    whole chunks with two launches per kernel (forced here; the rule is for channels-last x on CUDA), with the sums
    per chunk ("split", what channels-first x always does) or as tiles ("split-acc-tiles")."""
    from aniformer_kernels.triton import spadain as tri_spadain
    if request.param != "registers":
        monkeypatch.setattr(tri_spadain, "_MAX_TILE", 4)
    if request.param.startswith("split"):
        monkeypatch.setattr(tri_spadain, "_split_v", lambda x, block_c, block_v, one_tile: 1 if one_tile else 3)
        monkeypatch.setattr(tri_spadain, "_ACC_TILES", request.param == "split-acc-tiles")
    return request.param


def pre_activation(x, cond, wg, bg, wb, bb, eps=1e-5):
    mean = x.mean(2, keepdim=True)
    var = x.var(2, unbiased=False, keepdim=True)
    return (x - mean) / torch.sqrt(var + eps) * (torch.einsum("ok,bkv->bov", wg, cond) + bg[:, None]) \
        + torch.einsum("ok,bkv->bov", wb, cond) + bb[:, None]


def away_from_relu_kinks(x, cond, param_sets, dtype, margin=1e-4, step=0.05, tries=8):
    """x (float64) shifted by ``step`` (a multiple of x's spread, far above ``dtype``'s rounding) at each element
    whose pre-activation under any parameter set is within ``margin`` of 0; returns x as rounded to ``dtype``, in
    float64. At V = 1 x cannot move a pre-activation (it is beta there), so x is returned as it is."""
    if x.shape[-1] == 1:
        return x.to(dtype).double()
    x = x.to(dtype).double()
    cond = cond.to(dtype).double()
    sets = [[p.to(dtype).double() for p in ps] for ps in param_sets]
    for _ in range(tries):
        near = torch.zeros_like(x, dtype=torch.bool)
        for ps in sets:
            near |= pre_activation(x, cond, *ps).abs() < margin
        if not near.any():
            return x
        x = (x + step * x.std() * near).to(dtype).double()
    raise RuntimeError("could not move the inputs away from the relu's kink")
