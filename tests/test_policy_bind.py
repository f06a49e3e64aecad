"""BIND's own policy tests (CPU, tiny): the candidate volume and its nearest candidate, teacher forcing, the heads
at the chosen candidates, overfitting two demos, the scorer backends and their precision (the other policies' and
the shared parts' tests: tests/test_policy.py)."""

from __future__ import annotations

import contextlib
from types import SimpleNamespace

import numpy as np
import pytest
import test_policy
import torch
from policy_fixtures import make_batch, obs_of, scene_camera, wrist_camera
from test_policy import H, T, W, _warp_ok, tiny

from policy import bind_ops as ops
from policy import make_policy
from policy.config import BindConfig

batch, stats = test_policy.batch, test_policy.stats  # its module-scoped fixtures (built again for this module)


def _bruteforce_nearest(points, targets, valid):
    d = torch.cdist(targets.double(), points.double())  # (B, T, V)
    return d.masked_fill(~valid[:, None, :], float("inf")).argmin(-1)


def test_nearest_candidate_matches_bruteforce_on_policy_volume(batch):
    pol = make_policy("bind", tiny("bind", pixel_grid=8, n_heights=8, query_cond="none"))
    K, Tw = pol.cameras(batch)
    points, z, valid = pol.volume(K, Tw)
    assert points.shape == (2, 2 * 8 * 8 * 8, 3)
    g = torch.Generator().manual_seed(0)
    targets = torch.rand(2, 50, 3, generator=g) * torch.tensor([0.4, 0.5, 0.45]) + torch.tensor([0.25, -0.25, 0.0])
    targets = torch.cat([targets, points[:, :5] + 1e-4], 1)  # also points right next to candidates
    idx = ops.nearest_candidate(points, targets, valid, backend="torch")
    ref = _bruteforce_nearest(points, targets, valid)
    d_idx = (points.gather(1, idx[..., None].expand(-1, -1, 3)) - targets).norm(dim=-1)
    d_ref = (points.gather(1, ref[..., None].expand(-1, -1, 3)) - targets).norm(dim=-1)
    np.testing.assert_allclose(d_idx.numpy(), d_ref.numpy(), atol=1e-6)
    assert (idx == ref).float().mean() > 0.99  # equal up to exact float ties


def _record_features_at(pol):
    seen = []
    orig = pol.scorer.features_at

    def rec(points_sel, z_sel, *args):
        seen.append((points_sel.detach().clone(), z_sel.detach().clone()))
        return orig(points_sel, z_sel, *args)

    pol.scorer.features_at = rec
    logits = []
    pol.scorer.register_forward_hook(lambda mod, inp, out: logits.append(out.detach().clone()))
    return seen, logits


def test_teacher_forcing_uses_ground_truth_candidates_in_training_and_argmax_at_inference(batch):
    torch.manual_seed(0)
    pol = make_policy("bind", tiny("bind", query_cond="none", offset=False))
    seen, logits = _record_features_at(pol)
    K, Tw = pol.cameras(batch)
    points, z, valid = pol.volume(K, Tw)
    gt = _bruteforce_nearest(points, batch["action"][..., :3], valid)
    pol.train()
    pol(batch)
    (p_sel, z_sel), lg = seen[-1], logits[-1]
    np.testing.assert_array_equal(p_sel.numpy(), points.gather(1, gt[..., None].expand(-1, -1, 3)).numpy())
    np.testing.assert_array_equal(z_sel.numpy(), z.gather(1, gt).numpy())
    am = lg.argmax(-1)
    assert (am != gt).any(), "untrained argmax equals the ground truth: the check would not tell them apart"
    pol.eval()
    out = pol.predict_action_chunk(obs_of(batch))
    (p_sel, z_sel), lg = seen[-1], logits[-1]
    am = lg.argmax(-1)
    np.testing.assert_array_equal(out["index"].numpy(), am.numpy())
    np.testing.assert_array_equal(p_sel.numpy(), points.gather(1, am[..., None].expand(-1, -1, 3)).numpy())
    np.testing.assert_array_equal(out["pos"].numpy(), p_sel.numpy())


