"""Does a BIND scorer backend train like the torch reference? The same initial weights, the same batches, the
same AdamW steps, one loss curve per backend; one JSON line per backend against the first (the reference).

The batches are `--pool` synthetic 128 x 128 batches (bench/policy_speed.py's: the cube scene's camera, a wrist
camera, random images, targets near the TCP), cycled, so the run needs no simulator and the loss falls by fitting
them. Each step is the trainer's: bf16 autocast on CUDA (fp32 on CPU unless --autocast on), AdamW, no clipping.
Reported per backend: the loss every `--log-every` steps (the mean of that window), the mean loss of the last
window, and its relative difference to the reference's (`final_rel_diff`) with the largest such difference over
the windows after the first (`max_rel_diff`); `within_tol` says whether final_rel_diff <= --tol (issue 17: 2 %
after 500 steps).

    PYTHONPATH=$PWD python bench/equivalence.py                       # CUDA: torch vs factored+amp, 500 steps
    PYTHONPATH=$PWD python bench/equivalence.py --backends torch fused factored+amp --steps 300
    PYTHONPATH=$PWD python bench/equivalence.py --small --steps 4     # CPU smoke test (tiny config, 32 x 32)
    PYTHONPATH=$PWD python bench/equivalence.py --backends torch torch factored+amp   # with the noise floor
    PYTHONPATH=$PWD python bench/equivalence.py --records docs/measurements/equivalence-seed1-h100-2026-12-21.jsonl

The reference itself is not repeatable on CUDA (grid_sample's backward adds with atomics), so a single final
window says little: two torch runs from the same weights and batches ended 8.8 % apart after 500 steps
(H100, seed 1). Name the reference twice and the bench adds a verdict line: each backend's `curve_gap` (the
mean |log ratio| of its curve to the reference's) against the second reference run's (`within_noise`).

Writes the lines to $OUT/equivalence.jsonl as well when OUT is set.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import torch
from benchlog import emit, out_path  # bench/ is sys.path[0] when a bench script runs
from policy_speed import policy_overrides, synthetic_batch

from bindgen.errors import ConfigError
from policy import make_policy
from policy.config import config_from_dict
from policy.processing import compute_stats

SMALL = dict(backbone=dict(name="cnn", feature_dim=8, widths=(8, 8, 8), norm_groups=2, token_dim=8, stride=4),
             image_size=(32, 32), pixel_grid=6, n_heights=4, scorer_hidden=(16, 16), phi_dim=8, head_hidden=(16,),
             query_hidden=8)


def train_curve(backend: str, pool: list[dict], stats: dict, steps: int, log_every: int, lr: float, seed: int,
                device: torch.device, small: bool, autocast: bool) -> tuple[list[float], dict, float]:
    """Trains BIND with `backend` from seed `seed` -> (window-mean losses, initial state dict, seconds)."""
    cfg = {**(SMALL if small else {}), **policy_overrides("bind", backend)}
    torch.manual_seed(seed)
    pol = make_policy("bind", cfg, stats=stats).to(device)
    init = {k: v.detach().clone() for k, v in pol.state_dict().items()}
    opt = torch.optim.AdamW(pol.parameters(), lr=lr)
    losses = torch.zeros(steps, device=device)
    t0 = time.perf_counter()
    for i in range(steps):
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=autocast):
            loss, _ = pol(pool[i % len(pool)])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses[i] = loss.detach()  # no host sync inside the loop
    curve = losses.cpu()
    dt = time.perf_counter() - t0
    windows = [float(curve[i:i + log_every].mean()) for i in range(0, steps, log_every)]
    return windows, init, dt


def compare(curve: list[float], ref: list[float], tol: float) -> dict:
    """A loss curve against the reference's (window means, same steps) -> the relative differences and the verdict.

    `curve_gap`: the mean |log(loss / reference loss)| over the windows after the first, the whole curve's
    distance (the final window alone is one noisy sample of it)."""
    if len(curve) != len(ref) or not ref:
        raise ValueError(f"curves of {len(curve)} and {len(ref)} windows")
    diffs = [abs(a - b) / max(abs(b), 1e-12) for a, b in zip(curve, ref, strict=True)]
    logs = [abs(math.log(max(a, 1e-12) / max(b, 1e-12))) for a, b in zip(curve, ref, strict=True)]
    later = logs[1:] or logs
    return {"final_rel_diff": round(diffs[-1], 5), "max_rel_diff": round(max(diffs[1:] or diffs), 5),
            "curve_gap": round(sum(later) / len(later), 5), "tol": tol, "within_tol": diffs[-1] <= tol}


def noise_verdict(rows: list[dict]) -> dict | None:
    """Against the reference's own run-to-run spread: when the reference backend ran a second time (rows[0] is
    the reference; on CUDA grid_sample's atomic adds make two runs of one backend differ), every other backend's
    `curve_gap` is judged against that second run's (`within_noise`). None without a second reference run."""
    ref = rows[0]["backend"]
    repeat = next((r for r in rows[1:] if r["backend"] == ref and "curve_gap" in r), None)
    if repeat is None:
        return None
    return {"bench": "equivalence_verdict", "reference": ref, "card": rows[0].get("card"), "seed": rows[0].get("seed"),
            "noise_curve_gap": repeat["curve_gap"], "noise_final_rel_diff": repeat["final_rel_diff"],
            "backends": {r["backend"]: {"curve_gap": r["curve_gap"], "final_rel_diff": r["final_rel_diff"],
                                        "within_noise": r["curve_gap"] <= repeat["curve_gap"]}
                         for r in rows[1:] if r is not repeat and "curve_gap" in r}}


