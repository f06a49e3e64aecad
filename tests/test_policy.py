"""Policy models: configs, registry, processing, backbones, BIND / ACT / Motion Tracks / diffusion (CPU, tiny)."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from policy_fixtures import make_batch, obs_of, scene_camera, wrist_camera

from bindgen.camera import project  # noqa: E402
from bindgen.errors import ConfigError, ShapeError, UnknownChoiceError  # noqa: E402
from bindgen.rotation import mat_to_rot6d, quat_to_mat, rot6d_to_mat  # noqa: E402
from policy import POLICIES, make_policy  # noqa: E402
from policy.backbone import CNNBackbone, ViTBackbone  # noqa: E402
from policy.config import (  # noqa: E402
    ACTConfig,
    BackboneConfig,
    BindConfig,
    MotionTracksConfig,
    config_from_dict,
    config_to_dict,
    stored_config,
    with_task,
)
from policy.motion_tracks import lift_uvz, project_points  # noqa: E402
from policy.processing import (  # noqa: E402
    GripperBins,
    Processor,
    RotationBins,
    compute_stats,
    euler_zyx_to_mat,
    mat_to_euler_zyx,
)
from policy.processing import rot6d_to_mat as rot6d_to_mat_t  # noqa: E402

TINY_BACKBONE = dict(name="cnn", feature_dim=8, widths=(8, 16, 16), norm_groups=4, token_dim=16, stride=4)
TINY = {
    # a fixed height range and camera margin (the defaults before the data-driven range): the tests below were
    # set on this geometry (the tiny volume has near-ties that float noise breaks differently per backend)
    "bind": dict(pixel_grid=4, n_heights=4, scorer_hidden=(16,), phi_dim=8, head_hidden=(16,), query_hidden=16,
                 z_range=(0.0, 0.45), cam_margin=0.05),
    "act": dict(hidden=(32,)),
    "motion_tracks": dict(hidden=(32,)),
    "diffusion": dict(down_dims=(16, 32), n_groups=4, time_embed_dim=16, infer_steps=4, train_steps=20),
}
H = W = 32
T = 3


def tiny(name: str, **kw):
    cfg = dict(backbone=TINY_BACKBONE, image_size=(H, W), chunk=T, **TINY[name])
    cfg.update(kw)
    return cfg


def _warp_ok() -> bool:
    try:
        import policy.bind_ops.kernels  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.fixture(scope="module")
def batch():
    return make_batch(2, T, H, W, seed=0)


@pytest.fixture(scope="module")
def stats(batch):
    return compute_stats(batch["state"], batch["action"])


# ------------------------------------------------------------------------------------------------
# Configs and registry
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "cls, kwargs, field",
    [
        (BindConfig, dict(pixel_grid=0), "pixel_grid"),
        (BindConfig, dict(z_range=(0.4, 0.1)), "z_range"),
        (BindConfig, dict(rot_bins=(1, 1)), "rot_bins"),
        (BindConfig, dict(rot_reference=(1, 0, 0, 2, 0, 0)), "rot_reference"),
        (BindConfig, dict(backend="cuda"), "backend"),
        (BindConfig, dict(query_cond="everything"), "query_cond"),
        (BindConfig, dict(pe_dim=15), "pe_dim"),
        (BindConfig, dict(gripper_bins=1), "gripper_bins"),
        (BindConfig, dict(backend="fused", scorer_hidden=(64,)), "scorer_hidden"),
        (BindConfig, dict(backend="fused", scorer_amp=True), "scorer_amp"),
        (BindConfig, dict(backend="tiled", scorer_hidden=(64, 64, 64)), "scorer_hidden"),
        (BindConfig, dict(backend="tiled", views=("scene",)), "backend"),
        (BindConfig, dict(scorer_amp="yes"), "scorer_amp"),
        (BindConfig, dict(scorer_deterministic=1), "scorer_deterministic"),
        (BindConfig, dict(scorer_fused_ce="no"), "scorer_fused_ce"),
        (BindConfig, dict(scorer_sampler="bilinear"), "scorer_sampler"),
        (BindConfig, dict(image_size=(130, 128)), "image_size"),
        (ACTConfig, dict(dropout=1.5), "dropout"),
        (ACTConfig, dict(loss="huber"), "loss"),
        (ACTConfig, dict(views=("scene", "scene")), "views"),
        (MotionTracksConfig, dict(track_view="top"), "track_view"),
        (BackboneConfig, dict(name="resnet"), "name"),
        (BackboneConfig, dict(stride=3), "stride"),
        (BackboneConfig, dict(norm_groups=5), "norm_groups"),
        (BackboneConfig, dict(feature_dim=-1), "feature_dim"),
    ],
)
def test_bad_config_names_the_field(cls, kwargs, field):
    with pytest.raises(ConfigError) as e:
        cls(**kwargs)
    msg = str(e.value)
    assert field in msg, msg
    assert repr(next(iter(kwargs.values())))[:6] in msg or "unknown" in msg, msg


def test_unknown_choice_lists_valid_options():
    with pytest.raises(UnknownChoiceError) as e:
        BindConfig(backend="cuda")
    assert "torch" in str(e.value) and "fused" in str(e.value)


def test_make_policy_unknown_name_lists_choices():
    with pytest.raises(UnknownChoiceError) as e:
        make_policy("dp")
    msg = str(e.value)
    assert "'dp'" in msg
    for name in POLICIES:
        assert name in msg


def test_config_dict_round_trip_and_unknown_fields():
    cfg = BindConfig(pixel_grid=8, n_heights=6, backbone=BackboneConfig(feature_dim=16, widths=(16, 32)))
    d = config_to_dict(cfg)
    assert isinstance(d["backbone"], dict) and isinstance(d["rot_range_deg"], tuple)
    back = config_from_dict("bind", d)
    assert back == cfg
    # JSON-like lists come back as tuples.
    d2 = dict(d, scorer_hidden=[32, 32], rot_range_deg=[[-10, 10], [-10, 10], [-180, 180]])
    assert config_from_dict("bind", d2).scorer_hidden == (32, 32)
    with pytest.raises(ConfigError, match="gird"):
        config_from_dict("bind", {"gird": 8})
    with pytest.raises(ConfigError, match="featuredim"):
        config_from_dict("act", {"backbone": {"featuredim": 8}})
    with pytest.raises(ConfigError, match="BindConfig"):
        config_from_dict("bind", ACTConfig())


def test_with_task_takes_cameras_and_gripper_commands():
    from scenes import get_scene

    task = get_scene("cube")
    cfg = with_task(MotionTracksConfig(), task)
    assert cfg.views == task.cameras.names
    assert cfg.gripper_values == (min(task.gripper_open, task.gripper_closed), max(task.gripper_open,
                                                                                  task.gripper_closed))
    assert cfg.track_view == task.cameras.scene_camera


# ------------------------------------------------------------------------------------------------
# Processing
# ------------------------------------------------------------------------------------------------


def test_torch_rotations_match_bindgen_rotation():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(64, 4))
    m = quat_to_mat(q)
    r6 = mat_to_rot6d(m) + rng.normal(scale=0.05, size=(64, 6))  # not orthonormal: Gram-Schmidt must match
    ref = rot6d_to_mat(r6)
    got = rot6d_to_mat_t(torch.tensor(r6)).numpy()
    np.testing.assert_allclose(got, ref, atol=1e-12)
    ang = torch.tensor(rng.uniform([-3, -1.5, -3], [3, 1.5, 3], size=(64, 3)))
    np.testing.assert_allclose(mat_to_euler_zyx(euler_zyx_to_mat(ang)).numpy(), ang.numpy(), atol=1e-9)
    # Rz(yaw) by hand
    yaw = torch.tensor([0.3], dtype=torch.float64)
    Rz = euler_zyx_to_mat(torch.stack([torch.zeros(1, dtype=torch.float64), torch.zeros(1, dtype=torch.float64),
                                       yaw], -1))[0]
    np.testing.assert_allclose(Rz.numpy(), [[math.cos(0.3), -math.sin(0.3), 0], [math.sin(0.3), math.cos(0.3), 0],
                                            [0, 0, 1]], atol=1e-12)


def test_rotation_bins_round_trip_within_half_bin():
    cfg = BindConfig()
    bins = RotationBins(cfg.rot_bins, cfg.rot_range_deg, cfg.rot_reference)
    assert bins.n_logits == 72 and bins.active == (2,)
    yaw = torch.linspace(-math.pi, math.pi, 1001)
    ref = rot6d_to_mat_t(torch.tensor(cfg.rot_reference))
    zeros = torch.zeros_like(yaw)
    R = euler_zyx_to_mat(torch.stack([zeros, zeros, yaw], -1)) @ ref
    r6 = torch.cat([R[..., :, 0], R[..., :, 1]], -1)
    idx = bins.encode(r6)
    assert (idx[:, :2] == 0).all()
    dec = rot6d_to_mat_t(bins.decode(idx))
    err = torch.rad2deg(torch.arccos((((dec * R).sum((-2, -1)) - 1) / 2).clamp(-1, 1)))
    assert err.max() <= 2.5 + 1e-3  # 72 bins over a full turn: 5 deg wide
    # Bin centers decode exactly and wrap: yaw = -pi and +pi are the same bin.
    assert idx[0, 2] == idx[-1, 2] == 0
    centers = torch.stack([torch.zeros(72, dtype=torch.long), torch.zeros(72, dtype=torch.long), torch.arange(72)], -1)
    assert (bins.encode(bins.decode(centers)) == centers).all()


def test_rotation_bins_non_wrapping_ranges_clamp_and_include_ends():
    bins = RotationBins((5, 3, 7), ((-20, 20), (-10, 10), (-45, 45)), (1, 0, 0, 0, 1, 0))
    ang = torch.deg2rad(torch.tensor([[-20.0, 10.0, 45.0], [20.0, -10.0, -45.0], [0.0, 0.0, 0.0], [60.0, 0.0, -80.0]]))
    idx = bins.encode(torch.cat([euler_zyx_to_mat(ang)[..., :, 0], euler_zyx_to_mat(ang)[..., :, 1]], -1))
    assert idx.tolist() == [[0, 2, 6], [4, 0, 0], [2, 1, 3], [4, 1, 0]]
    logits = torch.zeros(2, bins.n_logits)
    logits[0, 1] = logits[0, 5 + 2] = logits[0, 8 + 4] = 1.0
    assert bins.argmax(logits)[0].tolist() == [1, 2, 4]


def test_gripper_bins():
    g = GripperBins(2, (0.0, 0.08))
    x = torch.tensor([0.0, 0.08, 0.03, 0.05, -1.0])
    assert g.encode(x).tolist() == [0, 1, 0, 1, 0]
    assert g.decode(torch.tensor([0, 1])).tolist() == pytest.approx([0.0, 0.08])


@pytest.mark.parametrize("mode", ["mean_std", "min_max"])
def test_processor_normalization_and_checkpoint(batch, stats, mode):
    p = Processor(mode=mode)
    with pytest.raises(ConfigError, match="stats"):
        p.normalize("action", batch["action"])
    p.set_stats(stats)
    a = batch["action"]
    n = p.normalize("action", a)
    np.testing.assert_allclose(p.unnormalize("action", n).numpy(), a.numpy(), atol=1e-6)
    flat = n.reshape(-1, 10)
    varying = torch.tensor(stats["action"]["std"]) > 1e-2
    if mode == "mean_std":
        np.testing.assert_allclose(flat.mean(0).numpy(), 0.0, atol=1e-5)
        np.testing.assert_allclose(flat.std(0, unbiased=False)[varying].numpy(), 1.0, atol=1e-4)
    else:
        np.testing.assert_allclose(flat.amin(0)[varying].numpy(), -1.0, atol=1e-5)
        np.testing.assert_allclose(flat.amax(0)[varying].numpy(), 1.0, atol=1e-5)
    assert torch.isfinite(n).all()  # constant dims (std 0) are floored, not divided by 0
    # Sliced dims match the full normalization.
    np.testing.assert_allclose(p.normalize("action", a[..., 3:], dims=slice(3, 10)).numpy(), n[..., 3:].numpy())
    # The stats travel in the state_dict.
    q = Processor(mode=mode)
    assert not q.has_stats
    q.load_state_dict(p.state_dict())
    assert q.has_stats
    np.testing.assert_allclose(q.normalize("action", a).numpy(), n.numpy())


def test_processor_images():
    p = Processor()
    img = torch.zeros(1, 2, 4, 6, 3, dtype=torch.uint8)
    img[0, 1, 2, 3] = torch.tensor([255, 0, 128], dtype=torch.uint8)
    x = p.images(img, (4, 6))
    assert x.shape == (1, 2, 3, 4, 6)
    assert x[0, 1, :, 2, 3].tolist() == pytest.approx([(1 - 0.485) / 0.229, (0 - 0.456) / 0.224,
                                                       (128 / 255 - 0.406) / 0.225], abs=1e-5)
    with pytest.raises(ShapeError, match="configured"):
        p.images(img, (8, 8))


def test_compute_stats_ignores_padding():
    state = torch.zeros(2, 10)
    action = torch.zeros(2, 3, 10)
    action[:, :, 0] = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 1000.0]])
    pad = torch.tensor([[False, False, False], [False, False, True]])
    s = compute_stats(state, action, pad)
    assert s["action"]["max"][0] == 5.0 and s["action"]["mean"][0] == pytest.approx(3.0)


# ------------------------------------------------------------------------------------------------
# Backbones
# ------------------------------------------------------------------------------------------------


def test_cnn_feature_maps_are_pixel_aligned():
    """Feature pixel (i, j) is centered on image point ((i + .5) s, (j + .5) s) (bindgen.camera convention).

    With identity activations/norms and uniform positive weights the CNN is a linear, shift-equivariant
    filter bank away from the borders; the centroid of the input-gradient of one feature pixel is where
    that pixel "looks". Kernel-3 stride-2 downsampling would put it 1.5 px off at stride 4.
    """
    cfg = BackboneConfig(feature_dim=8, widths=(8, 8, 8), norm_groups=4, stride=4, token_dim=8)
    net = CNNBackbone(cfg, n_views=1).double()
    for m in list(net.modules()):
        for child_name, child in list(m.named_children()):
            if isinstance(child, (torch.nn.GELU, torch.nn.GroupNorm)):
                setattr(m, child_name, torch.nn.Identity())
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.Conv2d):
                m.weight.fill_(1.0 / m.weight[0].numel())
                if m.bias is not None:
                    m.bias.zero_()
    x = torch.zeros(1, 1, 3, 128, 128, dtype=torch.float64, requires_grad=True)
    feats, _ = net(x)
    assert feats.shape == (1, 1, 8, 32, 32)
    coords = torch.arange(128, dtype=torch.float64) + 0.5  # pixel centers
    for i, j in [(16, 16), (15, 17), (17, 14)]:
        g, = torch.autograd.grad(feats[0, 0, :, j, i].sum(), x, retain_graph=True)
        w = g[0, 0].sum(0)
        assert (w >= 0).all() and w[0].abs().sum() == 0 and w[:, 0].abs().sum() == 0  # no border effects
        cu = (w.sum(0) * coords).sum() / w.sum()
        cv = (w.sum(1) * coords).sum() / w.sum()
        assert cu.item() == pytest.approx((i + 0.5) * 4, abs=1e-9)
        assert cv.item() == pytest.approx((j + 0.5) * 4, abs=1e-9)


class _FakeTimmViT(torch.nn.Module):
    """Minimal timm-like ViT: patchify conv, 1 class + 2 register tokens, one transformer layer."""

    def __init__(self, patch=8, dim=24):
        super().__init__()
        self.patch_embed = torch.nn.Module()
        self.patch_embed.patch_size = (patch, patch)
        self.patch_embed.proj = torch.nn.Conv2d(3, dim, patch, stride=patch)
        self.prefix = torch.nn.Parameter(torch.randn(1, 3, dim))
        self.block = torch.nn.TransformerEncoderLayer(dim, 2, 48, batch_first=True)
        self.num_prefix_tokens, self.embed_dim = 3, dim

    def forward_features(self, x):
        t = self.patch_embed.proj(x).flatten(2).transpose(1, 2)
        return self.block(torch.cat([self.prefix.expand(len(x), -1, -1), t], 1))


def test_vit_backbone_maps_and_gradients():
    cfg = BackboneConfig(name="vit", feature_dim=8, stride=4, token_dim=12, vit_input_size=32)
    net = ViTBackbone(cfg, n_views=2, image_size=(H, W), model=_FakeTimmViT())
    x = torch.randn(3, 2, 3, H, W)
    feats, tok = net(x)
    assert feats.shape == (3, 2, 8, H // 4, W // 4) and tok.shape == (3, 12)
    (feats.square().mean() + tok.square().mean()).backward()
    assert net.vit.patch_embed.proj.weight.grad.abs().sum() > 0  # the encoder trains end to end
    assert net.view_embed.grad.abs().sum() > 0
    # A patch's pixels only affect its own token: the map of an image changed in one patch changes
    # most where that patch is (alignment of the 4 x 4 token grid with the 8 x 8 map).
    with torch.no_grad():
        net.vit.block = torch.nn.Identity()
        x2 = x.clone()
        x2[0, 0, :, 16:24, 8:16] += 5.0  # patch row 2, column 1
        d = (net(x2)[0] - net(x)[0])[0, 0].abs().sum(0)
        j, i = divmod(int(d.argmax()), d.shape[1])
        assert 4 <= j <= 5 and 2 <= i <= 3


def test_vit_errors_name_the_problem(tmp_path):
    missing = tmp_path / "dinov3_vits16.pth"
    with pytest.raises(ConfigError, match="dinov3_vits16.pth"):
        ViTBackbone(BackboneConfig(name="vit", pretrained_path=str(missing)), 2, (H, W))
    try:
        import timm  # noqa: F401
    except ImportError:
        with pytest.raises(ConfigError, match="timm"):
            ViTBackbone(BackboneConfig(name="vit"), 2, (H, W))
        missing.write_bytes(b"")
        with pytest.raises(ConfigError, match="timm"):
            ViTBackbone(BackboneConfig(name="vit", pretrained_path=str(missing)), 2, (H, W))


# ------------------------------------------------------------------------------------------------
# All policies: shapes, finite loss, end-to-end gradients
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name, extra", [
    ("bind", {}),
    ("bind", dict(query_cond="global_state", offset=True, rot_bins=(3, 3, 12))),
    ("bind", dict(query_cond="none")),
    ("bind", dict(query_cond="tcp_global")),
    ("act", {}),
    ("act", dict(use_state=False, loss="mse")),
    ("motion_tracks", {}),
    ("diffusion", {}),
    ("diffusion", dict(prediction="epsilon", beta_schedule="linear", use_state=False, eta=1.0)),
])
def test_policy_shapes_loss_and_backbone_grads(batch, stats, name, extra):
    torch.manual_seed(0)
    pol = make_policy(name, tiny(name, **extra), stats=stats)
    pol.train()
    loss, logs = pol(batch)
    assert loss.dim() == 0 and torch.isfinite(loss) and loss > 0
    for k, v in logs.items():
        assert isinstance(v, torch.Tensor) and v.dim() == 0 and not v.requires_grad and torch.isfinite(v), k
    assert logs["loss"] == loss.detach()
    loss.backward()
    # Every parameter (backbone included: end to end) gets a gradient; DDP needs no unused parameters.
    no_grad = [n for n, p in pol.named_parameters() if p.grad is None]
    assert not no_grad, no_grad
    assert pol.backbone.stem[0].weight.grad.abs().sum() > 0
    assert pol.backbone.view_embed.grad.abs().sum() > 0
    pol.eval()
    out = pol.predict_action_chunk(obs_of(batch))
    assert out["pos"].shape == (2, T, 3) and out["rot6d"].shape == (2, T, 6) and out["gripper"].shape == (2, T)
    R = rot6d_to_mat_t(out["rot6d"])
    np.testing.assert_allclose((R.transpose(-1, -2) @ R).detach().numpy(), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-5)
    np.testing.assert_allclose(out["rot6d"].numpy(), torch.cat([R[..., :, 0], R[..., :, 1]], -1).numpy(), atol=1e-6)
    assert all(torch.isfinite(v).all() for v in out.values() if v.is_floating_point())
    if name == "bind":
        V = pol.config.n_candidates
        assert out["candidates"].shape == (2, V, 3) and out["probs"].shape == (2, T, V)
        np.testing.assert_allclose(out["probs"].sum(-1).numpy(), 1.0, atol=1e-5)
        g = out["gripper"]
        assert ((g == 0.0) | ((g - 0.08).abs() < 1e-7)).all()  # decoded bins are the two commands


def test_padded_steps_do_not_count(batch, stats):
    """Garbage in a padded step leaves the loss unchanged; unpadding it changes it.

    BIND's rotation/gripper head reads phi at all T ground-truth candidates (flattened), so a padded
    step's *position* still feeds that head's input (the batch contract repeats the last frame there);
    its translation loss and every loss on rotation/gripper targets ignore the step.
    """
    torch.manual_seed(0)
    assert batch["action_is_pad"][0, -1]
    for name in POLICIES:
        pol = make_policy(name, tiny(name), stats=stats).eval()  # eval: no dropout
        key = "loss_trans" if name == "bind" else "loss"
        torch.manual_seed(1)  # the same diffusion noise and levels in every call
        l1, logs1 = pol(batch)
        for dims in (slice(3, 10), slice(0, 3)):
            b2 = dict(batch)
            b2["action"] = batch["action"].clone()
            b2["action"][0, -1, dims] += 0.37  # garbage on the padded step
            torch.manual_seed(1)
            l2, logs2 = pol(b2)
            if dims.start == 3:
                assert l2.item() == pytest.approx(l1.item(), rel=1e-6), name
            assert logs2[key].item() == pytest.approx(logs1[key].item(), rel=1e-6), name
            b2["action_is_pad"] = torch.zeros_like(batch["action_is_pad"])
            torch.manual_seed(1)
            l3, _ = pol(b2)
            assert abs(l3.item() - l1.item()) > 1e-3, name


def test_bad_batch_shape_is_named(batch, stats):
    pol = make_policy("act", tiny("act"), stats=stats)
    with pytest.raises(ShapeError, match="intrinsics"):
        pol({**batch, "intrinsics": batch["intrinsics"][:, :1]})
    with pytest.raises(ShapeError, match="action_is_pad"):
        pol({k: v for k, v in batch.items() if k != "action_is_pad"})
    with pytest.raises(ShapeError, match="uint8"):
        pol({**batch, "images": batch["images"].float()})


def test_policy_needs_stats_when_it_normalizes(batch):
    pol = make_policy("act", tiny("act"))
    with pytest.raises(ConfigError, match="stats"):
        pol(batch)
    pol = make_policy("bind", tiny("bind", query_cond="none"))  # BIND without state conditioning needs none
    loss, _ = pol(batch)
    assert torch.isfinite(loss)


def _bruteforce_tcp_samples(state, feats, K, T_w2c, H, W):
    """(B, N, C) bilinear samples of every view's map at the TCP, by hand: x_cam = R p + t, (u, v) = K x_cam / z,
    then F.grid_sample at (2u/W - 1, 2v/H - 1) (pixel centers at i + 0.5, align_corners=False); 0 behind a camera."""
    B, N, C = feats.shape[:3]
    out = torch.zeros(B, N, C, dtype=torch.float64)
    inside = torch.zeros(B, N, dtype=torch.bool)
    for b in range(B):
        p = state[b, :3].double()
        for n in range(N):
            R, t = T_w2c[b, n, :3, :3].double(), T_w2c[b, n, :3, 3].double()
            x = R @ p + t
            if x[2] <= 0:
                continue
            uvw = K[b, n].double() @ x
            u, v = (uvw[0] / uvw[2]).item(), (uvw[1] / uvw[2]).item()
            inside[b, n] = 0 <= u < W and 0 <= v < H
            grid = torch.tensor([[[[2 * u / W - 1, 2 * v / H - 1]]]], dtype=torch.float64)
            out[b, n] = torch.nn.functional.grid_sample(feats[b, n][None].double(), grid, mode="bilinear",
                                                        padding_mode="zeros", align_corners=False)[0, :, 0, 0]
    return out, inside


@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_tcp_global_queries_sample_the_tcp_projection(batch, stats, backend):
    """query_cond="tcp_global": the MLP's input is every view's map sampled at the TCP's projection (equal to a
    projection and grid_sample by hand), and the queries' gradient reaches the maps only around that point."""
    if backend == "warp" and not _warp_ok():
        pytest.skip("Warp kernels (policy.bind_ops.kernels) not importable")
    torch.manual_seed(0)
    pol = make_policy("bind", tiny("bind", query_cond="tcp_global", backend=backend), stats=stats)
    assert pol.uses_token and pol.query_embed is None and pol.backbone.token is not None
    K, Tw = pol.cameras(batch)
    state = batch["state"].clone()
    state[1, :3] = torch.tensor([0.45, 0.6, 0.1])  # outside the scene view: zero sample, flag False
    B, N, C, h, w = 2, 2, pol.backbone.feature_dim, H // 4, W // 4
    feats = torch.randn(B, N, C, h, w, requires_grad=True)
    samples, valid = pol.tcp_features(state, feats, K, Tw)
    want, inside = _bruteforce_tcp_samples(state, feats.detach(), K, Tw, H, W)
    assert samples.shape == (B, N * C) and valid.shape == (B, N)
    torch.testing.assert_close(samples.double(), want.reshape(B, N * C), atol=1e-5, rtol=1e-5)
    assert valid.tolist() == inside.tolist() and inside[0].all() and not inside[1, 0]
    assert want[0].abs().sum() > 0 and want[1, 0].abs().sum() == 0
    # The queries are (B, T, phi_dim) and differentiable in the maps: only the texels around the TCP get a gradient.
    token = torch.randn(B, pol.backbone.token_dim)
    q = pol.queries(token, state, feats, K, Tw)
    assert q.shape == (B, T, pol.config.phi_dim) and torch.isfinite(q).all()
    q.square().sum().backward()
    g = feats.grad.abs().sum(2)  # (B, N, h, w)
    assert g[0, 0].sum() > 0 and g[0, 1].sum() > 0 and g[1, 0].sum() == 0
    assert ((g[0] > 0).flatten(1).sum(1) <= 4).all()  # bilinear: at most the 4 neighbouring texels
    # The queries move with what the map shows at the TCP (not a fixed per-step vector).
    with torch.no_grad():
        f2 = feats.detach().clone()
        f2[0, 0] += 1.0
        assert (pol.queries(token, state, f2, K, Tw)[0] - q[0]).abs().max() > 1e-6
        torch.testing.assert_close(pol.queries(token, state, f2, K, Tw)[1], q[1])


