"""AniFormer (Chen et al., BMVC 2021): the model, built on the ops of :mod:`aniformer_kernels`.

``AniFormer(...)(driving (N, T, 3, Vd), target (N, 3, Vt)) -> (N, T, 3, Vt)``; ``from_public_checkpoint`` loads a
checkpoint of the public code into it.
"""

from .convert import convert_public_state_dict, from_public_checkpoint
from .model import AniFormer

__all__ = ["AniFormer", "convert_public_state_dict", "from_public_checkpoint"]