def recompare(path: str, tol: float) -> list[dict]:
    """The comparison lines of a recorded run (`--records`), recomputed from its curves, and its noise verdict."""
    rows = [json.loads(line) for line in open(path) if line.strip()]
    rows = [r for r in rows if r.get("bench") == "equivalence" and "curve" in r]
    if not rows:
        raise ValueError(f"{path} holds no equivalence lines with a curve")
    out = [rows[0]] + [{**r, **compare(r["curve"], rows[0]["curve"], tol)} for r in rows[1:]]
    verdict = noise_verdict(out)
    return out + ([verdict] if verdict else [])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backends", nargs="+", default=["torch", "factored+amp"],
                    help="BIND scorer backends (BACKEND[+amp][+keep], as policy_speed.py); the first is the reference")
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--pool", type=int, default=8, help="distinct synthetic batches, cycled")
    ap.add_argument("--log-every", type=int, default=25)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tol", type=float, default=0.02, help="relative difference of the final loss allowed")
    ap.add_argument("--small", action="store_true", help="tiny config, 32 x 32 (CPU smoke test)")
    ap.add_argument("--device", default=None, help="cuda (default when present) or cpu")
    ap.add_argument("--autocast", choices=["auto", "on", "off"], default="auto",
                    help="bf16 autocast of the step (auto: on CUDA only, as the trainer; on: also on the CPU)")
    ap.add_argument("--records", default=None, metavar="JSONL",
                    help="train nothing: recompute the comparisons (and the noise verdict) of a recorded run")
    args = ap.parse_args()
    if args.records is not None:
        try:
            lines = recompare(args.records, args.tol)
        except (OSError, ValueError) as e:
            ap.error(f"--records {args.records}: {e}")
        for line in lines:
            print(json.dumps(line))
        return 0
    for name in ("steps", "batch", "pool", "log_every"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for backend in args.backends:
        try:
            config_from_dict("bind", policy_overrides("bind", backend))
        except ConfigError as e:
            ap.error(f"--backends {backend}: {e}")
    if args.device not in (None, "cpu", "cuda"):
        ap.error(f"--device {args.device}: choose cpu or cuda")
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    cfg = config_from_dict("bind", SMALL if args.small else {})
    pool = [synthetic_batch(args.batch, cfg, device, seed=args.seed + i) for i in range(args.pool)]
    stats = compute_stats(torch.cat([b["state"] for b in pool]), torch.cat([b["action"] for b in pool]))
    autocast = args.autocast == "on" or (args.autocast == "auto" and device.type == "cuda")
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    ref = ref_init = None
    rows: list[dict] = []
    for backend in args.backends:
        try:
            curve, init, dt = train_curve(backend, pool, stats, args.steps, args.log_every, args.lr, args.seed,
                                          device, args.small, autocast)
        except Exception as e:  # one failing backend (a missing Warp, an OOM) must not hide the others
            emit({"bench": "equivalence", "backend": backend, "card": card, "error": repr(e)[:300]},
                 out_path("equivalence.jsonl"))
            continue
        rec = {"bench": "equivalence", "backend": backend, "card": card, "steps": args.steps, "batch": args.batch,
               "pool": args.pool, "autocast": autocast, "lr": args.lr, "seed": args.seed, "log_every": args.log_every,
               "seconds": round(dt, 2), "curve": [round(x, 5) for x in curve], "final_loss": round(curve[-1], 5)}
        if ref is None:
            ref, ref_init, rec["reference"] = curve, init, True
        else:
            same = init.keys() == ref_init.keys() and all(torch.equal(init[k], ref_init[k]) for k in ref_init)
            rec.update(reference=args.backends[0], same_init=same, **compare(curve, ref, args.tol))
            rec["within_tol"] = rec["within_tol"] and same
        emit(rec, out_path("equivalence.jsonl"))
        rows.append(rec)
    verdict = noise_verdict(rows) if rows and rows[0].get("reference") is True else None
    if verdict is not None:
        emit(verdict, out_path("equivalence.jsonl"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