def test_old_style_bind_config_dict_loads_unchanged(batch, stats):
    """A checkpoint's policy config from before the data-driven height range (explicit z_range, cam_margin 0.05,
    query_cond "gripper", as lists from JSON) builds the same module and keeps its numbers."""
    old = config_to_dict(BindConfig(**tiny("bind", query_cond="gripper")))
    old = json.loads(json.dumps(old))  # as stored: lists, not tuples
    assert old["z_range"] == [0.0, 0.45] and old["cam_margin"] == 0.05
    torch.manual_seed(0)
    a = make_policy("bind", old, stats=stats).eval()
    assert a.config.z_range == (0.0, 0.45) and a.config.cam_margin == 0.05 and a.config.query_cond == "gripper"
    assert "query_embed" in a.state_dict() and a.scorer.z_lo == 0.0 and a.scorer.z_hi == 0.45
    b = make_policy("bind", config_from_dict("bind", old)).eval()
    b.load_state_dict(a.state_dict())  # the same parameter names and shapes
    pa, pb = a.predict_action_chunk(obs_of(batch)), b.predict_action_chunk(obs_of(batch))
    torch.testing.assert_close(pb["probs"], pa["probs"])


def test_stored_config_keeps_what_a_checkpoint_was_trained_with():
    """BIND's defaults are chunk_stride 2 and query_cond "tcp_global" now; a stored config from before the
    chunk_stride field (no key) was trained with 1 and loads with 1, one that names a field keeps it, and a new
    config takes today's defaults."""
    old = json.loads(json.dumps(config_to_dict(BindConfig(**tiny("bind", query_cond="gripper")))))
    assert old["chunk_stride"] == 2
    kept = stored_config("bind", old)
    assert kept.chunk_stride == 2 and kept.query_cond == "gripper"
    del old["chunk_stride"]  # as written before the field existed
    assert stored_config("bind", old).chunk_stride == 1
    assert config_from_dict("bind", {}).chunk_stride == 2 and config_from_dict("bind", {}).query_cond == "tcp_global"
    assert stored_config("act", {}).chunk_stride == 1 and config_from_dict("act", {}).chunk_stride == 1


