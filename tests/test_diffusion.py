"""Diffusion policy: noise schedules and DDIM against closed forms, reproducible sampling, overfitting a fixed
chunk, config errors, and train -> eval end to end from the command line (CPU, tiny sizes)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from policy_fixtures import make_batch, obs_of

from bindgen import cli
from bindgen.errors import ConfigError, UnknownChoiceError
from policy import make_policy
from policy.config import DiffusionConfig, config_from_dict, config_to_dict
from policy.ddim import NoiseSchedule, cosine_alpha_bar, ddim_sample, ddim_step, ddim_timesteps, make_betas
from policy.processing import compute_stats

TINY_BACKBONE = dict(name="cnn", feature_dim=8, widths=(8, 16, 16), norm_groups=4, token_dim=16, stride=4)
H = W = 32


def tiny(**kw) -> dict:
    cfg = dict(backbone=TINY_BACKBONE, image_size=(H, W), chunk=4, down_dims=(16, 32), n_groups=4, time_embed_dim=16,
               train_steps=50, infer_steps=5)
    cfg.update(kw)
    return cfg


# ------------------------------------------------------------------------------------------------
# Schedules and the sampler
# ------------------------------------------------------------------------------------------------


def test_cosine_schedule_matches_its_closed_form():
    """alphas_cumprod[t] = alpha_bar((t + 1) / N) / alpha_bar(0) wherever beta is below its 0.999 cap."""
    for n in (10, 100, 1000):
        s = NoiseSchedule("squaredcos_cap_v2", n)
        t = np.arange(n)
        f = lambda x: np.cos((x + 0.008) / 1.008 * np.pi / 2) ** 2  # noqa: E731
        ref = f((t + 1) / n) / f(0.0)
        betas = 1 - f((t + 1) / n) / f(t / n)
        ok = betas < 0.999
        assert ok[:-1].all() and not ok[-1]  # only the last level is capped
        np.testing.assert_allclose(s.alphas_cumprod.numpy()[ok], ref[ok], rtol=2e-6, atol=1e-7)
        assert s.alphas_cumprod[-1] == pytest.approx(ref[-2] * 0.001, rel=1e-5)  # the capped beta
        assert torch.all(s.alphas_cumprod[1:] < s.alphas_cumprod[:-1])
        np.testing.assert_allclose(cosine_alpha_bar(0.5).item(), f(0.5))


def test_linear_schedule_matches_its_closed_form():
    n, b0, b1 = 100, 1e-4, 0.02
    s = NoiseSchedule("linear", n, b0, b1)
    betas = b0 + (b1 - b0) * np.arange(n) / (n - 1)
    np.testing.assert_allclose(s.betas.numpy(), betas, rtol=1e-6)
    np.testing.assert_allclose(s.alphas_cumprod.numpy(), np.exp(np.cumsum(np.log1p(-betas))), rtol=1e-5)
    assert s.alphas_cumprod[0].item() == pytest.approx(1 - b0)
    with pytest.raises(UnknownChoiceError, match="squaredcos_cap_v2"):
        make_betas("sigmoid", 10)


def test_add_noise_and_ddim_timesteps():
    s = NoiseSchedule("squaredcos_cap_v2", 100)
    x0, eps = torch.randn(3, 4, 10), torch.randn(3, 4, 10)
    t = torch.tensor([0, 37, 99])
    x = s.add_noise(x0, eps, t)
    for i, ti in enumerate(t.tolist()):
        a = s.alphas_cumprod[ti]
        torch.testing.assert_close(x[i], a.sqrt() * x0[i] + (1 - a).sqrt() * eps[i])
    assert ddim_timesteps(100, 10) == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    assert ddim_timesteps(100, 1) == [0] and ddim_timesteps(7, 3) == [4, 2, 0]


def test_ddim_single_step_closed_form():
    """eta = 0: x_t' = sqrt(a_t') x0 + sqrt(1 - a_t') eps, with eps the noise x_t was made with; eta > 0 adds
    sigma z with DDIM's sigma."""
    s = NoiseSchedule("linear", 100)
    x0, eps, z = torch.randn(2, 4, 10), torch.randn(2, 4, 10), torch.randn(2, 4, 10)
    t, tp = 60, 50
    a, ap = s.alpha(t), s.alpha(tp)
    x_t = s.add_noise(x0, eps, torch.tensor([t, t]))
    got = ddim_step(x_t, x0, a, ap)
    torch.testing.assert_close(got, math.sqrt(ap) * x0 + math.sqrt(1 - ap) * eps, rtol=1e-5, atol=1e-5)
    sigma = math.sqrt((1 - ap) / (1 - a)) * math.sqrt(1 - a / ap)
    got = ddim_step(x_t, x0, a, ap, eta=1.0, noise=z)
    ref = math.sqrt(ap) * x0 + math.sqrt(1 - ap - sigma**2) * eps + sigma * z
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ddim_step(x_t, x0, a, 1.0), x0, rtol=0, atol=1e-6)  # the chain's clean end


