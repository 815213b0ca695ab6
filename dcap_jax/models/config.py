"""The dCAP model configuration and its presets.

``get_config("tiny")`` trains on a 2-core CPU in minutes; ``"base"`` is a mid-size model for a
single GPU; ``"full"`` is the paper's model: the VGGT-Large backbone (518 px, patch 14, width 1024,
24 alternating frame/global layers after a 24-layer DINOv2 ViT-L patch encoder, ~909 M parameters)
and a 2048-wide decoder whose CCA, CTA and refinement parameter counts match the paper's table
(``python -m dcap_jax.params_table --preset full``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass


@dataclass(frozen=True)
class DCAPConfig:
    """Everything that defines a dCAP network. Shapes use B batch, Q queue, S cameras, C token width."""

    encoder: str = "tiny"  # name of the backbone preset these encoder fields came from
    image_size: tuple[int, int] = (64, 112)  # (H, W) the encoder expects
    patch_size: int = 16
    enc_width: int = 32  # backbone width D; camera tokens have C = 2 D (frame + global outputs)
    enc_depth: int = 1  # alternating (frame, global) attention pairs
    enc_patch_depth: int = 0  # per-image ViT blocks before the aggregator (VGGT's DINOv2: 24)
    enc_heads: int = 2
    enc_mlp_ratio: float = 4.0
    enc_qk_norm: bool = False  # VGGT's aggregator blocks normalise q and k
    num_register_tokens: int = 4
    dec_heads: int = 4  # heads of CCA, CTA and the refinement trunk
    refine_depth: int = 1  # L, blocks of the refinement trunk
    refine_mlp_ratio: float = 2.0
    iterations: int = 3  # refinement iterations; one pose per iteration is returned
    # The refinement trunk attends over [fused rear token, the current frame's S camera tokens].
    # False: the fused token alone, as VGGT's camera head with one frame; its attention then
    # degenerates (one key) and the trunk's query/key weights never receive a gradient.
    refine_context: bool = True
    use_cca: bool = True
    use_cta: bool = True
    queue_len: int = 3  # frames per sample, the last is the current frame t
    num_cams: int = 6
    rear_cam: int = 3  # index of CAM_BACK in the camera axis (dcap_jax.stt4at.rig.REAR_CAM)
    frozen_encoder: bool = True
    dtype: str = "float32"  # compute dtype, "float32" or "bfloat16"; parameters stay float32
    token_input: bool = False  # feed precomputed backbone tokens (B, Q, S, C) instead of images
    # Start value of the learned initial pose [tx, ty, tz, qw, qx, qy, qz]. Setting it to the
    # nominal (static) calibration saves the optimizer from crawling ~15 m of translation at lr 1e-4.
    pose_prior: tuple[float, ...] = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    ls_init: float = 0.01  # LayerScale initial value
    # Per-component scale of CTA's ego motion (dx, dy, dyaw) before W_delta: a reparametrization of
    # W_delta that brings a 10 Hz yaw step (~0.01-0.1 rad) to the order of the metre steps, so Adam
    # moves all three columns at the same pace. With (1, 1, 1) the tiny model on data/mini never
    # learned the articulation (validation ΔT 7.76 m vs 4.94 m static); with (1, 1, 20) 3.25 m.
    ego_scale: tuple[float, float, float] = (1.0, 1.0, 20.0)
    attention_impl: str | None = None  # jax.nn.dot_product_attention implementation ("cudnn" on GPU)
    # "free": the paper's head, translation and quaternion regressed independently (7-D).
    # "hitch": the head regresses R_hitch (roll, pitch, yaw) and the pose follows from the two rigid
    # lever arms, T_front_kingpin @ R_hitch @ T_kingpin_rear (model input ``arms``).
    pose_head: str = "free"
    # Start the refinement from the off-axle-hitch articulation integrated from the ego motion since
    # the clip start (model input ``kin``, dcap_jax.baselines.hitch.kinematic_articulation).
    kinematic_prior: bool = False
    # False: an image-free ablation; the camera tokens are zeros (the encoder never runs), so the
    # network sees only ego motion (CTA) and, with kinematic_prior, the integrated articulation.
    use_images: bool = True
    # An extra head (off in the paper's recipe) that predicts per-component Laplace scales of the
    # final pose's error, ``out["log_scale"] (B, 6)``: translation in CAM_FRONT axes (m) and the
    # rotation vector of the error in CAM_BACK axes (rad), the order of the fusion estimator's
    # dCAP measurement (dcap_jax.baselines.fusion.pose_residual), trained with losses.laplace_nll.
    uncertainty: bool = False
    # False: the scale head reads the refined token through stop_gradient and the NLL sees the pose
    # error gradient-stopped, so the pose trains on the L1 terms alone, exactly as without the head
    # (the scales are a read-out). True: the NLL's gradient also shapes the pose network.
    uncertainty_joint: bool = False
    # "network": every frame's pose is the network's. "prior": a frame without history (a clip's
    # first: CTA has nothing to compare, and the kinematic prior starts from zero articulation) gets
    # the prior pose, the truck straight through the workshop lever arms, as a calibrator that
    # starts from the workshop calibration would; frames with history are the network's.
    cold_start: str = "network"
    # Inference rule, rad (0: off): where the kinematic prior puts the trailer within this of
    # straight (|kin[:, 0]| < straight_prior), the pose is the prior's own, the network's
    # elsewhere (dcap.apply_inference_rules). Applied by prediction and the streaming calibrator, not
    # by the training loss, so a run trains the same with it on or off. On unseen towns the image
    # network's corrections on straight road cost more than they give (docs/results.md,
    # pose_cuegate_val).
    straight_prior: float = 0.0
    # Inference rule (dcap.apply_inference_rules): the pose takes the kinematic prior's articulation
    # and keeps the network's hitch pitch and roll, which odometry cannot see. On unseen towns the
    # image network's yaw corrections cost, its pitch helps (docs/results.md, session 15).
    prior_yaw: bool = False

    @property
    def token_dim(self) -> int:
        """C: width of a camera token and of the whole decoder."""
        return 2 * self.enc_width

    @property
    def num_patches(self) -> int:
        h, w = self.image_size
        return (h // self.patch_size) * (w // self.patch_size)

    def validate(self) -> None:
        """Raise ValueError on an inconsistent configuration."""
        h, w = self.image_size
        if h % self.patch_size or w % self.patch_size:
            raise ValueError(f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        if self.enc_width % self.enc_heads:
            raise ValueError(f"enc_width {self.enc_width} is not divisible by enc_heads {self.enc_heads}")
        if self.token_dim % self.dec_heads:
            raise ValueError(f"token width {self.token_dim} is not divisible by dec_heads {self.dec_heads}")
        if not 0 <= self.rear_cam < self.num_cams:
            raise ValueError(f"rear_cam {self.rear_cam} outside [0, {self.num_cams})")
        if self.enc_depth < 1:
            raise ValueError("enc_depth must be >= 1: the camera token is read from the aggregator")
        if self.queue_len < 1 or self.iterations < 1:
            raise ValueError("queue_len and iterations must be >= 1")
        if len(self.pose_prior) != 7:
            raise ValueError(f"pose_prior needs 7 values [t, q], got {len(self.pose_prior)}")
        if self.pose_head not in ("free", "hitch"):
            raise ValueError(f"pose_head must be 'free' or 'hitch', got {self.pose_head!r}")
        if self.dtype not in ("float32", "bfloat16"):
            raise ValueError(f"dtype must be 'float32' or 'bfloat16', got {self.dtype!r}")
        if self.cold_start not in ("network", "prior"):
            raise ValueError(f"cold_start must be 'network' or 'prior', got {self.cold_start!r}")
        if self.cold_start == "prior" and not (self.pose_head == "hitch" or self.kinematic_prior):
            raise ValueError("cold_start='prior' needs the lever arms: pose_head='hitch' or kinematic_prior=True")
        if self.cold_start == "prior" and self.queue_len < 2:
            raise ValueError("cold_start='prior' needs queue_len >= 2 (with one frame no sample has history)")
        if not (math.isfinite(self.straight_prior) and self.straight_prior >= 0):
            raise ValueError(f"straight_prior must be >= 0 radians, got {self.straight_prior!r}")
        if self.straight_prior > 0 and not self.kinematic_prior:
            raise ValueError("straight_prior > 0 takes the kinematic prior's pose: it needs kinematic_prior=True")
        if self.prior_yaw and not self.kinematic_prior:
            raise ValueError("prior_yaw takes the kinematic prior's articulation: it needs kinematic_prior=True")


ENCODER_PRESETS: dict[str, dict] = {
    "tiny": dict(image_size=(64, 112), patch_size=16, enc_width=32, enc_depth=1, enc_patch_depth=0, enc_heads=2),
    "base": dict(image_size=(128, 224), patch_size=16, enc_width=192, enc_depth=4, enc_patch_depth=2, enc_heads=6),
    # VGGT-1B: 518 px on the long side; nuScenes-like 16:9 frames become 294 x 518 in VGGT's
    # preprocessing (height rounded to a multiple of 14).
    "vggt_large": dict(
        image_size=(294, 518),
        patch_size=14,
        enc_width=1024,
        enc_depth=24,
        enc_patch_depth=24,
        enc_heads=16,
        enc_qk_norm=True,
    ),
}

PRESETS: dict[str, dict] = {
    "tiny": dict(encoder="tiny", dec_heads=4, refine_depth=1, refine_mlp_ratio=2.0),
    "base": dict(encoder="base", dec_heads=8, refine_depth=2, refine_mlp_ratio=4.0),
    # The paper's decoder: VGGT's camera head (2048 wide, 4 blocks, 16 heads) used for 3 iterations.
    "full": dict(encoder="vggt_large", dec_heads=16, refine_depth=4, refine_mlp_ratio=4.0),
}


def get_config(preset: str, **overrides) -> DCAPConfig:
    """A validated config from a preset name ("tiny", "base", "full") and field overrides.

    Passing ``encoder=<name>`` swaps in another backbone preset's fields.
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
    fields = dict(PRESETS[preset])
    fields.update({k: v for k, v in overrides.items() if k == "encoder"})
    if fields["encoder"] not in ENCODER_PRESETS:
        raise ValueError(f"unknown encoder preset {fields['encoder']!r}; choose from {sorted(ENCODER_PRESETS)}")
    fields.update(ENCODER_PRESETS[fields["encoder"]])
    known = {f.name for f in dataclasses.fields(DCAPConfig)}
    unknown = set(overrides) - known
    if unknown:
        raise ValueError(f"unknown DCAPConfig fields {sorted(unknown)}")
    fields.update(overrides)
    if "image_size" in fields:
        fields["image_size"] = tuple(fields["image_size"])
    if "ego_scale" in fields:
        fields["ego_scale"] = tuple(float(v) for v in fields["ego_scale"])
    if "pose_prior" in fields:
        fields["pose_prior"] = tuple(float(v) for v in fields["pose_prior"])
    cfg = DCAPConfig(**fields)
    cfg.validate()
    return cfg
