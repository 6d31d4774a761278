"""``ModelConfig``: every hyper-parameter of 4DRVO-Net and every ablation switch of Table IV.

Defaults are the paper's (View-of-Delft: N = 256 radar points, 640x400 image, 4 pyramid levels)
plus the choices DESIGN.md section 4 fixes where the paper is silent. The config is JSON-
serialisable (``to_dict`` / ``from_dict``) so a checkpoint carries the exact network it holds.

Level naming used everywhere in ``fourdrvo.model`` (the paper's Fig. 2):
    level 1: N/2 points,  image stride 4   (finest estimate, last refinement)
    level 2: N/4 points,  image stride 8
    level 3: N/8 points,  image stride 16  (initial cost volume; first refinement)
    level 4: N/16 points, image stride 32  (coarsest: initial pose estimate)
Estimates are always ordered coarse -> fine: level 4, 3, 2, 1.

Ablation switches (Table IV of the paper, plus radar-only):
    point_encoder="unified_mlp"            (a) one MLP on (S, V, P) instead of three branches
    use_confidence=False                   (b) no point confidence (plain average pooling)
    velocity_guidance=False                (b') confidence from point features only (no v_r input)
    fusion="concat" | "transformer"        (c) feature concatenation / plain transformer attention
    refinement_levels=0 | 1 | 2            (d) fewer pose-warp refinement levels (3 = full)
    refine_embedding_and_confidence=False  (e) E and C estimated independently at every level
    fusion="none"                          radar-only variant (images ignored)
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Dict, Tuple

POINT_ENCODERS = ("radar_pointnet", "unified_mlp")
FUSIONS = ("arcfm", "concat", "transformer", "none")
NUM_LEVELS = 4


@dataclass
class ModelConfig:
    # ---- input -------------------------------------------------------------------------------
    num_points: int = 256                    # N radar points per frame (256 VoD, 512 in-house)
    image_size: Tuple[int, int] = (400, 640)  # (H, W) of the network input image
    # ---- Radar-PointNet++ (eq. 1) -------------------------------------------------------------
    point_encoder: str = "radar_pointnet"
    point_channels: Tuple[int, int, int, int] = (32, 64, 96, 128)  # F_PC^1..F_PC^4
    branch_channels: int = 16                # width of each S / V / P branch
    k_group: int = 16                        # KNN grouping size (clamped to available points)
    # ---- image pyramid ----------------------------------------------------------------------
    image_channels: Tuple[int, int, int, int] = (32, 64, 96, 128)  # F_I^1..F_I^4 (strides 4..32)
    image_blocks_per_stage: int = 1
    # ---- fusion (eq. 2-3) -------------------------------------------------------------------
    fusion: str = "arcfm"
    fusion_channels: int = 64                # d_model of A-RCFM; adds this many channels to F_PC
    heads: int = 4
    points_per_head: int = 4
    min_depth: float = 0.1                   # points closer than this (or behind) get no image term
    # ---- cost volume (PWCLO-Net attentive cost volume) ---------------------------------------
    cv_mlp1: Tuple[int, int, int] = (128, 64, 64)
    cv_mlp2: Tuple[int, int] = (128, 64)
    cv_nsample_q_initial: int = 32           # point-to-patch neighbours, initial volume (level 3)
    cv_nsample_q_refine: int = 6             # point-to-patch neighbours, refinement volumes
    cv_nsample: int = 4                      # patch-to-patch neighbours in frame 1
    embed_mlp: Tuple[int, int, int] = (128, 64, 64)  # level-4 set-conv on the cost volume
    # ---- confidence / pose head ---------------------------------------------------------------
    use_confidence: bool = True
    velocity_guidance: bool = True           # |v_r| and its deviation from the median feed the confidence
    confidence_hidden: int = 64
    pose_hidden: int = 256
    dropout: float = 0.5                     # PWCLO-Net's dropout before the pose regressors
    # ---- refinement ---------------------------------------------------------------------------
    refinement_levels: int = 3               # number of pose-warp refinement levels (3, 2, 1 used)
    refine_embedding_and_confidence: bool = True
    interp_k: int = 3                        # KNN interpolation neighbours
    refine_mlp: Tuple[int, int] = (128, 64)  # eq. 7 embedding MLP
    # ---- loss (eq. 10-12) -----------------------------------------------------------------------
    init_s_e: float = -2.5
    init_s_t: float = 0.0
    level_weights: Tuple[float, float, float, float] = (8.0, 4.0, 2.0, 1.0)  # levels 4, 3, 2, 1

    def __post_init__(self) -> None:
        # JSON gives lists; keep tuples so equality with a fresh config holds.
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, list):
                setattr(self, f.name, tuple(v))
        self.validate()

    def validate(self) -> None:
        if self.point_encoder not in POINT_ENCODERS:
            raise ValueError(f"point_encoder: expected one of {POINT_ENCODERS}, got {self.point_encoder!r}")
        if self.fusion not in FUSIONS:
            raise ValueError(f"fusion: expected one of {FUSIONS}, got {self.fusion!r}")
        if not 0 <= self.refinement_levels <= NUM_LEVELS - 1:
            raise ValueError(f"refinement_levels: expected 0..3, got {self.refinement_levels}")
        if self.num_points < 2 ** NUM_LEVELS or self.num_points % 2 ** NUM_LEVELS:
            raise ValueError(f"num_points: expected a multiple of 16 (>= 16), got {self.num_points}")
        for name in ("point_channels", "image_channels", "level_weights"):
            if len(getattr(self, name)) != NUM_LEVELS:
                raise ValueError(f"{name}: expected {NUM_LEVELS} entries, got {getattr(self, name)}")
        if len(self.image_size) != 2 or min(self.image_size) < 32:
            raise ValueError(f"image_size: expected (H, W) with both >= 32, got {self.image_size}")
        if self.fusion_channels % self.heads:
            raise ValueError(f"fusion_channels ({self.fusion_channels}) must be divisible by heads ({self.heads})")
        if self.cv_mlp1[-1] != self.cv_mlp2[-1]:
            raise ValueError(f"cv_mlp1[-1] ({self.cv_mlp1[-1]}) must equal cv_mlp2[-1] ({self.cv_mlp2[-1]}): "
                             "the attention scores weight the mlp1 features channel by channel")
        if not self.embed_mlp[-1] == self.refine_mlp[-1] == self.cv_mlp1[-1]:
            raise ValueError(f"embed_mlp[-1], refine_mlp[-1] and cv_mlp1[-1] must be equal (the embedding width "
                             f"E carried between levels), got {self.embed_mlp[-1]}, {self.refine_mlp[-1]}, "
                             f"{self.cv_mlp1[-1]}")
        if self.dropout < 0 or self.dropout >= 1:
            raise ValueError(f"dropout: expected [0, 1), got {self.dropout}")

    # ---- derived sizes --------------------------------------------------------------------------
    def level_points(self, level: int) -> int:
        """Points at pyramid level ``level`` (1..4): N / 2**level."""
        return self.num_points // 2 ** level

    @property
    def fused_channels(self) -> Tuple[int, ...]:
        """Channels of the fused feature F^l (point features + image term) per level 1..4."""
        extra = 0 if self.fusion == "none" else self.fusion_channels
        return tuple(c + extra for c in self.point_channels)

    @property
    def embedding_channels(self) -> int:
        return self.cv_mlp2[-1]

    @property
    def estimate_levels(self) -> Tuple[int, ...]:
        """Levels that produce a pose estimate, coarse -> fine: (4,), (4, 3), (4, 3, 2), (4, 3, 2, 1)."""
        return tuple(range(NUM_LEVELS, NUM_LEVELS - 1 - self.refinement_levels, -1))

    @property
    def uses_images(self) -> bool:
        return self.fusion != "none"

    # ---- serialisation ------------------------------------------------------------------------
    def to_dict(self) -> Dict[str, Any]:
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
                for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "ModelConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"ModelConfig.from_dict: unknown field(s) {unknown}")
        return cls(**d)

    def diff(self, other: "ModelConfig") -> Dict[str, Tuple[Any, Any]]:
        """Fields whose values differ: ``{name: (self_value, other_value)}``."""
        return {f.name: (getattr(self, f.name), getattr(other, f.name)) for f in dataclasses.fields(self)
                if getattr(self, f.name) != getattr(other, f.name)}


def paper_config(num_points: int = 256, **overrides: Any) -> ModelConfig:
    """The paper's network (N = 256 for VoD, 512 for the in-house radar) with optional overrides."""
    return ModelConfig(num_points=num_points, **overrides)


__all__ = ["ModelConfig", "paper_config", "POINT_ENCODERS", "FUSIONS", "NUM_LEVELS"]