@pytest.mark.parametrize("prediction", ["x0", "epsilon"])
@pytest.mark.parametrize("schedule", ["squaredcos_cap_v2", "linear"])
def test_ddim_with_an_oracle_returns_the_known_x0(prediction, schedule):
    """A model that knows x0 (outputs it, or the epsilon consistent with it) makes DDIM return x0, from any noise."""
    s = NoiseSchedule(schedule, 100)
    x0 = torch.randn(3, 8, 10)
    seen = []

    def oracle(x, t):
        seen.append(t[0].item())
        if prediction == "x0":
            return x0
        a = s.alphas_cumprod[t].view(-1, 1, 1)
        return (x - a.sqrt() * x0) / (1 - a).sqrt()

    for seed in (0, 1):
        noise = torch.randn(3, 8, 10, generator=torch.Generator().manual_seed(seed))
        out = ddim_sample(oracle, s, noise, 10, prediction)
        tol = 0 if prediction == "x0" else 1e-4
        torch.testing.assert_close(out, x0, rtol=0, atol=tol)
    assert seen[:10] == ddim_timesteps(100, 10)
    lo, hi = torch.full((10,), -0.5), torch.full((10,), 0.5)  # clipping clamps the estimate
    out = ddim_sample(oracle, s, torch.randn(3, 8, 10), 10, prediction, clip=(lo, hi))
    torch.testing.assert_close(out, x0.clamp(-0.5, 0.5), rtol=0, atol=1e-4)


def test_ddim_eta_zero_is_deterministic_and_eta_one_uses_its_noise():
    s = NoiseSchedule("squaredcos_cap_v2", 50)
    w = torch.randn(10, 10)
    model = lambda x, t: torch.tanh(x @ w + t.float()[:, None, None] / 50)  # noqa: E731  (any function of x, t)
    z = torch.randn(2, 4, 10)
    a, b = ddim_sample(model, s, z, 5), ddim_sample(model, s, z.clone(), 5)
    assert torch.equal(a, b)
    steps = torch.randn(5, 2, 4, 10)
    c = ddim_sample(model, s, z, 5, eta=1.0, step_noise=steps)
    assert torch.equal(c, ddim_sample(model, s, z, 5, eta=1.0, step_noise=steps.clone()))
    assert not torch.allclose(c, ddim_sample(model, s, z, 5, eta=1.0, step_noise=-steps))
    assert not torch.allclose(a, c)


# ------------------------------------------------------------------------------------------------
# The policy
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def batch():
    return make_batch(3, 4, H, W, seed=1, pad_last=False)


