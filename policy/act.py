"""ACT-style global regression baseline: global token (+ state) -> MLP -> the chunk's actions.

The paper's "ACT (CLS -> XYZ)" head on the shared backbone: one MLP regresses the T x 10 normalized
actions (TCP position, 6-D rotation, gripper command) with an L1 (or MSE) loss that ignores padded
steps. Normalization (dataset stats) is done by `policy.processing.Processor`, outside the network;
predicted 6-D rotations are orthonormalized (Gram-Schmidt) before they are returned.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from policy.base import Policy, masked_mean, mlp, orthonormal_rot6d
from policy.config import ACTConfig


class ACTPolicy(Policy):
    """Global-token regression of the action chunk."""

    name = "act"
    uses_maps = False

    def __init__(self, config: ACTConfig):
        super().__init__(config)
        in_dim = self.backbone.token_dim + (config.state_dim if config.use_state else 0)
        self.head = mlp(in_dim, config.hidden, config.chunk * self.out_dim, dropout=config.dropout)

    out_dim = 10

    def _features(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        _, token = self.encode(batch)
        if self.config.use_state:
            token = torch.cat([token, self.processor.normalize("state", batch["state"].float())], -1)
        return token

    def _raw(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, T, out_dim) network output (normalized units)."""
        return self.head(self._features(batch)).unflatten(-1, (self.config.chunk, self.out_dim)).float()

    def _targets(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.processor.normalize("action", batch["action"].float())

    def _decode(self, raw: torch.Tensor, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        act = self.processor.unnormalize("action", raw)
        return {"pos": act[..., :3], "rot6d": orthonormal_rot6d(act[..., 3:9]), "gripper": act[..., 9]}

    def _loss(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        err = F.l1_loss(pred, target, reduction="none") if self.config.loss == "l1" else \
            F.mse_loss(pred, target, reduction="none")
        return err.mean(-1)  # (B, T)

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        self.check_batch(batch, train=True)
        raw = self._raw(batch)
        target = self._targets(batch)
        mask = ~batch["action_is_pad"]
        loss = masked_mean(self._loss(raw, target), mask)
        with torch.no_grad():
            pred = self._decode(raw, batch)
            action = batch["action"].float()
            pos_err = (pred["pos"] - action[..., :3]).norm(dim=-1)
            grip_err = (pred["gripper"] - action[..., 9]).abs()
        logs = {"loss": loss.detach(), "pos_err": masked_mean(pos_err, mask), "grip_err": masked_mean(grip_err, mask)}
        return loss, logs

    @torch.no_grad()
    def predict_action_chunk(self, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        self.check_batch(obs, train=False)
        return self._decode(self._raw(obs), obs)