def test_checkpoint_round_trip_same_predictions(batch, stats):
    torch.manual_seed(0)
    for name in POLICIES:
        a = make_policy(name, tiny(name), stats=stats).eval()
        b = make_policy(name, config_from_dict(name, config_to_dict(a.config))).eval()
        b.load_state_dict(a.state_dict())
        pa, pb = a.predict_action_chunk(obs_of(batch)), b.predict_action_chunk(obs_of(batch))
        for k in ("pos", "rot6d", "gripper"):
            torch.testing.assert_close(pa[k], pb[k])


def test_select_action_queue_and_reset(batch, stats):
    pol = make_policy("act", tiny("act"), stats=stats).eval()
    chunk = pol.predict_action_chunk(obs_of(batch))
    calls = []
    orig = pol.predict_action_chunk

    def counting(obs):
        calls.append(1)
        return orig(obs)

    pol.predict_action_chunk = counting
    steps = [pol.select_action(obs_of(batch)) for _ in range(T + 1)]
    assert len(calls) == 2  # one chunk of T steps, then a new chunk
    for t in range(T):
        torch.testing.assert_close(steps[t]["pos"], chunk["pos"][:, t])
    pol.reset()
    pol.select_action(obs_of(batch))
    assert len(calls) == 3


# ------------------------------------------------------------------------------------------------
# Motion Tracks
# ------------------------------------------------------------------------------------------------


