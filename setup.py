"""Build script. Pure Python by default; the CUDA extension in csrc/ is built when a CUDA toolkit and a CUDA build
of torch are present (or when forced). See the README's "Building the CUDA extension" for the switches."""

from setuptools import find_packages, setup

setup(
    name="aniformer-kernels",
    version="0.1.0",
    description="Fused GPU kernels (vertex attention with head dims up to 1024, SPAdaIN) and the AniFormer model",
    packages=find_packages(include=["aniformer_kernels", "aniformer_kernels.*", "aniformer", "aniformer.*",
                                    "bench", "bench.*"]),
    python_requires=">=3.9",
    install_requires=[
        "torch>=2.4",
        "numpy",
        "triton>=3.0; platform_system == 'Linux'",
        "warp-lang>=1.5",
        "tqdm",
        "matplotlib",
        "h5py",
        "trimesh",
    ],
    extras_require={
        "test": ["pytest", "pytest-benchmark"],
        "smpl": ["smplx"],
    },
    entry_points={"console_scripts": ["aniformer=aniformer.cli:main"]},
)
