"""Install the costformer package.

`kernels/` (the Triton kernels) is installed as `costformer._kernels`, so no generic
top-level name lands in site-packages. `csrc/` holds CUDA C++ sources that are compiled on
first use through `torch.utils.cpp_extension` (see `costformer.ops`), and ships as package data.
"""
from setuptools import setup

setup(
    name="costformer",
    version="0.1.0",
    description="CostFormer (IJCAI 2023): cost transformers for multi-view stereo, "
    "with PatchmatchNet, fused GPU kernels and a full MVS pipeline",
    long_description=open("README.md", encoding="utf-8").read(),
    long_description_content_type="text/markdown",
    python_requires=">=3.10",
    packages=[
        "costformer",
        "costformer.ops",
        "costformer.models",
        "costformer.data",
        "costformer.eval",
        "costformer._kernels",
        "costformer._kernels.window_attention",
        "costformer._csrc",
    ],
    package_dir={"costformer._kernels": "kernels", "costformer._csrc": "csrc"},
    package_data={"costformer._csrc": ["*.cu", "*.cpp", "*.h", "*.cuh"], "costformer": ["weights/*.pt", "weights/LICENSE-*", "ops/*.json"]},
    install_requires=[
        "torch>=2.4",
        "numpy>=1.23",
        "opencv-python-headless>=4.6",
        "tqdm>=4.60",
        "scipy>=1.8",
    ],
    extras_require={
        "triton": ["triton>=3.0"],
        "train": ["tensorboard>=2.10"],
        "real": ["scikit-image>=0.19"],  # ships the Middlebury motorcycle pair (costformer demo --real)
        "dev": ["pytest>=7", "pytest-xdist>=3", "hypothesis>=6", "triton>=3.0", "tensorboard>=2.10", "scikit-image>=0.19"],
    },
    entry_points={"console_scripts": ["costformer=costformer.cli:main"]},
)
