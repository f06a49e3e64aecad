"""`CandidateScorer`: BIND's per-candidate MLP and the per-timestep dot-product logits (torch, warp and fused
backends; the factored one is `factored.score_volume`)."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from bindgen.errors import ConfigError, ShapeError, UnknownChoiceError
from policy.bind_ops.checks import _check, _check_cameras, _check_image_size, _float_dtypes
from policy.bind_ops.constants import INVALID_LOGIT, SCORER_BACKENDS
from policy.bind_ops.functional import gather_features, height_encoding
from policy.bind_ops.warp_adapter import _fused_weights, _WarpFusedScorer


class CandidateScorer(torch.nn.Module):
    """The per-candidate MLP of BIND and the per-timestep dot-product logits.

    phi(x) = MLP([F_1(u_1(x)) | ... | F_N(u_N(x)) | pe(z)]) in R^out_dim (Linear, GELU, ..., Linear), and
    l[b, t, v] = <q[b, t], phi(x_v)>. The layers are `self.mlp` (an nn.Sequential, like the reference's
    `voxel_mlp`), whatever the backend:

    * "torch": gather with grid_sample, concat, MLP, einsum (the reference implementation).
    * "warp": Warp gather kernel (B, V, N*C), then the same torch MLP.
    * "fused": premultiplied maps G_k = W1_k F_k (torch), then one Warp kernel projects, samples G_k, adds the
      height encoding through W1_pe and runs the rest of the MLP and the dot products; its backward recomputes
      activations. Nothing of size (B, V, N*C) or (B, V, hidden) is kept between forward and backward.

    Args:
        n_views: N.
        feat_dim: C, channels of each view's feature map.
        hidden: Hidden widths of the MLP.
        out_dim: Size of phi (= the query size).
        pe_dim: Height-encoding size.
        z_lo: Height-encoding range bottom [m].
        z_hi: Height-encoding range top [m].
        backend: "torch", "warp" or "fused".
        deterministic: Bit-reproducible backward for the Warp paths (default; also the faster one on an H100).
    """

    def __init__(
        self,
        n_views: int,
        feat_dim: int,
        hidden: Sequence[int] = (64, 64),
        out_dim: int = 32,
        pe_dim: int = 16,
        z_lo: float = 0.0,
        z_hi: float = 0.5,
        backend: str = "torch",
        deterministic: bool = True,
    ):
        super().__init__()
        if backend not in SCORER_BACKENDS:
            raise UnknownChoiceError("CandidateScorer backend", backend, SCORER_BACKENDS)
        if n_views <= 0 or feat_dim <= 0 or out_dim <= 0 or pe_dim <= 0 or pe_dim % 2 or not len(hidden):
            raise ShapeError(
                f"CandidateScorer: need n_views, feat_dim, out_dim > 0, an even pe_dim > 0 and >= 1 hidden layer; "
                f"got n_views={n_views}, feat_dim={feat_dim}, hidden={tuple(hidden)}, out_dim={out_dim}, "
                f"pe_dim={pe_dim}"
            )
        if backend == "fused" and len(hidden) != 2:
            raise ConfigError(f"CandidateScorer backend 'fused' needs exactly 2 hidden layers, got {tuple(hidden)}")
        self.n_views, self.feat_dim, self.out_dim, self.pe_dim = int(n_views), int(feat_dim), int(out_dim), pe_dim
        self.hidden = tuple(int(h) for h in hidden)
        self.z_lo, self.z_hi = float(z_lo), float(z_hi)
        self.backend = backend
        self.deterministic = bool(deterministic)
        layers: list[torch.nn.Module] = []
        widths = [self.n_views * self.feat_dim + pe_dim, *self.hidden]
        for a, b in zip(widths[:-1], widths[1:], strict=True):
            layers += [torch.nn.Linear(a, b), torch.nn.GELU()]
        layers.append(torch.nn.Linear(widths[-1], self.out_dim))
        self.mlp = torch.nn.Sequential(*layers)

    def _check_inputs(self, points, feats, K, T_w2c, dims, points_name="points"):
        dt = _float_dtypes(points) if isinstance(points, torch.Tensor) else None
        dev = points.device if isinstance(points, torch.Tensor) else None
        dims.update(N=self.n_views, C=self.feat_dim)
        _check(points_name, points, ("B", "V", 3), dims, dtype=dt, device=dev)
        _check("feats", feats, ("B", "N", "C", "h", "w"), dims, dtype=dt, device=dev)
        _check_cameras(K, T_w2c, dims, dtypes=dt, device=dev)
        return dt, dev

    def _phi(self, points, z, feats, K, T_w2c, image_size):
        """phi (B, V, out_dim). Geometry and sampling run in the inputs' dtype whatever the autocast state;
        only the MLP follows an enclosing autocast (its output may then be bf16)."""
        backend = "torch" if self.backend == "torch" or points.dtype != torch.float32 else "warp"
        with torch.autocast(points.device.type, enabled=False):
            samples, _ = gather_features(
                points, feats, K, T_w2c, image_size, backend=backend, deterministic=self.deterministic
            )
            x = torch.cat([samples, height_encoding(z, self.z_lo, self.z_hi, self.pe_dim)], dim=-1)
        return self.mlp(x)

    def check_score_inputs(self, points, z, valid, feats, K, T_w2c, image_size, queries) -> tuple[int, int]:
        """Validates `forward`'s arguments (one ShapeError naming the tensor and its expected shape); -> (H, W)."""
        H, W = _check_image_size(image_size)
        dims: dict[str, int] = {}
        dt, dev = self._check_inputs(points, feats, K, T_w2c, dims)
        _check("z", z, ("B", "V"), dims, dtype=dt, device=dev)
        _check("valid", valid, ("B", "V"), dims, dtype=torch.bool, device=dev)
        dims["D_out"] = self.out_dim
        _check("queries", queries, ("B", "T", "D_out"), dims, dtype=dt, device=dev)
        return H, W

    def forward(
        self,
        points: torch.Tensor,
        z: torch.Tensor,
        valid: torch.Tensor,
        feats: torch.Tensor,
        K: torch.Tensor,
        T_w2c: torch.Tensor,
        image_size: tuple[int, int],
        queries: torch.Tensor,
    ) -> torch.Tensor:
        """Scores every candidate for every timestep.

        Args:
            points: Candidates (B, V, 3) [m].
            z: Their heights (B, V) [m] (the height encoding's input).
            valid: (B, V) bool; invalid candidates get INVALID_LOGIT.
            feats: Feature maps (B, N, C, h, w).
            K: Intrinsics (B, N, 3, 3) [px].
            T_w2c: World->camera extrinsics (B, N, 4, 4).
            image_size: (H, W) [px].
            queries: Per-timestep queries (B, T, out_dim).

        Returns:
            logits (B, T, V).
        """
        self.check_score_inputs(points, z, valid, feats, K, T_w2c, image_size, queries)
        if self.backend == "fused" and points.dtype == torch.float32:
            G, params = _fused_weights(self, feats)
            z_span = max(self.z_hi - self.z_lo, 1e-6)
            return _WarpFusedScorer.apply(
                G,
                *params,
                queries,
                points,
                z,
                valid,
                K,
                T_w2c,
                _check_image_size(image_size),
                self.z_lo,
                z_span,
                self.deterministic,
            )
        phi = self._phi(points, z, feats, K, T_w2c, image_size)
        with torch.autocast(points.device.type, enabled=False):
            logits = torch.einsum("btc,bvc->btv", queries, phi.to(queries.dtype))
        return logits.masked_fill(~valid[:, None, :], INVALID_LOGIT)

    def features_at(
        self,
        points_sel: torch.Tensor,
        z_sel: torch.Tensor,
        feats: torch.Tensor,
        K: torch.Tensor,
        T_w2c: torch.Tensor,
        image_size: tuple[int, int],
    ) -> torch.Tensor:
        """phi at a few chosen candidates (e.g. the ground-truth or argmax one per timestep).

        Args:
            points_sel: (B, T, 3) [m].
            z_sel: (B, T) [m].
            feats, K, T_w2c, image_size: As in `forward`.

        Returns:
            phi (B, T, out_dim).
        """
        _check_image_size(image_size)
        dims: dict[str, int] = {}
        dt, dev = self._check_inputs(points_sel, feats, K, T_w2c, dims, points_name="points_sel")
        _check("z_sel", z_sel, ("B", "V"), dims, dtype=dt, device=dev)
        return self._phi(points_sel, z_sel, feats, K, T_w2c, image_size)