def test_bind_rotation_gripper_head_reads_only_chosen_candidates(batch):
    """The rot/grip logits depend on phi at the chosen candidates only (flattened over the chunk)."""
    torch.manual_seed(0)
    pol = make_policy("bind", tiny("bind", query_cond="none")).eval()
    phi = torch.randn(2, T, pol.config.phi_dim, requires_grad=True)
    rot, grip, off = pol._heads(phi)
    assert rot.shape == (2, T, 72) and grip.shape == (2, T, 2) and off.shape == (2, T, 3)
    g, = torch.autograd.grad(rot[1, 0].sum() + grip[1, 2].sum() + off[1, 1].sum(), phi)
    assert g[0].abs().sum() == 0 and g[1].abs().sum(-1).gt(0).all()  # per sample, all T steps feed every step


def test_candidate_volume_quantization_on_realistic_cameras(capsys):
    """Nearest-candidate distance for random targets near the TCP, cube-scene cameras at 128 x 128.

    Defaults P = 32, D = 32: with the wrist view's candidates, targets within 10 cm of the TCP are
    a few mm from a candidate (median); the scene grid alone is ~1 cm (its rays are ~2.6 cm apart
    at 1 m). The bounds guard against a volume that loses the wrist candidates or the geometry.
    """
    cfg = BindConfig(z_range=(0.0, 0.45))  # the targets below reach 0.3 m
    rng = np.random.default_rng(0)
    Hc, Wc = cfg.image_size
    errs, errs_scene = [], []
    Ks, Ts = scene_camera(Hc, Wc)
    for _ in range(6):
        tcp = np.array([rng.uniform(0.38, 0.58), rng.uniform(-0.18, 0.18), rng.uniform(0.06, 0.3)])
        Kw, Tw = wrist_camera(tcp, Hc, Wc)
        K = torch.tensor(np.stack([Ks, Kw]), dtype=torch.float32)[None]
        Tt = torch.tensor(np.stack([Ts, Tw]), dtype=torch.float32)[None]
        pts, _, valid = ops.candidate_volume(K, Tt, cfg.image_size, cfg.pixel_grid, cfg.n_heights, *cfg.z_range,
                                             cam_margin=cfg.cam_margin, backend="torch")
        off = rng.normal(size=(200, 3))
        off *= rng.uniform(0, 0.1, (200, 1)) / np.linalg.norm(off, axis=1, keepdims=True)
        tg = torch.tensor(np.clip(tcp + off, [0.0, -1.0, 0.0], [1.0, 1.0, 0.45]), dtype=torch.float32)[None]
        half = pts.shape[1] // 2  # candidates are view-major: the first half comes from the scene view
        for pts_, valid_, acc in ((pts[0], valid[0], errs), (pts[0, :half], valid[0, :half], errs_scene)):
            d = torch.cdist(tg[0], pts_).masked_fill(~valid_[None], float("inf"))
            acc.append(d.amin(-1))
    e, es = torch.cat(errs) * 1000, torch.cat(errs_scene) * 1000
    with capsys.disabled():
        print(f"\n[quantization P={cfg.pixel_grid} D={cfg.n_heights}] both views: median {e.median():.1f} mm, "
              f"p95 {e.quantile(0.95):.1f} mm, max {e.max():.1f} mm; scene grid only: median {es.median():.1f} mm, "
              f"p95 {es.quantile(0.95):.1f} mm")
    assert e.median() < 5.0 and e.quantile(0.95) < 16.0 and e.max() < 25.0
    assert 5.0 < es.median() < 15.0  # the scene grid alone is coarser: the wrist candidates matter
    assert (e <= es + 1e-3).all()  # more candidates never hurt


