"""Data for AniFormer: procedural bodies and motions (the built-in default), the pair dataset with correct vertex
shuffling, and loaders for real formats (DFAUST registrations, OBJ/PLY sequences, SMPL through ``smplx``)."""

from .dataset import PairDataset, shuffle_pair
from .loaders import load_dfaust_registrations, load_mesh_sequence, load_smpl_pairs
from .skinning import linear_blend_skinning, linear_blend_skinning_reference
from .synthetic import SyntheticBodies

__all__ = ["SyntheticBodies", "PairDataset", "shuffle_pair", "load_dfaust_registrations", "load_mesh_sequence",
           "load_smpl_pairs", "linear_blend_skinning", "linear_blend_skinning_reference"]
