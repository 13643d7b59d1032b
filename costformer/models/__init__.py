"""Models: backbones, CostFormer's plug-ins and the registry ``build_model``."""
from .attention import WindowAttention3D
from .cascade import CascadeMVSNet
from .casmvsnet import CasMVSNet
from .compiled import compile_transformer_layers
from .costformer import RDACT, RRT, CostFormer, CostTransformerLayer
from .inference import fold_batchnorm, folded_pairs
from .loss import patchmatchnet_loss
from .patchmatchnet import PatchmatchNet
from .registry import MODEL_NAMES, build_model
from .unimvsnet import UniMVSNet

__all__ = [
    "WindowAttention3D",
    "RDACT",
    "RRT",
    "CostFormer",
    "CostTransformerLayer",
    "PatchmatchNet",
    "CascadeMVSNet",
    "CasMVSNet",
    "UniMVSNet",
    "patchmatchnet_loss",
    "fold_batchnorm",
    "folded_pairs",
    "compile_transformer_layers",
    "build_model",
    "MODEL_NAMES",
]
