"""BIND: action prediction as classification over candidate EEF positions bound to image features.

Forward pass (paper, Sec. 3):

1. The shared backbone encodes every view into pixel-aligned feature maps F_k (B, N, C, h, w).
2. Candidate volume (`policy.bind_ops.candidate_volume`): each view's P x P pixel grid is unprojected
   along its rays to D heights z in `z_range` -> V = N * D * P * P world points (+ a validity mask:
   in front of the camera, inside the height range).
3. Binding + scoring (`policy.bind_ops.CandidateScorer`): every candidate is projected into every view,
   each F_k is bilinearly sampled there, the samples are concatenated with a 16-d sin/cos encoding
   of the candidate's height and passed through a small MLP -> phi (V, phi_dim); the logit of
   candidate v at chunk step t is <q_t, phi_v>.
4. Translation: cross-entropy of the logits against the nearest valid candidate of the ground-truth
   position (`policy.bind_ops.nearest_candidate`), padded steps ignored; argmax at inference.
5. Rotation and gripper: phi at the chunk's T chosen candidates (ground truth while training, the
   argmax at inference) is flattened (T * phi_dim) and an MLP outputs T * (rotation bins) +
   T * (gripper bins) logits (+ T * 3 sub-candidate offsets when `offset` is on).

Queries q_t (`BindConfig.query_cond`). The default "tcp_global" is the BIND reference's: no per-step
embedding; an MLP maps [every view's feature map sampled at the current TCP's projection
(`policy.bind_ops.gather_features`, as the candidates), the views' visibility flags of the TCP, the global
token, the gripper opening] to the T queries, so the queries see what the hand is at (the H100 ablation's
pick, `docs/results.md`). The others: a learned embedding per chunk step, plus (unless "none") an MLP of the
conditioning inputs (gripper opening, normalized state and/or global token) whose last layer starts at zero;
"gripper" (the earlier default) gives the head the grasp phase while staying invariant to object position and
camera viewpoint.

Rotation bins: Euler angles of R R_ref^T (see `policy.processing.RotationBins`); by default only yaw
about world z is binned (72 bins of 5 deg over the full turn), roll/pitch fixed at the top-down
reference. Gripper: `gripper_bins` evenly spaced commands over `gripper_values` (2 = closed/open).
"""

from __future__ import annotations

import contextlib

import torch
import torch.nn as nn
import torch.nn.functional as F

from bindgen.errors import ConfigError
from policy import bind_ops as ops
from policy.base import Policy, masked_mean, mlp
from policy.bind_ops import factored
from policy.config import FACTORED_BACKENDS, BindConfig
from policy.processing import GripperBins, RotationBins, fp32, rot6d_to_mat, rotation_angle


