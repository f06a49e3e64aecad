"""Typed, validated configurations of the policies and their shared backbone.

Every dataclass checks itself in `__post_init__` and raises `bindgen.errors.ConfigError` naming the
field, the bad value and what is valid, so a bad command line fails before any tensor is built.
Configs round-trip through plain dicts (`config_to_dict` / `config_from_dict`) for checkpoints.

Defaults target 128 x 128 images of the cube scene: two views ("scene", "wrist"), a chunk of T = 8
actions at 10 Hz. BIND's candidate heights come from the training data by default (`z_range = None`,
resolved by `height_range` / `with_height_range` before the policy is built, as the BIND reference does).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from bindgen.errors import ConfigError, UnknownChoiceError
from bindgen.options import is_int, is_number

BACKBONES = ("cnn", "vit")
NORMALIZATIONS = ("mean_std", "min_max")
BIND_BACKENDS = ("auto", "torch", "warp", "fused", "factored", "tiled", "triton")
FACTORED_BACKENDS = ("factored", "tiled", "triton")
"""BIND backends that score through `policy.bind_ops.factored.score_volume` (the torch CandidateScorer holds their
weights; the MLP runs under the trainer's autocast unless scorer_amp says otherwise)."""
SCORER_SAMPLERS = ("auto", "grid_sample", "warp")
"""BindConfig.scorer_sampler's choices (`policy.bind_ops.factored.score_volume`'s `sampler`)."""
QUERY_CONDITIONS = ("none", "gripper", "state", "global", "global_state", "tcp_global")
Z_PAD = 0.05
"""Padding of the data-driven height range on each side, as a fraction of the TCP z span (the BIND reference's
`compute_dataset_stats`: min/max of the EEF z over all frames, +- 5 % of max - min)."""
Z_ROUND = 1e-4
"""The data-driven height range is rounded outwards to this step [m] (readable configs, same coverage)."""
BETA_SCHEDULES = ("squaredcos_cap_v2", "linear")
PREDICTIONS = ("x0", "epsilon")

# Top-down tool orientation of the cube scene's home pose: tool x along world -x, tool y (finger
# axis) along world +y, tool z (approach) pointing down.
TOP_DOWN_ROT6D = (-1.0, 0.0, 0.0, 0.0, 1.0, 0.0)


def _fail(cls: str, name: str, value: Any, valid: str) -> ConfigError:
    return ConfigError(f"{cls}.{name} = {value!r} is invalid: {valid}")


def _check_int(cls: str, name: str, value: Any, lo: int = 1) -> None:
    if not is_int(value, lo, numpy=False):
        raise _fail(cls, name, value, f"expected an integer >= {lo}")


def _check_pos(cls: str, name: str, value: Any) -> None:
    if not is_number(value, numpy=False) or not value > 0:
        raise _fail(cls, name, value, "expected a finite number > 0")


def _check_nonneg(cls: str, name: str, value: Any) -> None:
    if not is_number(value, numpy=False) or not value >= 0:
        raise _fail(cls, name, value, "expected a finite number >= 0")


def _check_widths(cls: str, name: str, value: Any, allow_empty: bool = False) -> None:
    ok = isinstance(value, tuple) and (allow_empty or len(value) > 0)
    ok = ok and all(is_int(w, 1, numpy=False) for w in value)
    if not ok:
        raise _fail(cls, name, value, "expected a tuple of integers >= 1" + ("" if allow_empty else " (non-empty)"))


def _check_range(cls: str, name: str, value: Any, strict: bool = True) -> None:
    ok = isinstance(value, tuple) and len(value) == 2
    ok = ok and all(is_number(v, numpy=False) for v in value)
    if not ok or not (value[0] < value[1] if strict else value[0] <= value[1]):
        raise _fail(cls, name, value, f"expected (lo, hi) with lo {'<' if strict else '<='} hi")


def _check_choice(cls: str, name: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise UnknownChoiceError(f"{cls}.{name}", value, choices)


def _tuplify(obj: Any, *names: str) -> None:
    """Lists from YAML/JSON/CLI -> tuples (frozen-friendly, hashable), nested one level."""
    for n in names:
        v = getattr(obj, n)
        if isinstance(v, list):
            v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
            object.__setattr__(obj, n, v)


@dataclass
class BackboneConfig:
    """Image encoder producing per-view pixel-aligned feature maps and a global token.

    Attributes:
        name: "cnn" (small CNN from scratch, default) or "vit" (timm ViT, e.g. DINOv2/DINOv3).
        feature_dim: Channels C of the pixel-aligned feature maps.
        stride: Feature map stride: maps are (H / stride, W / stride). CNN: a power of two reachable
            by its stages (2 ** k, 1 <= k <= len(widths)); ViT: any divisor of H and W.
        token_dim: Size D of the global token.
        widths: CNN channels of the stages at strides 2, 4, 8, ... (one stride-2 stage each).
        norm_groups: GroupNorm groups in the CNN (must divide every width).
        vit_model: timm model name, e.g. "vit_small_patch16_dinov3.lvd1689m" (the paper's family,
            ViT-S/16+ is "vit_small_plus_patch16_dinov3.lvd1689m") or "vit_small_patch14_dinov2.lvd142m".
        pretrained: ViT only: load timm's pretrained weights (downloads from the hub when not cached).
        pretrained_path: ViT only: local checkpoint file to load instead (timm remaps known formats).
        vit_input_size: ViT only: images are resized to this square size [px] before the ViT (it must be
            a multiple of the patch size); None = the image height rounded to a multiple of the patch.
    """

    name: str = "cnn"
    feature_dim: int = 32
    stride: int = 4
    token_dim: int = 256
    widths: tuple[int, ...] = (32, 64, 128, 256)
    norm_groups: int = 8
    vit_model: str = "vit_small_patch16_dinov3.lvd1689m"
    pretrained: bool = False
    pretrained_path: str | None = None
    vit_input_size: int | None = None

    def __post_init__(self):
        c = "BackboneConfig"
        _tuplify(self, "widths")
        _check_choice(c, "name", self.name, BACKBONES)
        _check_int(c, "feature_dim", self.feature_dim)
        _check_int(c, "stride", self.stride)
        _check_int(c, "token_dim", self.token_dim)
        _check_widths(c, "widths", self.widths)
        _check_int(c, "norm_groups", self.norm_groups)
        if self.name == "cnn":
            strides = tuple(2 ** (k + 1) for k in range(len(self.widths)))
            if self.stride not in strides:
                raise _fail(c, "stride", self.stride, f"the CNN with widths {self.widths} supports strides {strides}")
            bad = [w for w in self.widths + (self.feature_dim,) if w % self.norm_groups]
            if bad:
                raise _fail(c, "norm_groups", self.norm_groups, f"must divide every width and feature_dim, not {bad}")
        if not isinstance(self.vit_model, str) or not self.vit_model:
            raise _fail(c, "vit_model", self.vit_model, "expected a timm model name")
        if self.pretrained_path is not None and not isinstance(self.pretrained_path, str):
            raise _fail(c, "pretrained_path", self.pretrained_path, "expected a file path string or None")
        if self.pretrained and self.pretrained_path:
            raise _fail(c, "pretrained", self.pretrained, "give either pretrained=True or pretrained_path, not both")
        if self.vit_input_size is not None:
            _check_int(c, "vit_input_size", self.vit_input_size)


@dataclass
class PolicyConfig:
    """Fields shared by every policy.

    Attributes:
        backbone: The image encoder.
        views: Camera names, in the order of the batch's N axis (task.cameras.names).
        image_size: (H, W) [px] of the images the policy is fed.
        chunk: Number T of future actions predicted per observation.
        chunk_stride: K [recorded frames] between the chunk's actions: action k is the commanded action of
            frame t + k K (1: the next T frames; the reference's 8 waypoints 0.15 s apart are K = 1.5 at our
            10 Hz). Checkpoints written before this field load with 1 (`stored_config`), whatever the
            policy's default is now.
        state_dim: Proprio state size (TCP pos 3, rot6d 6, gripper opening 1).
        gripper_values: (lo, hi) gripper commands [actuator units] (the scene's closed/open commands).
        normalization: How state/action are normalized from dataset stats: "mean_std" or "min_max".
    """

    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    views: tuple[str, ...] = ("scene", "wrist")
    image_size: tuple[int, int] = (128, 128)
    chunk: int = 8
    chunk_stride: int = 1
    state_dim: int = 10
    gripper_values: tuple[float, float] = (0.0, 0.08)
    normalization: str = "mean_std"

    def __post_init__(self):
        c = type(self).__name__
        _tuplify(self, "views", "image_size", "gripper_values")
        if isinstance(self.backbone, dict):
            self.backbone = BackboneConfig(**self.backbone)
        if not isinstance(self.backbone, BackboneConfig):
            raise _fail(c, "backbone", self.backbone, "expected a BackboneConfig")
        if not (isinstance(self.views, tuple) and self.views and all(isinstance(v, str) and v for v in self.views)):
            raise _fail(c, "views", self.views, "expected a non-empty tuple of camera names")
        if len(set(self.views)) != len(self.views):
            raise _fail(c, "views", self.views, "camera names must be distinct")
        if not (isinstance(self.image_size, tuple) and len(self.image_size) == 2):
            raise _fail(c, "image_size", self.image_size, "expected (H, W)")
        for s in self.image_size:
            _check_int(c, "image_size", s, lo=8)
        H, W = self.image_size
        st = self.backbone.stride
        if H % st or W % st:
            raise _fail(c, "image_size", self.image_size, f"H and W must be multiples of backbone.stride = {st}")
        _check_int(c, "chunk", self.chunk)
        _check_int(c, "chunk_stride", self.chunk_stride)
        _check_int(c, "state_dim", self.state_dim)
        if self.state_dim != 10:
            raise _fail(c, "state_dim", self.state_dim, "the batch format has a 10-d state (pos 3, rot6d 6, gripper 1)")
        _check_range(c, "gripper_values", self.gripper_values)
        _check_choice(c, "normalization", self.normalization, NORMALIZATIONS)

    @property
    def n_views(self) -> int:
        return len(self.views)


@dataclass
class BindConfig(PolicyConfig):
    """BIND: classification over a candidate volume bound to image features by projection.

    Attributes:
        chunk_stride: As `PolicyConfig.chunk_stride`; BIND's default is 2 (8 waypoints 0.2 s apart, near the
            reference's 0.15 s): in the H100 lever ablation of 2026-12-21 (`docs/results.md`) stride 2 was the
            one lever better on the viewpoint grid under both protocols (progress 41 / 44 against 37 / 31) and
            better in distribution under the timed one (84 / 70 against 72 / 44; servo 81 / 74 against
            85 / 76, within one seed's noise). The baselines keep 1 until measured.
        pixel_grid: P, the low-res P x P pixel grid of each view that is unprojected into candidate rays
            (formerly `grid`; old dicts are renamed by `config_from_dict`).
        n_heights: D, the candidate heights per ray, evenly spaced over `z_range`.
        z_range: (lo, hi) world heights [m] of the candidate volume, or None (default): from the training
            data, the TCP z range of its frames +- Z_PAD of the span (`height_range`), resolved by the trainer
            before the policy is built, so a checkpoint always holds the concrete numbers. A policy cannot
            be built while it is None (`policy.make_policy` resolves it from the stats it is given).
        cam_margin: Each view's highest candidate plane stays this far [m] below its camera (the per-view cap
            min(z_hi, cam_z - cam_margin); 0.01 m as the BIND reference; 0.05 before the data-driven range).
        pe_dim: Size of the sin/cos height encoding (16 in the paper).
        scorer_hidden: Hidden widths of the per-candidate MLP.
        phi_dim: Size of the per-candidate feature phi (the MLP's output, dotted with the queries).
        query_cond: What the per-timestep queries q_t are conditioned on, on top of a learned
            embedding per timestep: "none" (fixed learned vectors), "gripper" (the measured
            gripper opening: phase information that is invariant to object position and viewpoint),
            "state" (the full normalized proprio state), "global" (the backbone's global token) or
            "global_state" (both). "tcp_global" is the BIND reference's (cameronosmith/BIND `bind/model.py`:
            q = MLP([F_primary at the EEF pixel, every view's CLS token])): no per-step embedding, the T queries
            are the output of an MLP (two hidden layers) of [every view's feature map sampled (bilinear,
            the candidates' projection) at the current TCP position state[:, :3], the views' visibility flags
            of that point, the global token, the normalized gripper opening]. The reference samples only its
            primary view, at the nearest pixel. The default: the H100 lever ablation of 2026-12-21
            (`docs/results.md`, "BIND lever ablation"; 50 demos, one seed) measured "tcp_global" at 87 / 76
            (progress / success, timed, in distribution) against 72 / 44 for "gripper", 79 / 72 against
            85 / 76 under the servo protocol (within one seed's noise), and no change on the viewpoint grid.
        query_hidden: Hidden width of the query-conditioning MLP.
        rot_bins: Bins of the rotation relative to `rot_reference` as Euler angles (roll, pitch, yaw)
            with R = Rz(yaw) Ry(pitch) Rx(roll) R_ref (world-frame axes). An axis with 1 bin is fixed
            at the middle of its range and gets no logits.
        rot_range_deg: (lo, hi) [deg] of each axis; bin centers are evenly spaced including both ends,
            except for a full turn (hi - lo = 360), which wraps around (centers lo + i * 360 / n).
        rot_reference: R_ref as a 6-D rotation (first two columns of the matrix).
        gripper_bins: Bins of the gripper command, evenly spaced over `gripper_values` (2 = closed/open).
        head_hidden: Hidden widths of the rotation/gripper MLP (input: phi at the chunk's T candidates,
            flattened; output: T * (rotation bins) + T * (gripper bins) logits [+ T * 3 offsets]).
        offset: Also regress a sub-candidate 3-D offset from the chosen candidate to the position (an
            extension of the paper, on by default: the P = D = 32 volume is ~3 mm (median) / ~13 mm
            (p95) from targets near the TCP; on held-out synthetic scenes the offset cut the median
            position error by ~30 %). False gives the paper's head.
        offset_scale: Offsets are predicted in units of this length [m] (about the candidate spacing).
        rot_weight: Weight of the rotation cross-entropy in the loss.
        gripper_weight: Weight of the gripper cross-entropy in the loss.
        offset_weight: Weight of the offset L1 loss.
        backend: How the candidates are scored: "torch", "warp" or "fused" (`policy.bind_ops.CandidateScorer`'s
            backends), "factored" (`policy.bind_ops.factored`: the first layer split into per-ray, per-height and
            other-view terms, the last folded into the queries; same weights and results), "tiled" (the
            factored scorer's per-candidate part as one Warp kernel per direction, `policy.bind_ops.kernels.tiled`:
            activations on chip, bf16 GEMM operands under scorer_amp; 2 views and 2 hidden layers; on an H100
            19.5x less memory than the reference's scorer but a 66.7 against 16.8 ms B64 step, docs/kernels.md),
            "triton" (the same part as one Triton kernel per direction, `policy.bind_ops.triton_scorer`:
            tiles in registers, GEMMs on tensor cores; 2 views, 2 hidden layers, widths powers of two >= 16;
            CUDA only; on an H200 19x less memory than the reference's scorer, its time level with the
            default's at best, 9.92 against 9.98 ms graphed, docs/kernels.md), or "auto" (default):
            "factored" on CUDA, "torch" elsewhere, chosen per call from the tensors' device. All backends share
            one set of weights, so a checkpoint trained with one is evaluated with any. Why "factored" (with
            scorer_amp) on CUDA, H100 2026-12-21: with six cells sharing the card, as studies run, its cells
            trained at 241 samples/s against torch's 197 (bench/ablation.py), in 1.71 against 7.98 GiB at B64;
            its loss curve stays within the torch path's own run-to-run spread (bench/equivalence.py: 6.3 %
            against 7.8 % torch vs torch); the 3-seed headline was trained with it. A lone eager run at B64
            is host-bound and faster with "torch" and scorer_amp (46 against 89 ms a step, docs/kernels.md).
        scorer_amp: Run the per-candidate MLP under the trainer's autocast (bf16 on CUDA) instead of
            float32 (with "factored": its hidden activations and GEMMs, on tensor cores). Projection,
            sampling, the height encoding and the final query dot product stay
            float32 either way (bf16 pixel coordinates would be off by up to ~0.5 px at 128 px).
            Not available with backend "fused" (float32 kernels). None (default): on where the scorer runs
            "factored" (so "auto" on CUDA), off otherwise. It has no effect without an enclosing autocast
            (the trainer's amp is off on the CPU).
        scorer_recompute: Backend "factored": recompute the candidates' hidden activations in the backward,
            a chunk of heights at a time, instead of keeping (B, V, hidden) tensors (less memory, ~1/3 more
            scorer compute). Off by default since 2026-12-23: keeping them is the faster step in every
            measured case (B64 P32, H100: 52 against 89 ms eager, docs/kernels.md) and, graphed, the default
            (19.4 ms in 1.53 GiB); the memory it saves is not what bounds a study cell.
        scorer_deterministic: Backend "factored": sample the feature maps by explicit gathers whose backward
            adds in a fixed order, so gradients are bit-reproducible run to run on CUDA too (grid_sample's
            backward adds with atomics); slower (`bench/scorer.py`'s `*_det` cases). The Warp backends are
            deterministic already.
        scorer_sampler: Backend "factored": how each candidate samples the other view's map: "warp" (the Warp
            gather, projecting in the kernel; its backward sorts instead of adding with atomics, so it is
            bit-reproducible), "grid_sample" (torch's; its backward was a quarter of the graphed B64 P56 step),
            or "auto" (default since 2026-12-24): "warp" on CUDA, "grid_sample" on the CPU, the faster on each.
            `factored.score_volume`'s `sampler`; the same function within 1e-5, so a checkpoint moves between
            devices. Measured, same call each: on an H200 (2026-12-24) scorer fwd+bwd 13.59 -> 12.81 ms at the
            reference shape and 17.33 -> 13.96 ms at B64 P32, the eager B64 P56 step 58.49 -> 52.00 ms; on 2 CPU
            cores (B8 P32) the Warp one is the slower, a step 1.92 -> 2.08 s (docs/kernels.md).
        scorer_fused_ce: Backend "tiled": fuse the translation cross-entropy into the tiled kernels in training
            (`factored.cross_entropy_volume`: each ray's logits reduce on chip, the backward recomputes them), so
            the (B, T, V) logits and their gradient are never written; False scores with the logits kernel and
            torch's cross-entropy (the same loss up to float rounding). Inference always takes the logits.
    """

    chunk_stride: int = 2
    pixel_grid: int = 32
    n_heights: int = 32
    z_range: tuple[float, float] | None = None
    cam_margin: float = 0.01
    pe_dim: int = 16
    scorer_hidden: tuple[int, ...] = (64, 64)
    phi_dim: int = 32
    query_cond: str = "tcp_global"
    query_hidden: int = 128
    rot_bins: tuple[int, int, int] = (1, 1, 72)
    rot_range_deg: tuple[tuple[float, float], ...] = ((-15.0, 15.0), (-15.0, 15.0), (-180.0, 180.0))
    rot_reference: tuple[float, ...] = TOP_DOWN_ROT6D
    gripper_bins: int = 2
    head_hidden: tuple[int, ...] = (256, 256)
    offset: bool = True
    offset_scale: float = 0.02
    rot_weight: float = 1.0
    gripper_weight: float = 1.0
    offset_weight: float = 1.0
    backend: str = "auto"
    scorer_amp: bool | None = None
    scorer_recompute: bool = False
    scorer_deterministic: bool = False
    scorer_sampler: str = "auto"
    scorer_fused_ce: bool = True

    def __post_init__(self):
        super().__post_init__()
        c = "BindConfig"
        _tuplify(self, "z_range", "scorer_hidden", "rot_bins", "rot_range_deg", "rot_reference", "head_hidden")
        _check_int(c, "pixel_grid", self.pixel_grid, lo=2)
        _check_int(c, "n_heights", self.n_heights)
        if self.z_range is not None:
            _check_range(c, "z_range", self.z_range, strict=self.n_heights > 1)
        _check_nonneg(c, "cam_margin", self.cam_margin)
        _check_int(c, "pe_dim", self.pe_dim, lo=2)
        if self.pe_dim % 2:
            raise _fail(c, "pe_dim", self.pe_dim, "expected an even number (sin/cos pairs)")
        _check_widths(c, "scorer_hidden", self.scorer_hidden)
        _check_int(c, "phi_dim", self.phi_dim)
        _check_choice(c, "query_cond", self.query_cond, QUERY_CONDITIONS)
        _check_int(c, "query_hidden", self.query_hidden)
        if not (isinstance(self.rot_bins, tuple) and len(self.rot_bins) == 3):
            raise _fail(c, "rot_bins", self.rot_bins, "expected 3 bin counts (roll, pitch, yaw)")
        for b in self.rot_bins:
            _check_int(c, "rot_bins", b)
        if not (isinstance(self.rot_range_deg, tuple) and len(self.rot_range_deg) == 3):
            raise _fail(c, "rot_range_deg", self.rot_range_deg, "expected 3 (lo, hi) ranges (roll, pitch, yaw)")
        for r in self.rot_range_deg:
            _check_range(c, "rot_range_deg", r, strict=False)
            if r[1] - r[0] > 360.0:
                raise _fail(c, "rot_range_deg", r, "a range spans at most 360 deg")
        ref = self.rot_reference
        if not (isinstance(ref, tuple) and len(ref) == 6 and all(isinstance(v, (int, float)) for v in ref)):
            raise _fail(c, "rot_reference", ref, "expected a 6-D rotation (6 numbers)")
        a, b = ref[:3], ref[3:]
        na, nb = math.sqrt(sum(x * x for x in a)), math.sqrt(sum(x * x for x in b))
        if na < 1e-6 or nb < 1e-6 or abs(sum(x * y for x, y in zip(a, b, strict=True))) / (na * nb) > 0.999:
            raise _fail(c, "rot_reference", ref, "its two 3-vectors must be non-zero and not parallel")
        _check_int(c, "gripper_bins", self.gripper_bins, lo=2)
        _check_widths(c, "head_hidden", self.head_hidden, allow_empty=True)
        if not isinstance(self.offset, bool):
            raise _fail(c, "offset", self.offset, "expected True or False")
        _check_pos(c, "offset_scale", self.offset_scale)
        for n in ("rot_weight", "gripper_weight", "offset_weight"):
            _check_nonneg(c, n, getattr(self, n))
        _check_choice(c, "backend", self.backend, BIND_BACKENDS)
        if self.backend in ("fused", "tiled", "triton") and len(self.scorer_hidden) != 2:
            raise _fail(c, "scorer_hidden", self.scorer_hidden,
                        f"backend '{self.backend}' needs exactly 2 hidden layers")
        if self.backend in ("tiled", "triton") and self.n_views != 2:
            raise _fail(c, "backend", self.backend,
                        f"'{self.backend}' needs 2 views (n_views={self.n_views}); use 'factored'")
        if not isinstance(self.scorer_recompute, bool):
            raise _fail(c, "scorer_recompute", self.scorer_recompute, "expected True or False")
        if not isinstance(self.scorer_deterministic, bool):
            raise _fail(c, "scorer_deterministic", self.scorer_deterministic, "expected True or False")
        _check_choice(c, "scorer_sampler", self.scorer_sampler, SCORER_SAMPLERS)
        if not isinstance(self.scorer_fused_ce, bool):
            raise _fail(c, "scorer_fused_ce", self.scorer_fused_ce, "expected True or False")
        if self.scorer_amp is not None and not isinstance(self.scorer_amp, bool):
            raise _fail(c, "scorer_amp", self.scorer_amp, "expected True, False or None (on where 'factored' runs)")
        if self.scorer_amp and self.backend == "fused":
            raise _fail(c, "scorer_amp", self.scorer_amp,
                        "backend 'fused' runs in float32 only; use backend 'torch' or 'warp' with scorer_amp")

    @property
    def n_candidates(self) -> int:
        """V = N views * D heights * P * P."""
        return self.n_views * self.n_heights * self.pixel_grid * self.pixel_grid


@dataclass
class ACTConfig(PolicyConfig):
    """ACT-style global regression: global token (+ state) -> MLP -> the chunk's normalized actions.

    Attributes:
        hidden: Hidden widths of the regression MLP.
        use_state: Feed the normalized proprio state next to the global token.
        dropout: Dropout between the MLP's hidden layers.
        loss: "l1" (ACT) or "mse".
    """

    hidden: tuple[int, ...] = (512, 512)
    use_state: bool = True
    dropout: float = 0.1
    loss: str = "l1"

    def __post_init__(self):
        super().__post_init__()
        c = type(self).__name__
        _tuplify(self, "hidden")
        _check_widths(c, "hidden", self.hidden, allow_empty=True)
        if not isinstance(self.use_state, bool):
            raise _fail(c, "use_state", self.use_state, "expected True or False")
        if not (isinstance(self.dropout, (int, float)) and 0.0 <= self.dropout < 1.0):
            raise _fail(c, "dropout", self.dropout, "expected a number in [0, 1)")
        _check_choice(c, "loss", self.loss, ("l1", "mse"))


@dataclass
class MotionTracksConfig(ACTConfig):
    """Motion Tracks (CLS -> UVZ): image-space tracks in one view plus ray height, lifted to xyz.

    Attributes:
        track_view: Name of the view whose image-space (u, v) is predicted (the scene camera).
        z_range: (lo, hi) [m] used to normalize the ray height to [-1, 1].
    """

    track_view: str = "scene"
    z_range: tuple[float, float] = (0.0, 0.45)

    def __post_init__(self):
        super().__post_init__()
        _tuplify(self, "z_range")
        _check_choice("MotionTracksConfig", "track_view", self.track_view, self.views)
        _check_range("MotionTracksConfig", "z_range", self.z_range)

    @property
    def track_index(self) -> int:
        return self.views.index(self.track_view)


@dataclass
class DiffusionConfig(PolicyConfig):
    """Diffusion policy: a 1-D temporal U-Net denoises the chunk's normalized actions (see `policy.diffusion`).

    Attributes:
        down_dims: Channel widths of the U-Net's levels (every level but the last halves the chunk's length).
        kernel_size: Temporal convolution kernel (odd).
        n_groups: GroupNorm groups (must divide every width of `down_dims`).
        time_embed_dim: Size of the sinusoidal timestep embedding (even).
        use_state: Condition on the normalized proprio state next to the global token.
        prediction: What the network predicts: "x0" (the clean chunk; the paper's Diffusion-x0) or "epsilon"
            (the noise).
        beta_schedule: "squaredcos_cap_v2" (cosine) or "linear" (from beta_start to beta_end).
        beta_start, beta_end: Betas of the linear schedule (0 < start < end < 1).
        train_steps: Noise levels N of the training schedule.
        infer_steps: DDIM steps S at inference (1 <= S <= train_steps).
        eta: DDIM's eta: 0 is deterministic given the initial noise, 1 adds DDPM-like noise at every step.
        clip_sample: Clamp the clean-chunk estimate at every DDIM step to the training actions' per-dimension
            [min, max] (from the dataset stats, whatever the normalization).
        sample_seed: Seed of the inference noise (combined with the episode index and frame when the
            observation has them).
        normalization: As `PolicyConfig`; min_max here (diffusion policy's [-1, 1] action range).
    """

    normalization: str = "min_max"
    down_dims: tuple[int, ...] = (128, 256, 512)
    kernel_size: int = 5
    n_groups: int = 8
    time_embed_dim: int = 128
    use_state: bool = True
    prediction: str = "x0"
    beta_schedule: str = "squaredcos_cap_v2"
    beta_start: float = 1e-4
    beta_end: float = 0.02
    train_steps: int = 100
    infer_steps: int = 10
    eta: float = 0.0
    clip_sample: bool = True
    sample_seed: int = 0

    def __post_init__(self):
        super().__post_init__()
        c = "DiffusionConfig"
        _tuplify(self, "down_dims")
        _check_widths(c, "down_dims", self.down_dims)
        _check_int(c, "kernel_size", self.kernel_size)
        if self.kernel_size % 2 == 0:
            raise _fail(c, "kernel_size", self.kernel_size, "expected an odd integer (same-length convolutions)")
        _check_int(c, "n_groups", self.n_groups)
        bad = [w for w in self.down_dims if w % self.n_groups]
        if bad:
            raise _fail(c, "n_groups", self.n_groups, f"must divide every width of down_dims, not {bad}")
        _check_int(c, "time_embed_dim", self.time_embed_dim, lo=2)
        if self.time_embed_dim % 2:
            raise _fail(c, "time_embed_dim", self.time_embed_dim, "expected an even number (sin/cos pairs)")
        for n in ("use_state", "clip_sample"):
            if not isinstance(getattr(self, n), bool):
                raise _fail(c, n, getattr(self, n), "expected True or False")
        _check_choice(c, "prediction", self.prediction, PREDICTIONS)
        _check_choice(c, "beta_schedule", self.beta_schedule, BETA_SCHEDULES)
        for n in ("beta_start", "beta_end"):
            v = getattr(self, n)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < 1:
                raise _fail(c, n, v, "expected a number in (0, 1)")
        if not self.beta_start < self.beta_end:
            raise _fail(c, "beta_end", self.beta_end, f"must exceed beta_start = {self.beta_start}")
        _check_int(c, "train_steps", self.train_steps, lo=2)
        _check_int(c, "infer_steps", self.infer_steps)
        if self.infer_steps > self.train_steps:
            raise _fail(c, "infer_steps", self.infer_steps, f"at most train_steps = {self.train_steps}")
        if isinstance(self.eta, bool) or not isinstance(self.eta, (int, float)) or not 0 <= self.eta <= 1:
            raise _fail(c, "eta", self.eta, "expected a number in [0, 1]")
        _check_int(c, "sample_seed", self.sample_seed, lo=0)


CONFIGS: dict[str, type[PolicyConfig]] = {"bind": BindConfig, "act": ACTConfig, "motion_tracks": MotionTracksConfig,
                                          "diffusion": DiffusionConfig}
"""Policy name -> its config class."""


def config_to_dict(config: PolicyConfig) -> dict[str, Any]:
    """A config as plain nested dicts/lists (JSON-safe), for checkpoints and metrics files."""
    return dataclasses.asdict(config)


RENAMED_FIELDS: dict[str, dict[str, str]] = {"bind": {"grid": "pixel_grid"}}
"""Per policy, old config keys -> their current names. Checkpoints and config.json files store config dicts,
so `config_from_dict` reads the old names too."""


def renamed_fields(name: str, data: dict[str, Any]) -> dict[str, Any]:
    """`data` (a policy-config dict or overrides) with the old keys of policy `name` under their current names."""
    renames = {old: new for old, new in RENAMED_FIELDS.get(name, {}).items() if old in data}
    for old, new in renames.items():
        if new in data:
            raise ConfigError(f"policy {name!r} config gives both {old!r} and {new!r} ({old!r} is the old name of "
                              f"{new!r}); give only {new!r}")
    return {renames.get(k, k): v for k, v in data.items()} if renames else data


COMPUTE_FIELDS: dict[str, tuple[str, ...]] = {
    "bind": ("backend", "scorer_amp", "scorer_recompute", "scorer_deterministic", "scorer_sampler", "scorer_fused_ce")}
"""Per policy, the config fields that say how it computes, not what: the same weights give the same results under
any of their values (up to float rounding), so a run resumes under other values (e.g. an older run trained with
backend "torch" under today's "auto")."""


def model_fields(name: str, data: dict[str, Any]) -> dict[str, Any]:
    """`data` (a policy-config dict or overrides) without policy `name`'s COMPUTE_FIELDS."""
    drop = COMPUTE_FIELDS.get(name, ())
    return {k: v for k, v in data.items() if k not in drop}


STORED_BEFORE: dict[str, Any] = {"chunk_stride": 1}
"""Fields added after checkpoints were first written, with the value a checkpoint that lacks them was trained
with; their defaults have changed since (BindConfig.chunk_stride: 2), so today's default would be wrong."""


def stored_config(name: str, data: dict[str, Any]) -> PolicyConfig:
    """The config of a policy-config dict as a checkpoint stores it: a field the checkpoint predates takes the
    value it was trained with (`STORED_BEFORE`), not today's default; otherwise as `config_from_dict`."""
    return config_from_dict(name, {**STORED_BEFORE, **data} if isinstance(data, dict) else data)


def config_from_dict(name: str, data: dict[str, Any] | PolicyConfig | None) -> PolicyConfig:
    """The config of policy `name` from a dict (unknown keys are an error), a config or None (defaults)."""
    if name not in CONFIGS:
        raise UnknownChoiceError("policy", name, CONFIGS)
    cls = CONFIGS[name]
    if data is None:
        return cls()
    if isinstance(data, PolicyConfig):
        if type(data) is not cls:
            raise ConfigError(f"policy {name!r} needs a {cls.__name__}, got a {type(data).__name__}")
        return data
    if not isinstance(data, dict):
        raise ConfigError(f"policy {name!r} config must be a dict or {cls.__name__}, got {type(data).__name__}")
    data = renamed_fields(name, data)
    valid = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - valid)
    if unknown:
        raise ConfigError(f"unknown {cls.__name__} field(s) {unknown}; valid fields: {', '.join(sorted(valid))}")
    data = dict(data)
    if isinstance(data.get("backbone"), dict):
        bvalid = {f.name for f in dataclasses.fields(BackboneConfig)}
        bunknown = sorted(set(data["backbone"]) - bvalid)
        if bunknown:
            raise ConfigError(f"unknown BackboneConfig field(s) {bunknown}; valid fields: {', '.join(sorted(bvalid))}")
        data["backbone"] = BackboneConfig(**data["backbone"])
    return cls(**data)


def height_range(stats: dict[str, Any], pad: float = Z_PAD) -> tuple[float, float]:
    """The data-driven height range (lo, hi) [m]: min and max of the TCP z (dim 2) of the state and of the
    action over the stats' frames, each moved out by `pad` * (max - min) (at least 1 mm, so constant heights
    still give a range), rounded outwards to Z_ROUND.

    Args:
        stats: Data stats as `policy.processing.compute_stats` / `EpisodeBuffer.stats` give them
            ({"state" | "action": {"min": (10,), "max": (10,), ...}}), over every valid frame of the demos.
        pad: Fraction of the span added on each side.
    """
    try:
        zs = [float(stats[k][f][2]) for k in ("state", "action") for f in ("min", "max")]
    except (KeyError, IndexError, TypeError) as e:
        raise ConfigError(f"data stats lack the TCP z (state/action min/max, dim 2): {e!r}") from None
    if not all(math.isfinite(z) for z in zs):
        raise ConfigError(f"data stats have non-finite TCP heights {zs}; cannot derive the height range")
    lo, hi = min(zs), max(zs)
    margin = max(pad * (hi - lo), 1e-3)
    # round(., 6) only drops float noise of the multiplication (the step is 1e-4, far above it)
    return (round(math.floor((lo - margin) / Z_ROUND) * Z_ROUND, 6),
            round(math.ceil((hi + margin) / Z_ROUND) * Z_ROUND, 6))


def needs_height_range(config: PolicyConfig) -> bool:
    """Whether `config` leaves its height range to the data (BIND's z_range None)."""
    return isinstance(config, BindConfig) and config.z_range is None


def with_height_range(config: PolicyConfig, z_range: tuple[float, float]) -> PolicyConfig:
    """`config` with `z_range` (lo, hi) [m] where it leaves the height range to the data; other configs as is."""
    if not needs_height_range(config):
        return config
    return dataclasses.replace(config, z_range=(float(z_range[0]), float(z_range[1])))


def with_task(config: PolicyConfig, task) -> PolicyConfig:
    """`config` with the task's camera names (view order) and gripper open/closed commands.

    Args:
        config: Any policy config.
        task: A `bindgen.types.SceneTask`.
    """
    lo, hi = sorted((float(task.gripper_closed), float(task.gripper_open)))
    updates: dict[str, Any] = {"views": tuple(task.cameras.names), "gripper_values": (lo, hi)}
    if isinstance(config, MotionTracksConfig) and config.track_view not in updates["views"]:
        updates["track_view"] = updates["views"][0]
    return dataclasses.replace(config, **updates)