def test_motion_tracks_project_matches_bindgen_and_lift_recovers_points():
    rng = np.random.default_rng(1)
    Ks, Ts = scene_camera(128, 128, azimuth_deg=30.0, elevation_deg=50.0)
    Kw, Tw = wrist_camera(np.array([0.45, 0.05, 0.2]), 128, 128)
    K = torch.tensor(np.stack([Ks, Kw]), dtype=torch.float64)
    Tt = torch.tensor(np.stack([Ts, Tw]), dtype=torch.float64)
    pts = np.stack([rng.uniform(0.3, 0.6, 100), rng.uniform(-0.2, 0.2, 100), rng.uniform(0.0, 0.15, 100)], -1)
    P = torch.tensor(np.stack([pts, pts]))
    uv, depth = project_points(P, K, Tt)
    for n in range(2):
        uv_ref, d_ref = project(pts, K[n].numpy(), Tt[n].numpy())
        np.testing.assert_allclose(uv[n].numpy(), uv_ref, atol=1e-9)
        np.testing.assert_allclose(depth[n].numpy(), d_ref, atol=1e-12)
    back = lift_uvz(uv, P[..., 2], K, Tt)
    assert (back - P).abs().max() < 1e-9
    # float32, as in the policy: still well under 0.1 mm.
    back32 = lift_uvz(uv.float(), P[..., 2].float(), K.float(), Tt.float())
    assert (back32.double() - P).norm(dim=-1).max() < 1e-4