@pytest.fixture
def one_thread():
    """Tiny models train ~10x faster on one torch thread than on a busy machine's many (results are the same)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_sampling_is_seeded_per_episode_and_frame(batch):
    """A chunk depends on (sample_seed, episode index, frame), not on the batch it is evaluated in."""
    torch.manual_seed(0)
    pol = make_policy("diffusion", tiny(), stats=compute_stats(batch["state"], batch["action"])).eval()
    o = obs_of(batch)
    o["episode_index"] = torch.tensor([4, 5, 6])
    o["frame"] = torch.tensor([10, 10, 10])
    full = pol.predict_action_chunk(o)
    torch.manual_seed(123)  # the global RNG plays no part
    again = pol.predict_action_chunk(o)
    assert all(torch.equal(full[k], again[k]) for k in ("pos", "rot6d", "gripper"))
    sub = {k: v[1:] for k, v in o.items()}  # row 1 alone in a smaller batch
    part = pol.predict_action_chunk(sub)
    torch.testing.assert_close(part["pos"], full["pos"][1:], rtol=1e-5, atol=1e-6)
    noise = pol.initial_noise(o, 1)
    assert torch.equal(pol.initial_noise(sub, 1), noise[:, 1:])
    o2 = dict(o, frame=torch.tensor([10, 11, 10]))
    n2 = pol.initial_noise(o2, 1)
    assert torch.equal(n2[:, [0, 2]], noise[:, [0, 2]]) and not torch.equal(n2[:, 1], noise[:, 1])
    other = make_policy("diffusion", tiny(sample_seed=1), stats=compute_stats(batch["state"], batch["action"]))
    assert not torch.equal(other.initial_noise(o, 1), noise)
    # without episode indices every call draws the same noise from sample_seed
    assert torch.equal(pol.initial_noise(obs_of(batch), 1), pol.initial_noise(obs_of(batch), 1))


def test_tiny_model_overfits_a_fixed_chunk(batch, one_thread):
    """Three fixed samples (x0 prediction): the denoising loss drops > 10x in 100 tiny steps and DDIM's chunk
    lands within 1 cm of them (an untrained model is ~10 cm off). Epsilon prediction learns the same chunk far
    more slowly (its target is the noise, not the chunk), so its training is covered by the shape test and its
    sampler by the oracle test above."""
    torch.manual_seed(0)
    stats = compute_stats(batch["state"], batch["action"])
    pol = make_policy("diffusion", tiny(), stats=stats)
    opt = torch.optim.Adam(pol.parameters(), lr=3e-3)
    losses = []
    for _ in range(100):
        loss, _ = pol(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    first, last = np.mean(losses[:10]), np.mean(losses[-20:])
    assert last < first / 10, (first, last)
    pol.eval()
    out = pol.predict_action_chunk(obs_of(batch))
    act = batch["action"]
    untrained = make_policy("diffusion", tiny(), stats=stats).eval()
    before = (untrained.predict_action_chunk(obs_of(batch))["pos"] - act[..., :3]).norm(dim=-1).mean()
    err = (out["pos"] - act[..., :3]).norm(dim=-1)
    assert err.mean() < 0.01 and err.mean() < before / 4, (err.mean(), before)
    assert (out["gripper"] - act[..., 9]).abs().max() < 0.02
    rot_err = (out["rot6d"] - act[..., 3:9]).abs().max()
    assert rot_err < 0.15, rot_err


def test_clip_range_is_the_training_actions(batch):
    stats = compute_stats(batch["state"], batch["action"])
    for norm in ("min_max", "mean_std"):
        pol = make_policy("diffusion", tiny(normalization=norm), stats=stats)
        lo, hi = pol.clip_range()
        torch.testing.assert_close(pol.processor.unnormalize("action", lo), torch.tensor(stats["action"]["min"]))
        torch.testing.assert_close(pol.processor.unnormalize("action", hi), torch.tensor(stats["action"]["max"]))
    assert make_policy("diffusion", tiny(clip_sample=False), stats=stats).clip_range() is None
    assert DiffusionConfig().normalization == "min_max"


def test_config_round_trip():
    cfg = DiffusionConfig(**tiny(prediction="epsilon", beta_schedule="linear"))
    assert config_from_dict("diffusion", config_to_dict(cfg)) == cfg
    assert config_from_dict("diffusion", dict(config_to_dict(cfg), down_dims=[16, 32])).down_dims == (16, 32)


@pytest.mark.parametrize("kwargs, field", [
    (dict(prediction="v"), "prediction"),
    (dict(beta_schedule="sigmoid"), "beta_schedule"),
    (dict(train_steps=1), "train_steps"),
    (dict(train_steps=10, infer_steps=11), "infer_steps"),
    (dict(infer_steps=0), "infer_steps"),
    (dict(eta=1.5), "eta"),
    (dict(beta_start=0.03, beta_end=0.02), "beta_end"),
    (dict(beta_start=0.0), "beta_start"),
    (dict(down_dims=()), "down_dims"),
    (dict(n_groups=8, down_dims=(12, 32)), "n_groups"),
    (dict(kernel_size=4), "kernel_size"),
    (dict(time_embed_dim=15), "time_embed_dim"),
    (dict(clip_sample="yes"), "clip_sample"),
    (dict(use_state=1), "use_state"),
    (dict(sample_seed=-1), "sample_seed"),
])
def test_bad_config_names_the_field(kwargs, field):
    with pytest.raises(ConfigError) as e:
        DiffusionConfig(**kwargs)
    msg = str(e.value)
    assert field in msg and repr(next(iter(kwargs.values())))[:4] in msg, msg


# ------------------------------------------------------------------------------------------------
# just train policy=diffusion -> just eval (command line, real data)
# ------------------------------------------------------------------------------------------------


def test_train_and_eval_from_the_command_line(tmp_path, capsys):
    """`train policy=diffusion` on a fixed pool of 2 simulated demos, then `eval` twice: identical episodes."""
    run = tmp_path / "run"
    words = ["policy=diffusion", "source=stream", "pool=2", "res=32", "nworld=2", "ik_workers=0", "steps=2",
             "batch=4", "log_every=1", "device=cpu", "chunk=4", "progress=false", "diffusion_steps=20",
             "infer_steps=3", "prediction=epsilon", f"out={run}"]
    assert cli.main(["train", *words]) == 0
    final = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert final["policy"] == "diffusion" and final["final"]["step"] == 2 and math.isfinite(final["final"]["loss"])
    cfg = json.loads((run / "config.json").read_text())["policy_config"]
    assert (cfg["prediction"], cfg["train_steps"], cfg["infer_steps"], cfg["chunk"]) == ("epsilon", 20, 3, 4)
    rows = []
    for out in ("e1", "e2"):
        assert cli.main(["eval", f"ckpt={run}", "n=2", "device=cpu", "ik=mink", f"out={tmp_path / out}"]) == 0
        s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["summary"]
        assert s["policy"] == "diffusion" and s["n"] == 2 and s["chunk"] == 4
        rows.append((tmp_path / out / "episodes.jsonl").read_text())
    assert rows[0] == rows[1]  # evaluation is reproducible
    bad = [w for w in words[:-1] if not w.startswith("prediction=")] + ["prediction=v", f"out={tmp_path / 'bad'}"]
    assert cli.main(["train", *bad]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "unknown prediction 'v'; valid choices: epsilon, x0" in err
    assert not (tmp_path / "bad").exists()
