"""BIND's geometry ops and candidate scorers, with their torch reference and their Warp kernels.

What lives where:

* `constants`: MIN_DEPTH, PARALLEL_EPS, INVALID_LOGIT, the backend names (read by the reference and the kernels).
* `checks`: input validation (one ShapeError naming the tensor and its expected shape) and backend choice.
* `reference`: the pure-torch implementations (reference semantics; float64 / no-Warp path).
* `functional`: the public ops below (validate, then run `reference` or `warp_adapter`).
* `warp_adapter`: torch tensors -> Warp arrays (zero-copy), torch's stream, autograd Functions for the kernels.
* `scorer`: `CandidateScorer` (backends torch, warp, fused).
* `factored`: the factored scorer (`score_volume`, backend "factored"; `tiled=True`, backend "tiled": its
  per-candidate part on the Warp tile kernels of `kernels/tiled`; `triton=True`, backend "triton": on the Triton
  kernels of `triton_scorer`).
* `triton_scorer`: those Triton kernels (torch and Triton only, no Warp).
* `kernels/`: the Warp kernels (volume, gather, fused, tiled, nearest; `geometry` holds their shared functions).

Every op has a pure-torch implementation (``backend="torch"``, any float dtype, CPU or CUDA, differentiable by
autograd) and a Warp implementation (``backend="warp"``; the candidate scorer also has ``"fused"``), float32 only,
on CPU and CUDA, zero-copy on torch's current stream. ``backend="auto"`` picks Warp for float32 inputs when
``policy.bind_ops.kernels`` is importable, else torch. See docs/kernels.md for the kernel design and determinism.

Conventions (``bindgen.camera``): world = robot base frame; ``K`` (B, N, 3, 3) intrinsics in pixels of the image
of size ``image_size = (H, W)`` [px], pixel centers at ``i + 0.5``; ``T_w2c`` (B, N, 4, 4) world->camera (OpenCV:
+X right, +Y down, +Z forward). A feature map of size (h, w) covers the whole image: a point at image pixel
coordinates (u, v) is sampled at feature-map coordinates (u * w / W - 0.5, v * h / H - 0.5) (the
``grid_sample(align_corners=False)`` convention with ``x_n = 2u/W - 1``), bilinearly, with zero padding.

Public API:

* ``candidate_volume(K, T_w2c, image_size, grid, n_heights, z_lo, z_hi, cam_margin=0.05, *, backend="auto")``
  -> ``points`` (B, V, 3) [m], ``z`` (B, V) [m], ``valid`` (B, V) bool with V = N * D * P * P ordered
  (view, height, row j, column i). Pixel (i, j) of the P x P grid is the image point ((i + 0.5) W / P,
  (j + 0.5) H / P). Heights of view n are the bin centers ``z_lo + (d + 0.5) / D * span`` with
  ``span = max(min(z_hi, cam_z[n] - cam_margin) - z_lo, 0)`` (the BIND reference's per-view cap). A ray
  (nearly) parallel to the planes (``|dir_z| <= 1e-6 |dir|``) or meeting a plane at depth <= ``MIN_DEPTH`` gives
  ``valid=False`` and the placeholder point (cam_x, cam_y, z_d) (finite).
* ``height_encoding(z, z_lo, z_hi, dim=16)`` -> (..., dim): ``[sin(pi 2^k zn), cos(pi 2^k zn)]`` for
  k < dim / 2, ``zn = (z - z_lo) / (z_hi - z_lo)`` (sin block first, then cos block; the reference's layout).
* ``gather_features(points, feats, K, T_w2c, image_size, *, backend="auto", deterministic=True)`` ->
  ``(samples (B, V, N * C), valid (B, V, N) bool)``. ``feats`` is (B, N, C, h, w); its memory may be
  channel-first (contiguous) or channel-last (``feats_cl.permute(0, 1, 4, 2, 3)`` of a contiguous
  (B, N, h, w, C) tensor); the Warp kernels read any strides, and channel-last is the faster layout (see
  docs/kernels.md). ``valid[b, v, n]``: depth > ``MIN_DEPTH`` and 0 <= u < W, 0 <= v < H. Samples follow
  grid_sample exactly (a point just outside the image still gets its zero-padded partial sample), points
  behind the camera sample zero. Gradients flow to ``feats`` only. ``deterministic=True`` (the default) makes
  the Warp backward bit-reproducible run to run (sort-based gather instead of atomics); on an H100 it is also
  the faster one (docs/kernels.md), on the CPU ~20 % slower than ``False``'s shared-memory scatter.
* ``nearest_candidate(points, targets, valid=None, *, backend="auto")`` -> (B, T) int64: index of the nearest
  (Euclidean) valid candidate, the lowest index among exact ties, -1 where a sample has no valid candidate.
  Never materializes (B, T, V, 3).
* ``CandidateScorer(n_views, feat_dim, hidden=(64, 64), out_dim=32, pe_dim=16, z_lo=0.0, z_hi=0.5,
  backend="torch", deterministic=True)``: phi(x) = MLP([F_1(u_1) | ... | F_N(u_N) | pe(z)]) with GELU (exact
  erf) between layers, logits l[b, t, v] = <q[b, t], phi(x_v)>.
  ``forward(points, z, valid, feats, K, T_w2c, image_size, queries)`` -> logits (B, T, V), where invalid
  candidates (``valid`` False) get ``INVALID_LOGIT`` (-1e9, finite so a softmax never sees all -inf).
  ``features_at(points_sel (B, T, 3), z_sel (B, T), feats, K, T_w2c, image_size)`` -> phi (B, T, out_dim).
  Backends: "torch" (the reference path), "warp" (Warp gather + torch MLP), "fused" (one Warp kernel per pass,
  exactly two hidden layers; activations recomputed in the backward). `self.mlp` holds the layers in every case.

Errors: a bad tensor (shape, dtype, device, batch mismatch) raises one ``bindgen.errors.ShapeError`` naming the
tensor and the expected shape.
"""


from policy.bind_ops.constants import GATHER_BACKENDS, INVALID_LOGIT, MIN_DEPTH, PARALLEL_EPS, SCORER_BACKENDS
from policy.bind_ops.functional import candidate_volume, gather_features, height_encoding, nearest_candidate
from policy.bind_ops.scorer import CandidateScorer

__all__ = [
    "GATHER_BACKENDS",
    "INVALID_LOGIT",
    "MIN_DEPTH",
    "PARALLEL_EPS",
    "SCORER_BACKENDS",
    "CandidateScorer",
    "candidate_volume",
    "gather_features",
    "height_encoding",
    "nearest_candidate",
]