def test_motion_tracks_targets_decode_to_ground_truth(batch, stats):
    """Feeding the exact targets through the decoder returns the ground-truth positions and gripper."""
    pol = make_policy("motion_tracks", tiny("motion_tracks"), stats=stats)
    target = pol._targets(batch)
    out = pol._decode(target, batch)
    assert (out["pos"] - batch["action"][..., :3]).norm(dim=-1).max() < 1e-4
    torch.testing.assert_close(out["gripper"], batch["action"][..., 9], atol=1e-5, rtol=0)
    # (u, v) targets are the normalized projections into the scene view.
    uv_ref, _ = project(batch["action"][0, :, :3].numpy(), batch["intrinsics"][0, 0].numpy(),
                        batch["extrinsics"][0, 0].numpy())
    np.testing.assert_allclose(target[0, :, :2].numpy(), uv_ref / np.array([W, H]) * 2 - 1, atol=1e-5)


def test_act_targets_decode_to_ground_truth(batch, stats):
    pol = make_policy("act", tiny("act"), stats=stats)
    out = pol._decode(pol._targets(batch), batch)
    torch.testing.assert_close(out["pos"], batch["action"][..., :3], atol=1e-5, rtol=0)
    torch.testing.assert_close(out["rot6d"], batch["action"][..., 3:9], atol=1e-5, rtol=0)


