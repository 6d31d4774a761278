"""4DRVO-Net (4D radar + camera odometry) on the fourdrvo_ops op library: the network only (it
imports nothing of fourdrvo but ``geometry`` and ``io``; inference is ``fourdrvo.inference``).

Public API:
    ModelConfig, paper_config                 -- config.py (all hyper-parameters and ablations)
    FourDRVONet, build_model                  -- net.py (the network; ``backend="custom"|"reference"``)
    OpBackend, get_backend                    -- backend.py
    OdometryLoss                              -- loss.py (eq. 10-12)
    save_checkpoint, load_checkpoint          -- checkpoint.py (safetensors + JSON config sidecar)
    fold_batchnorm                            -- fold.py (inference copy with BatchNorms folded)
Modules named as in the paper: RadarPointNetPP, ImagePyramid, ARCFM, CostVolume,
PointConfidence, PoseHead, PoseWarpRefinement.
"""
from .backend import OpBackend, get_backend
from .checkpoint import CheckpointMismatchError, load_checkpoint, save_checkpoint
from .confidence import PointConfidence, velocity_features
from .config import ModelConfig, paper_config
from .cost_volume import CostVolume, EmbeddingSetConv
from .fold import fold_batchnorm, is_folded
from .fusion import ARCFM, ConcatFusion, TransformerFusion
from .image_pyramid import ImagePyramid
from .loss import OdometryLoss
from .net import FourDRVONet, build_model
from .pose_head import PoseHead
from .radar_pointnet import RadarPointNetPP
from .refinement import PoseWarpRefinement, compose_residual, warp_points

__all__ = [
    "ModelConfig", "paper_config", "FourDRVONet", "build_model", "OpBackend", "get_backend", "OdometryLoss",
    "save_checkpoint", "load_checkpoint", "CheckpointMismatchError",
    "RadarPointNetPP", "ImagePyramid", "ARCFM", "ConcatFusion", "TransformerFusion", "CostVolume",
    "EmbeddingSetConv", "PointConfidence", "velocity_features", "PoseHead", "PoseWarpRefinement",
    "compose_residual", "warp_points", "fold_batchnorm", "is_folded",
]