@pytest.mark.parametrize("offset", [False, True])
def test_bind_overfits_two_consistent_demos(offset):
    """Two demos whose chunk positions are marked in both views by colored blobs: BIND learns them.

    The translation cross-entropy drops by > 10x, the argmax is exactly the nearest-candidate target
    for every step (so its error is the volume's quantization error, below the height spacing), and
    rotation/gripper bins are all right. With `offset` the sub-candidate offset also cuts the error.
    """
    torch.manual_seed(0)
    b = make_batch(2, 2, H, W, seed=3, pad_last=False)
    cfg = dict(backbone=dict(name="cnn", feature_dim=16, widths=(16, 32, 32), norm_groups=4, token_dim=16, stride=4),
               image_size=(H, W), chunk=2, pixel_grid=8, n_heights=8, scorer_hidden=(32, 32), phi_dim=16,
               head_hidden=(32,), query_cond="none", rot_bins=(1, 1, 36), offset=offset, z_range=(0.0, 0.45),
               cam_margin=0.05)
    pol = make_policy("bind", cfg)
    opt = torch.optim.Adam(pol.parameters(), lr=3e-3)
    first = None
    for _ in range(150):
        loss, logs = pol(b)
        first = logs["loss_trans"].item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    pol.eval()
    _, logs = pol(b)
    assert logs["loss_trans"].item() < first / 10, (first, logs["loss_trans"].item())
    assert logs["rot_acc"].item() == 1.0 and logs["grip_acc"].item() == 1.0
    out = pol.predict_action_chunk(obs_of(b))
    K, Tw = pol.cameras(b)
    points, _, valid = pol.volume(K, Tw)
    target = _bruteforce_nearest(points, b["action"][..., :3], valid)
    np.testing.assert_array_equal(out["index"].numpy(), target.numpy())
    err = (out["pos"] - b["action"][..., :3]).norm(dim=-1)
    quant = (points.gather(1, target[..., None].expand(-1, -1, 3)) - b["action"][..., :3]).norm(dim=-1)
    spacing = (cfg_z := pol.config.z_range)[1] - cfg_z[0]
    if offset:
        assert err.max() < 0.5 * quant.max() and err.mean() < 0.5 * quant.mean()
        # The training log of the executed error (argmax candidate + its offset) is what inference does.
        np.testing.assert_allclose(logs["pos_err_offset"].item(), err.mean().item(), rtol=1e-5)
    else:
        assert "pos_err_offset" not in logs
        np.testing.assert_allclose(err.numpy(), quant.numpy(), atol=1e-6)
    assert err.max() < spacing / pol.config.n_heights
    torch.testing.assert_close(out["rot6d"], pol.rot_bins.decode(pol.rot_bins.encode(b["action"][..., 3:9])))
    torch.testing.assert_close(out["gripper"], b["action"][..., 9])


@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_scorer_amp_runs_only_the_candidate_mlp_in_bf16(batch, stats, backend):
    """scorer_amp: under autocast the candidate MLP computes in bf16 while the sampled features (projection)
    and the logits stay float32 and close to the float32 model's; without it the whole scorer is float32."""
    if backend == "warp" and not _warp_ok():
        pytest.skip("Warp kernels (policy.bind_ops.kernels) not importable")
    seen = {}

    def run(amp: bool):
        torch.manual_seed(0)
        pol = make_policy("bind", tiny("bind", backend=backend, scorer_amp=amp), stats=stats).eval()
        first, last = pol.scorer.mlp[0], pol.scorer.mlp[-1]
        hooks = [first.register_forward_hook(lambda m, i, o: seen.update(x=i[0].dtype)),
                 last.register_forward_hook(lambda m, i, o: seen.update(y=o.dtype))]
        with torch.autocast("cpu", dtype=torch.bfloat16):
            feats, K, Tw, points, z, valid, logits = pol._score(obs_of(batch))
        for h in hooks:
            h.remove()
        return dict(seen), logits

    (d32, ref), (d16, lg) = run(False), run(True)
    assert d32 == {"x": torch.float32, "y": torch.float32}
    assert d16 == {"x": torch.float32, "y": torch.bfloat16}  # float32 features in, bf16 MLP out
    assert lg.dtype == torch.float32
    ok = ref > ops.INVALID_LOGIT / 2
    assert torch.equal(ok, lg > ops.INVALID_LOGIT / 2)
    err = (lg[ok] - ref[ok]).abs().max() / ref[ok].abs().max()
    assert 0 < err < 0.05, err  # bf16 rounding, not float32's exactness and not a different computation