def test_default_configs_build(batch, stats):
    for name in POLICIES:
        pol = make_policy(name, stats=stats)
        assert sum(p.numel() for p in pol.parameters()) > 1e5
    assert dataclasses.asdict(BindConfig())["pixel_grid"] == 32
    # BIND's default height range comes from the data: without stats it cannot be built, and says why
    assert BindConfig().z_range is None
    with pytest.raises(ConfigError, match="z_range = None.*stats"):
        make_policy("bind")


def test_old_config_key_grid_loads_as_pixel_grid():
    """Checkpoints and config.json files written before the rename hold "grid": config_from_dict renames it."""
    from policy.config import config_from_dict

    assert config_from_dict("bind", {"grid": 8}).pixel_grid == 8
    with pytest.raises(ConfigError, match="old name"):
        config_from_dict("bind", {"grid": 8, "pixel_grid": 8})
    with pytest.raises(ConfigError, match=r"unknown ACTConfig field\(s\) \['grid'\]"):
        config_from_dict("act", {"grid": 8})


def test_bf16_autocast_keeps_geometry_and_bins_in_float32(batch, stats):
    """Under the trainer's autocast, geometry (volume, lifting) and rotation bins stay exact float32."""
    torch.manual_seed(0)
    bind = make_policy("bind", tiny("bind", offset=True), stats=stats).eval()
    mt = make_policy("motion_tracks", tiny("motion_tracks"), stats=stats).eval()
    K, Tw = bind.cameras(batch)
    ref_points = bind.volume(K, Tw)[0]
    ref_mt = mt._decode(mt._targets(batch), batch)["pos"]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        points = bind.volume(K, Tw)[0]
        out = bind.predict_action_chunk(obs_of(batch))
        loss, _ = bind(batch)
        pos = mt._decode(mt._targets(batch), batch)["pos"]
        r6 = bind.rot_bins.decode(bind.rot_bins.encode(batch["action"][..., 3:9]))
    assert points.dtype == torch.float32 and torch.equal(points, ref_points)
    assert torch.isfinite(loss)
    for k in ("pos", "rot6d", "gripper", "probs"):
        assert out[k].dtype == torch.float32, k
    assert pos.dtype == torch.float32 and (pos - ref_mt).abs().max() < 1e-6
    torch.testing.assert_close(r6, bind.rot_bins.decode(bind.rot_bins.encode(batch["action"][..., 3:9])))
    assert r6.dtype == torch.float32