def _gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B, V, ...) indexed by idx (B, T) -> (B, T, ...)."""
    flat = x.reshape(x.shape[0], x.shape[1], -1)
    out = flat.gather(1, idx[..., None].expand(-1, -1, flat.shape[-1]))
    return out.reshape(idx.shape + x.shape[2:])


class BindPolicy(Policy):
    """The BIND action head on the shared backbone."""

    name = "bind"
    config: BindConfig

    uses_maps = True

    def __init__(self, config: BindConfig):
        if config.z_range is None:
            raise ConfigError("BindConfig.z_range = None (the height range from the training data) must be resolved "
                              "before the policy is built: give make_policy the data's stats, or an explicit z_range")
        self.uses_token = config.query_cond.startswith("global") or config.query_cond == "tcp_global"
        super().__init__(config)
        T, phi = config.chunk, config.phi_dim
        self.scorer = ops.CandidateScorer(
            n_views=config.n_views, feat_dim=self.backbone.feature_dim, hidden=config.scorer_hidden, out_dim=phi,
            pe_dim=config.pe_dim, z_lo=config.z_range[0], z_hi=config.z_range[1],
            backend="torch" if config.backend in (*FACTORED_BACKENDS, "auto") else config.backend)
        N, C, D = config.n_views, self.backbone.feature_dim, self.backbone.token_dim
        if config.query_cond == "tcp_global":
            # The reference's queries: an MLP's output, no per-step embedding (and no zero-initialized last
            # layer: there is nothing for it to start as a residual on).
            self.query_embed = None
            self.query_mlp = mlp(N * C + N + D + 1, (config.query_hidden,) * 2, T * phi)
        else:
            self.query_embed = nn.Parameter(torch.randn(T, phi) / phi ** 0.5)
            cond = {"none": 0, "gripper": 1, "state": config.state_dim, "global": D,
                    "global_state": D + config.state_dim}[config.query_cond]
            self.query_mlp = mlp(cond, (config.query_hidden,), T * phi, zero_last=True) if cond else None
        self.rot_bins = RotationBins(config.rot_bins, config.rot_range_deg, config.rot_reference)
        self.grip_bins = GripperBins(config.gripper_bins, config.gripper_values)
        self._n_rot, self._n_grip = self.rot_bins.n_logits, config.gripper_bins
        n_out = T * (self._n_rot + self._n_grip + (3 if config.offset else 0))
        self.head = mlp(T * phi, config.head_hidden, n_out)

    # ---------------------------------------------------------------------------------------
    # Pieces
    # ---------------------------------------------------------------------------------------

    @fp32
    def volume(self, K: torch.Tensor, T_w2c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Candidate volume of the batch's cameras: points (B, V, 3) [m], z (B, V) [m], valid (B, V)."""
        c = self.config
        return ops.candidate_volume(K, T_w2c, c.image_size, c.pixel_grid, c.n_heights, c.z_range[0], c.z_range[1],
                                    cam_margin=c.cam_margin, backend=self._ops(K))

    def tcp_features(self, state: torch.Tensor, feats: torch.Tensor, K: torch.Tensor,
                     T_w2c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Every view's feature map at the projection of the current TCP position, with the candidates' code.

        Args:
            state: (B, 10) proprio state; state[:, :3] is the TCP position [m], world frame.
            feats: (B, N, C, h, w) float feature maps.
            K, T_w2c: (B, N, 3, 3) intrinsics [px], (B, N, 4, 4) world -> camera extrinsics.

        Returns:
            samples (B, N * C) (view-major, bilinear; zeros where the TCP is outside a view) and
            valid (B, N) bool (the TCP projects inside the view, in front of the camera).
        """
        samples, valid = fp32(ops.gather_features)(state[:, None, :3].float(), feats, K, T_w2c,
                                                   self.config.image_size, backend=self._ops(feats))
        return samples[:, 0], valid[:, 0]

    def queries(self, token: torch.Tensor | None, state: torch.Tensor, feats: torch.Tensor | None = None,
                K: torch.Tensor | None = None, T_w2c: torch.Tensor | None = None) -> torch.Tensor:
        """(B, T, phi_dim) per-step queries (see module docstring); token is None unless query_cond uses it;
        feats (B, N, C, h, w) and the cameras K (B, N, 3, 3), T_w2c (B, N, 4, 4) are needed by "tcp_global"."""
        B = state.shape[0]
        cond = self.config.query_cond

        def grip():
            return self.processor.normalize("state", state[:, 9:10].float(), dims=slice(9, 10))

        if cond == "tcp_global":
            if feats is None or K is None or T_w2c is None:
                raise ValueError("query_cond 'tcp_global' needs the feature maps and the cameras")
            samples, valid = self.tcp_features(state, feats, K, T_w2c)
            x = torch.cat([samples, valid.to(samples.dtype), token.float(), grip()], -1)
            return self.query_mlp(x).unflatten(-1, (self.config.chunk, self.config.phi_dim))
        q = self.query_embed.expand(B, -1, -1)
        if self.query_mlp is None:
            return q
        parts = []
        if cond.startswith("global"):
            parts.append(token)
        if cond in ("state", "global_state"):
            parts.append(self.processor.normalize("state", state.float()))
        if cond == "gripper":
            parts.append(grip())
        return q + self.query_mlp(torch.cat(parts, -1)).unflatten(-1, q.shape[1:])

    def _heads(self, phi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """phi (B, T, phi_dim) at the chosen candidates -> rotation logits (B, T, n_rot), gripper logits
        (B, T, n_grip), offsets (B, T, 3) [m] or None."""
        T = self.config.chunk
        out = self.head(phi.flatten(1)).float()
        nr, ng = T * self._n_rot, T * self._n_grip
        rot = out[:, :nr].unflatten(-1, (T, self._n_rot))
        grip = out[:, nr:nr + ng].unflatten(-1, (T, self._n_grip))
        off = out[:, nr + ng:].unflatten(-1, (T, 3)) * self.config.offset_scale if self.config.offset else None
        return rot, grip, off

    def _score_inputs(self, batch: dict[str, torch.Tensor]):
        """What scoring takes: feats (B, N, C, h, w) float32, K, T_w2c, the candidate volume's points, z, valid
        and the queries (B, T, out_dim)."""
        K, T_w2c = self.cameras(batch)
        feats, token = self.encode(batch)
        feats = feats.float()  # the ops take one float dtype (autocast may give bf16 maps)
        points, z, valid = self.volume(K, T_w2c)
        q = self.queries(token, batch["state"], feats, K, T_w2c).float()
        return feats, K, T_w2c, points, z, valid, q

    def _score(self, batch: dict[str, torch.Tensor]):
        feats, K, T_w2c, points, z, valid, q = self._score_inputs(batch)
        return feats, K, T_w2c, points, z, valid, self._logits(feats, K, T_w2c, points, z, valid, q)

    def _logits(self, feats, K, T_w2c, points, z, valid, q) -> torch.Tensor:
        """(B, T, V) float32 logits of the candidate volume; invalid candidates get ops.INVALID_LOGIT (finite), so
        they are never chosen nor take mass."""
        c = self.config
        backend = self._backend(points)
        with self._scorer_precision(points):
            if backend in FACTORED_BACKENDS:
                return factored.score_volume(self.scorer, points, z, valid, feats, K, T_w2c, c.image_size, q,
                                             c.pixel_grid, c.n_heights, recompute=c.scorer_recompute,
                                             deterministic=c.scorer_deterministic, tiled=backend == "tiled",
                                             sampler=c.scorer_sampler, triton=backend == "triton")
            return self.scorer(points, z, valid, feats, K, T_w2c, c.image_size, q).float()

    def _translation_ce(self, batch, action):
        """The translation cross-entropy: (ce (B, T), its step mask (B, T), the target and argmax candidates (B, T),
        feats, K, T_w2c, points, z, valid). Backend "tiled" with scorer_fused_ce fuses it into the kernels (no
        (B, T, V) logits); every other path scores the logits and takes torch's cross-entropy."""
        c = self.config
        feats, K, T_w2c, points, z, valid, q = self._score_inputs(batch)
        # -1 where a sample has no valid candidate: those steps are masked
        target = fp32(ops.nearest_candidate)(points, action[..., :3], valid, backend=self._ops(points))
        mask = ~batch["action_is_pad"] & (target >= 0)
        target = target.clamp_min(0)
        if self._backend(points) == "tiled" and c.scorer_fused_ce:
            with self._scorer_precision(points):
                ce, pred_idx = factored.cross_entropy_volume(self.scorer, points, z, valid, feats, K, T_w2c,
                                                             c.image_size, q, c.pixel_grid, c.n_heights, target)
        else:
            logits = self._logits(feats, K, T_w2c, points, z, valid, q)
            B, T, V = logits.shape
            ce = F.cross_entropy(logits.reshape(B * T, V), target.reshape(-1), reduction="none").view(B, T)
            pred_idx = logits.detach().argmax(-1)
        return ce, mask, target, pred_idx, feats, K, T_w2c, points, z, valid

    def _phi_at(self, idx, points, z, feats, K, T_w2c) -> tuple[torch.Tensor, torch.Tensor]:
        """The candidates idx (B, T): their points (B, T, 3) and phi (B, T, phi_dim)."""
        p_sel, z_sel = _gather(points, idx), _gather(z, idx)
        with self._scorer_precision(points):
            phi = self.scorer.features_at(p_sel, z_sel, feats, K, T_w2c, self.config.image_size)
        return p_sel, phi

    def _execute(self, idx, points, z, feats, K, T_w2c) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """What the policy commands at the candidates idx (B, T): positions (B, T, 3) [m] (plus the predicted
        offsets, if any), rotation logits (B, T, n_rot) and gripper logits (B, T, n_grip) from phi there."""
        pos, phi = self._phi_at(idx, points, z, feats, K, T_w2c)
        rot_logits, grip_logits, off = self._heads(phi)
        return (pos if off is None else pos + off), rot_logits, grip_logits

    def _backend(self, x: torch.Tensor) -> str:
        """The scorer backend for tensors on x's device: `config.backend`, with "auto" resolved ("factored" on
        CUDA, "torch" elsewhere; see BindConfig.backend)."""
        b = self.config.backend
        return ("factored" if x.device.type == "cuda" else "torch") if b == "auto" else b

    def _ops(self, x: torch.Tensor) -> str:
        """The volume / gather / nearest-candidate ops' backend that goes with the scorer's: the Warp kernels
        for "warp" and "fused", the Warp kernels where they import for "factored" (else torch), torch for
        "torch"."""
        return {"torch": "torch", "factored": "auto", "triton": "auto"}.get(self._backend(x), "warp")  # "tiled": Warp

    def _scorer_precision(self, points: torch.Tensor):
        """Autocast context of the scorer: the trainer's (for its MLP) with `scorer_amp` (None: where the
        scorer runs "factored"), else float32 throughout. The scorer itself keeps projection, sampling and the
        query dot product in float32."""
        amp = self.config.scorer_amp
        if amp or (amp is None and self._backend(points) in FACTORED_BACKENDS):
            return contextlib.nullcontext()
        return torch.autocast(points.device.type, enabled=False)

    # ---------------------------------------------------------------------------------------
    # Training / inference
    # ---------------------------------------------------------------------------------------

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        self.check_batch(batch, train=True)
        c = self.config
        action = batch["action"].float()
        # (B, T) nearest valid candidate of each waypoint, its cross-entropy and the argmax
        ce, mask, target, pred_idx, feats, K, T_w2c, points, z, valid = self._translation_ce(batch, action)
        B, T = ce.shape
        loss_trans = masked_mean(ce, mask)

        # Teacher forcing: rotation/gripper (and offsets) from phi at the ground-truth candidates.
        p_tgt, phi = self._phi_at(target, points, z, feats, K, T_w2c)
        rot_logits, grip_logits, off = self._heads(phi)
        rot_tgt = self.rot_bins.encode(action[..., 3:9])  # (B, T, 3)
        loss_rot = ce.new_zeros(())
        for axis, lg in self.rot_bins.split_logits(rot_logits):
            ce_r = F.cross_entropy(lg.reshape(B * T, -1), rot_tgt[..., axis].reshape(-1), reduction="none")
            loss_rot = loss_rot + masked_mean(ce_r.view(B, T), mask)
        grip_tgt = self.grip_bins.encode(action[..., 9])
        ce_g = F.cross_entropy(grip_logits.reshape(B * T, -1), grip_tgt.reshape(-1), reduction="none").view(B, T)
        loss_grip = masked_mean(ce_g, mask)
        loss = loss_trans + c.rot_weight * loss_rot + c.gripper_weight * loss_grip
        logs = {"loss_trans": loss_trans.detach(), "loss_rot": loss_rot.detach(), "loss_grip": loss_grip.detach()}
        if off is not None:
            loss_off = masked_mean((off - (action[..., :3] - p_tgt)).abs().sum(-1) / c.offset_scale, mask)
            loss = loss + c.offset_weight * loss_off
            logs["loss_offset"] = loss_off.detach()

        with torch.no_grad():
            pred = _gather(points, pred_idx)
            logs["pos_err"] = masked_mean((pred - action[..., :3]).norm(dim=-1), mask)
            logs["quant_err"] = masked_mean((p_tgt - action[..., :3]).norm(dim=-1), mask)
            if off is not None:
                logs["quant_err_offset"] = masked_mean((p_tgt + off - action[..., :3]).norm(dim=-1), mask)
                executed = self._execute(pred_idx, points, z, feats, K, T_w2c)[0]  # what inference commands
                logs["pos_err_offset"] = masked_mean((executed - action[..., :3]).norm(dim=-1), mask)
            logs["rot_acc"] = masked_mean((self.rot_bins.argmax(rot_logits) == rot_tgt).all(-1).float(), mask)
            rot_q = rotation_angle(rot6d_to_mat(self.rot_bins.decode(rot_tgt)), rot6d_to_mat(action[..., 3:9]))
            logs["rot_quant_err"] = masked_mean(rot_q, mask)
            logs["grip_acc"] = masked_mean((grip_logits.argmax(-1) == grip_tgt).float(), mask)
            logs["valid_frac"] = valid.float().mean()
        logs["loss"] = loss.detach()
        return loss, logs

    @torch.no_grad()
    def predict_action_chunk(self, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Argmax candidates -> positions; rotation/gripper from phi there.

        Returns:
            pos (B, T, 3) [m], rot6d (B, T, 6), gripper (B, T) [command], plus for visualization the
            candidates (B, V, 3) [m], probs (B, T, V) (invalid candidates get probability ~0) and
            index (B, T) of the chosen candidates.
        """
        self.check_batch(obs, train=False)
        feats, K, T_w2c, points, z, valid, logits = self._score(obs)
        idx = logits.argmax(-1)
        pos, rot_logits, grip_logits = self._execute(idx, points, z, feats, K, T_w2c)
        return {
            "pos": pos,
            "rot6d": self.rot_bins.decode(self.rot_bins.argmax(rot_logits)),
            "gripper": self.grip_bins.decode(grip_logits.argmax(-1)),
            "candidates": points,
            "probs": logits.softmax(-1),
            "index": idx,
        }