def test_auto_backend_resolves_per_device(batch, stats):
    """backend "auto" (the default): factored with its MLP under the trainer's autocast on CUDA, the torch
    scorer in float32 elsewhere; an explicit backend or scorer_amp is kept on every device. On the CPU the
    default model computes exactly what backend "torch" does (same weights)."""
    cuda, cpu = SimpleNamespace(device=torch.device("cuda")), SimpleNamespace(device=torch.device("cpu"))
    pol = make_policy("bind", tiny("bind"), stats=stats)
    assert pol.config.backend == "auto" and pol.config.scorer_amp is None
    assert (pol._backend(cuda), pol._ops(cuda)) == ("factored", "auto")
    assert (pol._backend(cpu), pol._ops(cpu)) == ("torch", "torch")
    assert isinstance(pol._scorer_precision(cuda), contextlib.nullcontext)  # follows the trainer's autocast
    assert isinstance(pol._scorer_precision(cpu), torch.autocast)  # float32
    for kw, on_cuda in ((dict(backend="torch"), ("torch", False)), (dict(backend="torch", scorer_amp=True),
                                                                    ("torch", True)),
                        (dict(scorer_amp=False), ("factored", False)), (dict(backend="warp"), ("warp", False))):
        p = make_policy("bind", tiny("bind", **kw), stats=stats)
        amp = isinstance(p._scorer_precision(cuda), contextlib.nullcontext)
        assert (p._backend(cuda), amp) == on_cuda, kw
        assert p._backend(cpu) == kw.get("backend", "torch"), kw
    out = {}
    for be in ("auto", "torch"):
        torch.manual_seed(0)
        p = make_policy("bind", tiny("bind", backend=be), stats=stats)
        with torch.autocast("cpu", dtype=torch.bfloat16):  # amp reaches neither scorer on the CPU
            out[be] = p._score(obs_of(batch))[-1]
    assert torch.equal(out["auto"], out["torch"])


def test_bind_factored_deterministic_agrees_with_the_default(batch, stats):
    """scorer_deterministic=True (gather sampling, ordered backward) reaches the scorer and changes no result."""
    out = {}
    for det in (False, True):
        torch.manual_seed(0)
        pol = make_policy("bind", tiny("bind", backend="factored", scorer_deterministic=det), stats=stats)
        loss, _ = pol(batch)
        loss.backward()
        out[det] = (loss.detach(), pol.backbone.stem[0].weight.grad.clone())
    torch.testing.assert_close(out[True][0], out[False][0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out[True][1], out[False][1], atol=1e-5, rtol=1e-4)


@pytest.mark.skipif(not _warp_ok(), reason="Warp kernels (policy.bind_ops.kernels) not importable")
@pytest.mark.parametrize("backend", ["warp", "fused", "factored", "factored+wgather", "tiled", "tiled+logits"])
def test_bind_backends_agree_with_torch(batch, stats, backend):
    """Same weights, same batch: loss, backbone gradients and probabilities match the torch reference ("tiled"
    with its cross-entropy fused into the kernels, "tiled+logits" with scorer_fused_ce=False, "factored" with the
    default sampler ("auto": grid_sample on the CPU), "factored+wgather" with the Warp gather (sampler "warp"))."""
    out = {}
    for be in ("torch", backend):
        torch.manual_seed(0)
        kw = dict(backend=be.split("+")[0], scorer_fused_ce="+logits" not in be)
        if "+wgather" in be:
            kw["scorer_sampler"] = "warp"
        pol = make_policy("bind", tiny("bind", scorer_hidden=(16, 16), **kw), stats=stats)
        loss, _ = pol(batch)
        loss.backward()
        pol.eval()
        out[be] = (loss.detach(), pol.backbone.stem[0].weight.grad.clone(),
                   pol.predict_action_chunk(obs_of(batch))["probs"])
    (l0, g0, p0), (l1, g1, p1) = out["torch"], out[backend]
    torch.testing.assert_close(l1, l0, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(g1, g0, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(p1, p0, atol=1e-6, rtol=1e-4)
    # The trainer's bf16 autocast works with the Warp paths too.
    pol.train()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss, _ = pol(batch)
    loss.backward()
    assert torch.isfinite(loss) and abs(loss.item() - l0.item()) < 0.05 * l0.item()
