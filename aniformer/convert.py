"""Convert a checkpoint of the public AniFormer code (``Transformer3D`` in
``model/model_3Dtransformer_temporal_embedding.py``) into an :class:`aniformer.AniFormer` with the same outputs.

The public model ties two parameters to its vertex count V (6,890 for SMPL): the extractor's ``LayerNorm(V)``
and the per-vertex temporal embedding ``Temporal_pos_embed (1, T, 1024, V)``. The converted model keeps both
(``extractor_norm="layer"``, ``n_vertices=V``, ``max_frames=T``), so it accepts exactly the public model's inputs,
and its outputs equal the public model's, transposed to our layout: the public forward returns ``(N, T, V, 3)``,
ours ``(N, T, 3, V)``.

Key mapping (public -> ours)::

    encoder.conv{1,2,3}.*            -> extractor.conv{1,2,3}.*
    encoder.norm{1,2,3}.*            -> extractor.norm{1,2,3}.*          LayerNorm(V) affine
    Temporal_pos_embed               -> temporal_embed
    decoder.conv{i}.*                -> encoders.{i-1}.conv.*            i = 1..4
    decoder.att_block{i}.*           -> encoders.{i-1}.attention.*       query_conv, key_conv, value_conv, gamma
    decoder.spadain_block{i}.*       -> encoders.{i-1}.spadain_block.*   same sub-names
    decoder.conv5.*                  -> head.*
    decoder.norm{1,2,3}.*            -> dropped: the public decoder owns them but its forward never uses them

Checkpoints saved through ``nn.DataParallel`` (keys prefixed ``module.``) and the training script's
``{"model_state_dict": ...}`` dictionaries are accepted as they are.
"""

from __future__ import annotations

import re
from typing import Any, Dict, Mapping, Optional, Tuple

import torch

from .model import AniFormer

_RULES = (
    (re.compile(r"^encoder\.((?:conv|norm)[123]\.(?:weight|bias))$"), r"extractor.\1"),
    (re.compile(r"^Temporal_pos_embed$"), "temporal_embed"),
    (re.compile(r"^decoder\.conv([1-4])\.(weight|bias)$"), lambda m: f"encoders.{int(m[1]) - 1}.conv.{m[2]}"),
    (re.compile(r"^decoder\.att_block([1-4])\.(.+)$"), lambda m: f"encoders.{int(m[1]) - 1}.attention.{m[2]}"),
    (re.compile(r"^decoder\.spadain_block([1-4])\.(.+)$"),
     lambda m: f"encoders.{int(m[1]) - 1}.spadain_block.{m[2]}"),
    (re.compile(r"^decoder\.conv5\.(weight|bias)$"), r"head.\1"),
)
_UNUSED = re.compile(r"^decoder\.norm[123]\.(?:weight|bias)$")


def _unwrap(checkpoint: Mapping[str, Any]) -> Dict[str, torch.Tensor]:
    if "model_state_dict" in checkpoint:
        checkpoint = checkpoint["model_state_dict"]
    return {(k[len("module."):] if k.startswith("module.") else k): v for k, v in checkpoint.items()}


def convert_public_state_dict(checkpoint: Mapping[str, Any]) -> Tuple[Dict[str, Any], Dict[str, torch.Tensor]]:
    """Map a public-code state_dict to ``(AniFormer keyword arguments, AniFormer state_dict)``.

    Raises ``KeyError`` naming any key the mapping does not know (the checkpoint is then not of the public
    ``Transformer3D``), and ``KeyError`` for a missing shape-defining key.
    """
    sd = _unwrap(checkpoint)
    out: Dict[str, torch.Tensor] = {}
    unknown = []
    for key, value in sd.items():
        if _UNUSED.match(key):
            continue
        for pattern, repl in _RULES:
            m = pattern.match(key)
            if m:
                out[m.expand(repl) if isinstance(repl, str) else repl(m)] = value
                break
        else:
            unknown.append(key)
    if unknown:
        raise KeyError(f"not keys of the public AniFormer Transformer3D: {sorted(unknown)}")
    for need in ("temporal_embed", "extractor.conv3.weight", "head.weight"):
        if need not in out:
            raise KeyError(f"the checkpoint has no {need!r} (public name of the missing key in the module docstring)")
    _, max_frames, feat_channels, n_vertices = out["temporal_embed"].shape
    kwargs = dict(
        feat_channels=int(feat_channels),
        encoder_channels=tuple(int(out[f"encoders.{i}.conv.weight"].shape[0]) for i in range(4)),
        max_frames=int(max_frames),
        extractor_norm="layer",
        n_vertices=int(n_vertices),
    )
    return kwargs, out


def from_public_checkpoint(checkpoint: Mapping[str, Any], *, backend: Optional[str] = None,
                           checkpoint_encoders: bool = False) -> AniFormer:
    """Build an :class:`AniFormer` holding the weights of a public-code checkpoint (a state_dict, or the training
    script's dictionary); ``load_state_dict`` is strict, so every parameter of ours is filled."""
    kwargs, state = convert_public_state_dict(checkpoint)
    model = AniFormer(backend=backend, checkpoint_encoders=checkpoint_encoders, **kwargs)
    model.load_state_dict(state, strict=True)
    return model
