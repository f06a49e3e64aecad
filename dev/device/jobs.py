"""The device queue's jobs, most valuable first (see gpu_queue.py). `done`: a path in the checkout whose existence
means the job's record is already committed; `$Q` is the folder packed into $OUT."""

M = "docs/measurements"
REF = ".device/ref/ref_gather.py"  # a copy of ../shared/bench/ref_gather.py (shared/ does not travel)


def resumable(folder: str, cmd: str) -> str:
    """`cmd` after the finished cells' records carried in `.device/FOLDER` are copied into `$Q/FOLDER` (never over
    what a warm machine already holds there), so a study goes on from where an earlier machine stopped."""
    return f"mkdir -p $Q/{folder} && cp -rn .device/{folder}/. $Q/{folder}/ 2>/dev/null; {cmd}"


def _lever_pass(folder: str, variants: tuple[str, ...]) -> str:
    """One pass of `eval_levers`: every variant not yet tried on every finished cell, all at once, waited for."""
    loop = " ".join(f"'{v}'" for v in variants)
    return (f"p=; for c in $Q/{folder}/*/cells/*/; do [ -f $c/cell.json ] && [ -f $c/run/last.pt ] || continue; "
            f"case $c in *-left-*) continue;; esac; for v in {loop}; do "
            "k=${v%%:*}; w=${v#*:}; [ -f $c/eval-lever-$k.log ] && continue; python3 -m bindgen.cli eval "
            "ckpt=$c/run/last.pt out=$c/eval-lever-$k n=50 seed=10000 split=full cameras=fixed device=cuda $w "
            '> $c/eval-lever-$k.log 2>&1 & p="$p $!"; done; done; [ -n "$p" ] && wait $p; ')


def eval_levers(folder: str, variants: tuple[str, ...], while_running: str | None = None) -> str:
    """Evaluation-only levers on every finished cell under $Q/FOLDER/*/cells/ (one with its cell.json: trained and
    evaluated; no training, ~30 s an evaluation, all at once): each variant "NAME:WORDS" gives `eval-lever-NAME`
    beside the cell's own evaluations, on the same 50 in-distribution episodes (cells trained on one half,
    `*-left-*`, are skipped; a variant whose log exists was tried and is not run again). With `while_running`
    (a command run in the background), a pass every 20 s while it runs, so a cell's levers run as soon as it is
    done rather than after the slowest cell (a machine's time can end first, and its checkpoints with it); then
    a last pass and every evaluation's mean progress and success rate are printed."""
    one = _lever_pass(folder, variants)
    run = (f"({while_running}) & A=$!; while kill -0 $A 2>/dev/null; do {one}sleep 20; done; "
           if while_running else "")
    return (run + one +
            "python3 -c \"import glob, json; [print(f, json.load(open(f))['summary']['mean_progress'], "
            "json.load(open(f))['summary']['success_rate']) for f in sorted(glob.glob("
            f"'$Q/{folder}/*/cells/*/eval-*/summary.json'))]\"")


VP_SEED0 = resumable("vp", "python3 -m bindgen.cli study viewpoint out=$Q/vp policies=bind,act budget=200 steps=4000 "
                           "batch=32 jobs=8 seeds=0 device=cuda eval=ik=warp > $Q/vp.out 2>&1; ")
"""The viewpoint curricula's seed 0 (8 cells at once), the part of study_viewpoint a science call runs beside others."""
BIND5_DS2 = resumable("ds2", "python3 -m bindgen.cli study data-scaling out=$Q/ds2 policies=bind demos=5 seeds=0,1,2 "
                             "ood=false steps=4000 batch=32 jobs=3 device=cuda eval=ik=warp > $Q/ds2.out 2>&1")
"""BIND from 5 demos, 3 seeds: the data-scaling study's own cells (ds2), so study_data_scaling finds them done."""


def _lever_bg(folder: str, lever: str, prefix: str = "") -> str:
    """`bench/ablation.py --levers LEVER` (3 seeds, every split, both protocols) in $Q/FOLDER, in the background of
    a call; `prefix` goes before its command (e.g. `nice -n 10`)."""
    return "(" + resumable(folder, f"{prefix}python3 bench/ablation.py --root $Q/{folder} --jobs 6 --steps 4000 "
                                   f"--levers {lever} --study-words 'seeds=0,1,2 eval=ik=warp' "
                                   f"> $Q/{folder}.out 2>&1") + ") & "


ABL4_BG = _lever_bg("abl4", "augment_color")


def _scorer_beside_ref(tag: str, cases: str) -> str:
    """`ref_gather.py` (the issue's baseline), then `bench/scorer.py`'s CASES at the reference and training shapes,
    in one call (the ratio needs both on the same card)."""
    return (f"python3 {REF} | tee $Q/ref_gather_{tag}.jsonl; OUT=$Q python3 bench/scorer.py --iters 10 --shapes "
            f"reference train_b64_p32 --cases {cases}")


def _pytest_in(config: str, select: str, log: str, limit_s: int) -> str:
    """The compile tests SELECT (a -k expression) in one pytest process whose inductor CONFIG (python statements on
    `c`, torch._inductor.config) is set first; the whole output, less dynamo's DEBUG and warning lines, in $Q/LOG
    (`--tb=short`: each failure's assertion message, which lists every gradient off), its summary on stdout.
    (2026-12-24, fifth session: `--tb=line | tail -30` kept the summary and lost the messages.)"""
    code = (f"import pytest, sys, torch._inductor.config as c; {config}; "
            f"sys.exit(pytest.main(['-q', '-rA', '-p', 'no:cacheprovider', '--tb=short', '-k', {select!r}, "
            "'tests/test_compile.py', 'tests/test_factored.py']))")
    return (f"timeout -s TERM {limit_s} python3 -c \"{code}\" 2>&1 "
            f"| grep -v -e 'DEBUG ' -e 'Warning: ' -e 'warnings.warn' > $Q/{log}; "
            f"grep -e '^E ' -e PASSED -e FAILED -e ' passed' -e ' failed' $Q/{log} | tail -40")


_COMPILE_TESTS = (
    "python3 -c 'import torch, triton; print(\"torch\", torch.__version__, \"triton\", triton.__version__)' "
    "| tee $Q/compile_tests_cuda_versions.log; "
    # the CUDA rows as the trainer compiles (mix-order reduction off: compile_model)
    + _pytest_in("pass", "cuda and (opcheck or factored or sampler or bitwise)", "compile_tests_cuda.log", 330) + "; "
    # 2026-12-24 (fifth session): reduce-overhead failed for both samplers with mix-order off, inductor without CUDA
    # graphs ("default") passed, so the graphs are at fault. Which part: without graph partitioning (the unsafe
    # custom ops then keep the graphs off the step's pieces that hold them), and without CUDA-graph trees
    + _pytest_in("c.graph_partition = False", "cuda and reduce and factored", "compile_tests_cuda_nopartition.log",
                 120) + "; "
    + _pytest_in("c.triton.cudagraph_trees = False", "cuda and reduce and factored", "compile_tests_cuda_notrees.log",
                 120))
"""The one-graph step's CUDA tests (see compile_tests_cuda)."""

JOBS = [
    # ---- issue 17: the scorer's CUDA tests and timing, the torch baseline in the same call -----------------
    {"name": "scorer_tests_cuda", "est_s": 60, "done": f"{M}/scorer-tests-cuda-h100-2026-12-21.log",
     "cmd": "python3 -m pytest -q -p no:cacheprovider tests/test_factored.py 2>&1 | tail -30"},
    {"name": "ref_gather", "est_s": 40, "done": f"{M}/ref-gather-h100-2026-12-21.txt",
     "cmd": f"python3 {REF} | tee $Q/ref_gather.jsonl"},
    {"name": "scorer_bench", "est_s": 55, "done": f"{M}/scorer-h100-2026-12-21.jsonl",  # 7 cases x 2 shapes
     "cmd": "OUT=$Q python3 bench/scorer.py --iters 5 --shapes reference train_b64_p32"},
    {"name": "policy_speed", "est_s": 90, "done": f"{M}/policy-speed-h100-2026-12-21.jsonl",
     "cmd": "OUT=$Q python3 bench/policy_speed.py --policies bind act motion_tracks diffusion --batch 64 --steps 10 "
            "--backend torch torch+amp factored+amp factored+amp+keep | tee $Q/policy_speed.jsonl"},
    {"name": "equivalence", "est_s": 100, "done": f"{M}/equivalence-h100-2026-12-21.jsonl",
     "cmd": "OUT=$Q python3 bench/equivalence.py --backends torch factored+amp factored+amp+keep --steps 500"},
    {"name": "policy_speed_p56", "est_s": 60, "done": f"{M}/policy-speed-h100-2026-12-21.jsonl",
     "cmd": "python3 bench/policy_speed.py --policies bind --batch 64 --steps 10 --grid 56 "
            "--backend torch factored+amp factored+amp+keep | tee $Q/policy_speed_p56.jsonl"},
    {"name": "policy_speed_profile", "est_s": 60, "done": f"{M}/policy-speed-profile-h100-2026-12-21.jsonl",
     "cmd": "OUT=$Q python3 bench/policy_speed.py --policies bind --batch 64 --steps 10 --profile 3 "
            "--backend factored+amp factored+amp+keep | tee $Q/policy_speed_profile.jsonl"},
    # ---- issue 16: the lever ablation (needs the staged packages: `. dev/device/inst.sh`) -----------------
    {"name": "ablation", "est_s": 300, "done": f"{M}/bind-ablation-h100-2026-12-21.json",
     "cmd": "python3 bench/ablation.py --root $Q/abl --jobs 6 --steps 2000 --levers baseline factored height_data "
            "tcp_query stride2 all --study-words 'eval_n=50 grid_n=98 ood=false' 2>&1 | tail -40"},
    # ---- issue 17: is the keep path's 2026-12-21 miss (41 % after 500 steps, seed 0) a bug or the run-to-run
    # spread? A second torch run (grid_sample's atomics make CUDA runs differ) gives the noise floor.
    {"name": "equivalence_noise", "est_s": 130, "done": f"{M}/equivalence-seed1-h100-2026-12-21.jsonl",
     "cmd": "OUT=$Q python3 bench/equivalence.py --backends torch torch factored+amp factored+amp+keep --seed 1 "
            "--steps 500"},
    # ---- issue 16: the 3-seed headline with the levers together, 6 cells at a time. Resumable on a warm
    # machine (checkpoints stay in $Q); finished cells' records are carried in .device/head from call to call.
    {"name": "headline", "est_s": 200, "done": f"{M}/headline-h100-2026-12-21.json",
     "cmd": resumable("head", "python3 bench/ablation.py --root $Q/head --jobs 6 --steps 4000 --levers all "
                              "--study-words 'seeds=0,1,2' 2>&1 | tail -40")},
    # ---- issue 17: the compiled step against the eager one in the same call (2026-12-21's compiled figure had
    # its eager baseline on another machine), and with CUDA graphs (+cgraph: the step is launch-bound); the
    # trainer's `compile=default|reduce-overhead` is what a study would use.
    {"name": "policy_speed_compile_same_call", "est_s": 150, "done": f"{M}/policy-speed-compile-h200-2026-12-21.jsonl",
     "cmd": "OUT=$Q python3 bench/policy_speed.py --policies bind --batch 64 --steps 20 --backend torch+amp "
            "torch+amp+compile torch+amp+cgraph factored+amp+keep factored+amp+keep+compile factored+amp+keep+cgraph "
            "| tee $Q/policy_speed_compile2.jsonl"},
    # ---- issue 17 (torch only: a first call can run it): every policy eager and in CUDA graphs in one call, BIND at
    # P32 and at the reference's P56 (targets: <= 20 ms at P32, <= 35 ms at P56, B64), so BIND, ACT, Motion Tracks
    # and diffusion have samples/s from the same run and card.
    {"name": "policy_speed_cgraph_all", "est_s": 200, "done": f"{M}/policy-speed-cgraph-h100-2026-12-23.jsonl",
     "cmd": "python3 bench/policy_speed.py --policies bind act motion_tracks diffusion --batch 64 --steps 20 "
            "--backend torch+amp factored+amp+keep factored+amp+keep+cgraph | tee $Q/policy_speed_cgraph.jsonl; "
            "python3 bench/policy_speed.py --policies bind --batch 64 --steps 20 --grid 56 "
            "--backend factored+amp+keep factored+amp+keep+cgraph | tee -a $Q/policy_speed_cgraph.jsonl"},
    # ---- issue 17: the factored tests on CUDA again after the own-view GEMM moved to the compute dtype (fec060f);
    # torch only, so it rides in a first call with policy_speed_cgraph_all
    {"name": "scorer_tests_cuda_b", "est_s": 60, "done": f"{M}/scorer-tests-cuda-h100-2026-12-23.log",
     "cmd": "python3 -m pytest -q -p no:cacheprovider tests/test_factored.py 2>&1 | tail -30"},
    # ---- issues 17 / 23: does the CUDA-graph step (factored keep + torch.compile reduce-overhead: 15.97 against
    # 38.05 ms eager at B64, H200 2026-12-21) hold up in a study cell (stream, checkpoints, resume, evaluations of
    # its checkpoint) and score as the eager cell does? Today's defaults eager and compiled, side by side in one
    # call: the samples/s ratio and both cells' progress. If it does, studies take the compiled step.
    {"name": "cgraph_study_check", "est_s": 420, "done": f"{M}/bind-cgraph-check-h100-2026-12-23.json",
     "cmd": resumable("cg", "python3 bench/ablation.py --root $Q/cg --jobs 4 --steps 2000 --levers defaults_cgraph "
                           "defaults_eager --study-words 'eval_n=50 grid_n=98 ood=false' > $Q/cg.out 2>&1; "
                           "tail -30 $Q/cg.out")},
    # ---- issue 16: the ablation's other levers, as its first six rows (seed 0, 2,000 steps, 50 + 98 episodes),
    # plus the levers together at the reference's P = 56 (the headline's bound: 7.2 mm error, 6.5 mm quantization),
    # first in the list so it starts first. Resumable (.device/abl2); the first six rows stay in
    # bind-ablation-h100-2026-12-21.json. steps2x is not queued: the `all` cell of seed 0 at 4,000 steps (headline,
    # 83 / 64) scored no higher than at 2,000 (ablation, 86 / 68), so the step count is not what bounds it.
    {"name": "ablation_rest", "est_s": 300, "done": f"{M}/bind-ablation-rest-h200-2026-12-21.json",
     "cmd": resumable("abl2", "python3 bench/ablation.py --root $Q/abl2 --jobs 8 --steps 2000 --levers all_grid56 "
                             "grid56 lr_ref grid48 --study-words 'eval_n=50 grid_n=98 ood=false' "
                             "> $Q/abl2.out 2>&1; tail -40 $Q/abl2.out")},
    # ---- issue 16: why servo loses in the carry (headline: lifted 91 vs 97 %, over the plate 77 vs 92 % timed):
    # a grasp waypoint the TCP already sits at costs no tick, so the arm lifts while the fingers close. The same
    # checkpoints (abl2's, still on the warm machine) under servo with the grasp held 25 ticks (the expert's
    # 0.5 s close), beside their servo_settle=0 evaluations.
    {"name": "servo_settle", "est_s": 120, "done": None,
     "cmd": "for c in $Q/abl2/*/cells/*/ $Q/cg/*/cells/*/; do [ -f $c/run/last.pt ] && "
            "[ ! -f $c/eval-full-servo-settle25/summary.json ]"
            " && python3 -m bindgen.cli eval ckpt=$c/run/last.pt out=$c/eval-full-servo-settle25 n=50 seed=10000 "
            "split=full cameras=fixed device=cuda protocol=servo servo_settle=25 > $c/eval-settle25.log 2>&1 & done; "
            "wait; grep -h mean_progress $Q/*/*/cells/*/eval-full-servo-settle25/summary.json | cut -c1-300"},
    # ---- issue 16: evaluation-time levers on the check's checkpoints (no training: ~30 s an evaluation, all at
    # once): shorter open-loop execution of the stride-2 chunk (n_action_steps counts frames: 8 and 4 of its 16,
    # a new chunk after 0.8 / 0.4 s instead of 1.6 s) and the servo grasp hold, each beside the cell's own timed /
    # servo evaluations of the same 50 episodes. The placing and centering stages lose the headline's points
    # (71 / 52 % centered, timed / servo): a re-plan closer to the plate may buy them. (ACT's temporal ensemble
    # needs stride 1.)
    {"name": "eval_levers", "est_s": 150, "done": f"{M}/study-cgraph-check-cells-h100-2026-12-23.json",
     "cmd": eval_levers("cg", ("nas8:n_action_steps=8", "nas4:n_action_steps=4",
                               "settle25:protocol=servo servo_settle=25"))},
    # ---- issue 16: the headline's other rows, 3 seeds, both protocols: BIND from 5 demos (the headline's
    # training words) and ACT / Motion Tracks from 5 and 50 (with their OOD-object and 196-grid cells), the two
    # studies side by side on the card. Resumable the same way (.device/bind5, .device/ds). The baselines' cells
    # are the data-scaling study's own (same folder, same words), so study_data_scaling finds them done.
    {"name": "headline_rows", "est_s": 200, "done": None,
     "cmd": resumable("bind5", "python3 -m bindgen.cli study data-scaling out=$Q/bind5 policies=bind demos=5 "
                               "seeds=0,1,2 ood=false steps=4000 batch=32 jobs=3 device=cuda "
                               "'train=backend=factored scorer_amp=true query_cond=tcp_global chunk_stride=2' "
                               "> $Q/bind5.out 2>&1 &")
            + " " + resumable("ds", "python3 -m bindgen.cli study data-scaling out=$Q/ds "
                                    "policies=act,motion_tracks demos=5,50 seeds=0,1,2 steps=4000 batch=32 jobs=6 "
                                    "device=cuda > $Q/base.out 2>&1; wait; tail -n 30 $Q/bind5.out $Q/base.out")},
    # ---- issue 16: the decisive runs for the next machine, side by side (12 trainings on the card):
    # (1) the headline again under today's defaults (graphed step, activations kept, and the timed evaluation
    #     re-planning every 8 frames: 94.6 / 94.8 against 84.1 / 88.3 on two seed-0 checkpoints, 2026-12-23), 3 seeds,
    #     in distribution, OOD object (cube_relative) and the 196 grid;
    # (2) BIND from 5 demos with image augmentation (without: 50 +- 6, memorized), 3 seeds;
    # (3) the augment lever at 50 demos, seed 0, every split (does it lift the grid?), and BIND from 5 demos in
    #     1,000 steps (80 passes over its frames instead of 320: less to memorize);
    # (4) the headline rows' unfinished cells (Motion Tracks' OOD object), resumed from the carried .device/ds;
    # then, on the new headline's checkpoints, the servo protocol's re-plan horizon (servo_waypoints=4 of 8, with
    # and without the grasp hold) beside the reference's whole-chunk servo, and the timed whole chunk for scale.
    {"name": "science_next", "est_s": 200, "done": f"{M}/study-headline-defaults-cells-h100-2026-12-23.json",
     "cmd": "(" + resumable("head2", "python3 bench/ablation.py --root $Q/head2 --jobs 6 --steps 4000 --levers "
                                     "defaults_cgraph --study-words 'seeds=0,1,2' > $Q/head2.out 2>&1; ")
            + eval_levers("head2", ("wp4:protocol=servo servo_waypoints=4",
                                    "wp4settle:protocol=servo servo_waypoints=4 servo_settle=25",
                                    "settle25:protocol=servo servo_settle=25", "whole:n_action_steps=16"))
            + ") > $Q/head2_levers.log 2>&1 & "
            + resumable("bind5a", "python3 -m bindgen.cli study data-scaling out=$Q/bind5a policies=bind demos=5 "
                                  "seeds=0,1,2 ood=false steps=4000 batch=32 jobs=3 device=cuda "
                                  "train=augment=shift,color > $Q/bind5a.out 2>&1 &") + " "
            + resumable("aug", "python3 bench/ablation.py --root $Q/aug --jobs 2 --steps 4000 --levers augment "
                               "> $Q/aug.out 2>&1 &") + " "
            + resumable("bind5s", "python3 -m bindgen.cli study data-scaling out=$Q/bind5s policies=bind demos=5 "
                                  "seeds=0,1,2 ood=false steps=1000 batch=32 jobs=3 device=cuda "
                                  "> $Q/bind5s.out 2>&1 &") + " "
            + resumable("ds", "python3 -m bindgen.cli study data-scaling out=$Q/ds policies=act,motion_tracks "
                              "demos=5,50 seeds=0,1,2 steps=4000 batch=32 jobs=3 device=cuda > $Q/base.out 2>&1; "
                              "wait; tail -n 30 $Q/head2.out $Q/bind5a.out $Q/bind5s.out $Q/aug.out $Q/base.out")},
    # ---- issue 17: the tiled scorer (policy/bind_ops/kernels/tiled.py: the factored scorer's per-candidate part as
    # one Warp kernel per direction, activations on chip, bf16 GEMMs through cuBLASDx), built and CPU-tested
    # 2026-12-23; its CUDA kernels are compiled into the carried cache by prebuild.sh (prebuild_tiled.py). Its
    # CUDA tests, then the scorer alone against ref_gather.py and the factored path (and the loss with its
    # cross-entropy fused or not), then the training step eager and graphed at P32 and P56, all in one call
    # (carry .device/ref).
    {"name": "tiled_tests_cuda", "est_s": 90, "done": f"{M}/tiled-tests-cuda-h100-2026-12-23.log",
     # the CUDA tests only: the staged Warp has no CPU compiler on that machine, so the file's CPU tests fail there
     "cmd": "python3 -m pytest -q -rA -p no:cacheprovider tests/test_tiled.py -k 'cuda and not cooperative' 2>&1 "
            "| tail -15"},
    {"name": "tiled_bench", "est_s": 120, "done": f"{M}/scorer-tiled-h100-2026-12-23.jsonl",
     "cmd": f"python3 {REF} | tee $Q/ref_gather.jsonl; OUT=$Q python3 bench/scorer.py --iters 5 --shapes reference "
            "train_b64_p32 --cases ref_bf16 factored_bf16_keep tiled_bf16 tiled_bf16_xent tiled_bf16_ce"},
    {"name": "policy_speed_tiled", "est_s": 200, "done": f"{M}/policy-speed-tiled-h100-2026-12-23.jsonl",
     # ACT and Motion Tracks in the same run (eager, graphed)
     "cmd": "python3 bench/policy_speed.py --policies bind act motion_tracks --batch 64 --steps 20 "
            "--backend factored+amp+keep "
            "factored+amp+keep+cgraph tiled+amp tiled+amp+cgraph tiled+amp+logits+cgraph "
            "| tee $Q/policy_speed_tiled.jsonl; "
            "python3 bench/policy_speed.py --policies bind --batch 64 --steps 20 --grid 56 --backend "
            "factored+amp+keep+cgraph tiled+amp tiled+amp+cgraph | tee -a $Q/policy_speed_tiled.jsonl"},
    {"name": "equivalence_tiled", "est_s": 150, "done": f"{M}/equivalence-tiled-h100-2026-12-23.jsonl",
     # issue 17's loss-curve check, with torch's noise floor
     "cmd": "OUT=$Q python3 bench/equivalence.py --backends torch torch factored+amp+keep tiled+amp --steps 500"},
    # ---- issue 16: what science_next (2026-12-23, second session) left, 10 trainings on the card instead of 17 (with
    # 17, one evaluation met CUDA out of memory). The headline under today's defaults scored 93 / 93 / 45; the
    # augment lever's seed-0 cell (shift, color) 95.5 / 87 timed / servo against the same seed's 88.5 / 76 without,
    # and 5 demos with it 69 / 63 (seeds 1, 2) against 54 / 39 without; both runs' checkpoints went with the
    # machine. So: (1) the augment lever, 3 seeds, every split, the re-plan levers on each in-distribution cell as
    # soon as it is done (the servo re-plan horizon, the grasp hold, and the servo protocol with the batched Warp
    # IK instead of mink's CPU one: 38-72 s of a 110-180 s servo evaluation was IK on 16 busy cores); (2) BIND from 5
    # demos with augmentation, 3 seeds; (3) the headline's unfinished cell (cube_relative, seed 1). The augment
    # lever's OOD-object cells are left out (7 trainings, not 10): that target is met, and a call's time is short.
    # Superseded by aug12 + headline3 once augmentation became the default (its marker: aug12's record).
    {"name": "science_next2", "est_s": 120, "done": f"{M}/study-augment-cells-h100-2026-12-23.json",
     "cmd": "(" + resumable("aug", eval_levers(
                "aug", ("wp4:protocol=servo servo_waypoints=4",
                        "wp4settle:protocol=servo servo_waypoints=4 servo_settle=25",
                        "settle25:protocol=servo servo_settle=25", "ikwarp:protocol=servo ik=warp"),
                while_running="python3 bench/ablation.py --root $Q/aug --jobs 3 --steps 4000 --levers augment "
                              "--study-words 'seeds=0,1,2 ood=false' > $Q/aug.out 2>&1"))
            + ") > $Q/aug_levers.log 2>&1 & "
            + resumable("bind5a", "python3 -m bindgen.cli study data-scaling out=$Q/bind5a policies=bind demos=5 "
                                  "seeds=0,1,2 ood=false steps=4000 batch=32 jobs=3 device=cuda "
                                  "train=augment=shift,color > $Q/bind5a.out 2>&1 &") + " "
            + resumable("head2", "python3 bench/ablation.py --root $Q/head2 --jobs 1 --steps 4000 --levers "
                                 "defaults_cgraph --study-words 'seeds=0,1,2' > $Q/head2.out 2>&1; "
                                 "wait; tail -n 30 $Q/aug.out $Q/bind5a.out $Q/head2.out")},
    # ---- issue 16, when a session has under ~16 min of device time: the augment lever's decisive slice alone.
    # Seed 0 (2026-12-23, second session, `partial` in study-science-next-cells-h100-2026-12-23.json) scored 95.5
    # timed in distribution against 88.5 without; seeds 1 and 2 in distribution and on the grid, the timed
    # protocol only (a servo evaluation costs 4x a timed one), two trainings on the card.
    {"name": "aug12", "est_s": 120, "done": f"{M}/study-augment-cells-h100-2026-12-23.json",
     "cmd": resumable("aug12", "python3 bench/ablation.py --root $Q/aug12 --jobs 2 --steps 4000 --levers augment "
                               "--study-words 'seeds=1,2 ood=false protocols=timed' > $Q/aug12.out 2>&1; "
                               "tail -30 $Q/aug12.out")},
    # ---- issue 16: the headline under today's defaults (augment=shift,color since 2026-12-23, third session: the
    # augment lever's 3 seeds in distribution 95.5 against 93.3, its 2 seeds on the grid 58.2 against 43.9), 3
    # seeds, in distribution, the 196 grid and OOD object (cube_relative), both protocols; every evaluation with
    # the batched Warp IK (ik=warp: a servo evaluation of 50 episodes took 27 s against 110-180 s with mink's CPU
    # IK; the expert servoes identically with both, tests/test_servo.py).
    {"name": "headline3", "est_s": 120, "done": f"{M}/study-headline3-cells-h200-2026-12-23.json",  # timed rows
     "cmd": resumable("head3", "python3 bench/ablation.py --root $Q/head3 --jobs 6 --steps 4000 --levers defaults "
                               "--study-words 'seeds=0,1,2 eval=ik=warp' > $Q/head3.out 2>&1; tail -30 $Q/head3.out")},
    # ---- issue 17 (and a smoke test of the next jobs' step): since 2026-12-23 (fourth session) the Warp geometry ops
    # are torch custom ops, so BIND's compiled step traces as 1 graph instead of 36 (CPU: compile 114 -> 69 s for a
    # tiny model). The graphed step at P32 and P56 with ACT and Motion Tracks in the same run, and each case's first
    # step (tracing, compiling, capturing: 133 s for the first 50 steps of six cells compiling at once, H200).
    # ---- issue 17: the Triton scorer (backend "triton", 2026-12-24, fifth session; tested on the CPU under Triton's
    # interpreter in float32 only). Its CUDA tests (bf16 included) and its time beside ref_gather.py and the graphed
    # factored scorer, in one call. Torch and Triton only (the device image has both): the staging call runs it.
    # Ran 2026-12-24 (sixth session, H200): 19x less memory than the reference, time level with the graphed default;
    # the bf16 test failed (3.6 % against < 3 %: the sampling coordinates were projected in bf16, fixed since)
    {"name": "triton17_bare", "est_s": 200, "done": f"{M}/scorer-triton-h200-2026-12-24.jsonl",
     "cmd": "python3 -m pytest -q -rA -p no:cacheprovider --tb=short tests/test_triton_scorer.py "
            "> $Q/triton_tests_cuda.log 2>&1; grep -e '^E ' -e PASSED -e FAILED -e SKIPPED $Q/triton_tests_cuda.log "
            "| tail -20; "
            + _scorer_beside_ref("triton", "factored_bf16_keep_graphed triton triton_bf16 triton_bf16_graphed "
                                 "triton_bf16_b128 triton_bf16_w8 triton_bf16_b32")},
    # the CUDA tests again after the fix (with the coordinates' own test), for the staging call (torch + Triton)
    {"name": "triton_tests_bare", "est_s": 90, "done": None,
     "cmd": "python3 -m pytest -q -rA -p no:cacheprovider --tb=short tests/test_triton_scorer.py "
            "tests/test_factored.py -k 'triton or autocast' > $Q/triton_tests_cuda2.log 2>&1; "
            "grep -e '^E ' -e PASSED -e FAILED -e SKIPPED $Q/triton_tests_cuda2.log | tail -20"},
    # where the Triton scorer's time goes (its forward alone was as slow as the reference's whole forward, 2026-12-24):
    # its two kernels against the torch around them, and the factored path's ops beside it, per pass (torch only)
    {"name": "triton_profile_bare", "est_s": 90, "done": None,
     "cmd": "OUT=$Q/profile python3 bench/scorer.py --iters 5 --profile 5 --shapes reference train_b64_p32 --cases "
            "factored_bf16_keep triton_bf16"},
    # the tuned kernel (4 warps, the default since) and tiles of 128 graphed, beside the Warp sampler's graphed
    # scorer (the CUDA default; needs the staged site); then (triton_step) the training step with it, P32 and P56
    {"name": "triton17", "est_s": 170, "done": None,
     "cmd": _scorer_beside_ref("triton2", "factored_bf16_keep_wgather_graphed triton_bf16 triton_bf16_graphed "
                                          "triton_bf16_b128_graphed triton_bf16_w2")},
    {"name": "triton_step", "est_s": 200, "done": None,
     "cmd": "python3 bench/policy_speed.py --policies bind --batch 64 --steps 20 --backend "
            "factored+amp+keep+wgather+tf32+cgraph triton+amp+tf32 triton+amp+tf32+cgraph "
            "| tee $Q/policy_speed_triton.jsonl; "
            "python3 bench/policy_speed.py --policies bind --batch 64 --steps 20 --grid 56 --backend "
            "factored+amp+keep+wgather+tf32+cgraph triton+amp+tf32+cgraph | tee $Q/policy_speed_triton_p56.jsonl"},
    # ---- issue 17: the one-graph step's CUDA tests, run alone first. On an H200 (2026-12-24) the factored step under
    # reduce-overhead gave a gradient 6 % off eager's (backbone.view_embed, the first checked); the test now lists
    # every gradient off and has a row of inductor without CUDA graphs, so this run says which of the two it is.
    # (cold, five cases did not finish in 150 s; these are seven: opcheck, and both factored samplers under aot_eager,
    # inductor alone and inductor with CUDA graphs; the torch backend's passed on the H200)
    # Since then the trainer compiles with inductor's mix-order reduction off (`compile_model`: a GPU-only fusion with
    # known silent gradient bugs in this torch); the second run turns it back on for the failing case: if only that
    # one fails, the fusion was the cause.
    {"name": "compile_tests_cuda", "est_s": 330, "done": None,
     "cmd": _COMPILE_TESTS},
    # ---- issue 17: the scorer as the trainer runs it on CUDA (compiled, inductor's fused elementwise passes, CUDA
    # graphs) against its eager self and ref_gather.py in the same call. With grid_sample it ran on a bare H200
    # (2026-12-24, fourth session: 9.87 ms, 2.42x ref_gather.py; 12.93 ms at B64 P32), but its peak was read after
    # the graph's pool existed (fixed in the bench since). This job: the Warp sampler's graphed scorer (the CUDA
    # default, needs the staged site) beside grid_sample's, both peaks measured from before their compile.
    {"name": "scorer_graphed", "est_s": 150, "done": f"{M}/scorer-graphed-h200-2026-12-24b.jsonl",
     "cmd": _scorer_beside_ref("graphed", "factored_bf16_keep_graphed factored_bf16_keep_wgather_graphed")},
    # the torch-only part of it, for the staging call (call 1 carries .device/ref beside .device/p1 and runs this
    # after copying the site's first part: no staged package is needed), so a machine taken back between the
    # two calls has returned something
    {"name": "scorer_graphed_bare", "est_s": 90, "done": f"{M}/scorer-graphed-h200-2026-12-24b.jsonl",
     "cmd": _scorer_beside_ref("bare", "factored_bf16_keep factored_bf16_keep_graphed")},
    # ---- issue 17 for a call of ~450 s (2026-12-24, third session: machines taken back, starts refused). Ran its
    # first part only (the scorer beside ref_gather.py; by hand after it: the P56 step eager with each sampler and
    # TF32, and graphed with both levers, 32.32 ms); the rest went to wgather_speed.
    {"name": "short17", "est_s": 300, "done": f"{M}/scorer-wgather-h200-2026-12-24.jsonl",
     "cmd": f"python3 {REF} | tee $Q/ref_gather.jsonl; OUT=$Q python3 bench/scorer.py --iters 5 --shapes reference "
            "train_b64_p32 --cases factored_bf16_keep factored_bf16_keep_wgather"},
    # the same tests with the augment_color ablation's trainings behind them (nice'd: the tests' compiles come
    # first), so a call's minutes past the tests go to issue 16; correctness only, no timing is taken in this call
    {"name": "tests_abl4", "est_s": 420, "done": f"{M}/study-augment-color-cells-h200-2026-12-24.json",
     "cmd": _lever_bg("abl4", "augment_color", "nice -n 10 ")
            + "(" + _COMPILE_TESTS + "); wait; tail -n 25 $Q/abl4.out"},
    # timed on an H200 2026-12-24 (471 s with its tests): P32 15.09 ms graphed, P56 38.12, profile beside them
    {"name": "policy_speed_onegraph", "est_s": 480, "done": f"{M}/policy-speed-onegraph-h200-2026-12-24.jsonl",
     # first the custom ops' CUDA tests (opcheck; the compiled step, aot_eager and inductor with CUDA graphs,
     # against eager): the training jobs after this one compile the same step
     # (eager beside graphed: the ratio in the same run)
     "cmd": "timeout -s TERM 150 python3 -m pytest -q -rA -p no:cacheprovider tests/test_compile.py -k cuda 2>&1 "
            "| tail -15 | tee $Q/compile_tests_cuda.log; "
            "python3 bench/policy_speed.py --policies bind act motion_tracks --batch 64 --steps 20 "
            "--backend factored+amp+keep factored+amp+keep+cgraph | tee $Q/policy_speed_onegraph.jsonl; "
            "python3 bench/policy_speed.py --policies bind --batch 64 --steps 20 --grid 56 "
            "--backend factored+amp+keep factored+amp+keep+cgraph | tee -a $Q/policy_speed_onegraph.jsonl; "
            # what bounds the graphed P56 step (issue 17 asks it of every missed target), apart from the timing
            # above so that a profiler failing under CUDA graphs costs no timing record
            "OUT=$Q python3 bench/policy_speed.py --policies bind --batch 64 --steps 5 --grid 56 --profile 3 "
            "--backend factored+amp+keep+cgraph > $Q/policy_speed_p56_profile.jsonl 2>&1"},
    # ---- issue 17: the P56 step's largest kernel was grid_sample's backward (24.8 % of the graphed step, H200
    # 2026-12-24), so scorer_sampler="auto" (the Warp one on CUDA) is the default since (the scorer and the eager
    # step measured faster in one call: docs/measurements/*wgather*-h200-2026-12-24*) and the trainer's bf16 runs
    # use TF32 for the float32 GEMMs.
    # Graphed, in one run: grid_sample, the Warp sampler, and both levers (32.32 ms alone in a later call);
    # then the P32 pair (its target, <= 20 ms, was met with grid_sample: 15.09 ms)
    {"name": "wgather_speed", "est_s": 260, "done": None,
     "cmd": "python3 bench/policy_speed.py --policies bind --batch 64 --steps 20 --grid 56 --backend "
            "factored+amp+keep+gsample+cgraph factored+amp+keep+wgather+cgraph factored+amp+keep+wgather+tf32+cgraph "
            "| tee $Q/policy_speed_wgather.jsonl"},
    {"name": "wgather_speed_p32", "est_s": 200, "done": None,
     "cmd": "python3 bench/policy_speed.py --policies bind --batch 64 --steps 20 "
            "--backend factored+amp+keep+gsample+cgraph factored+amp+keep+wgather+tf32+cgraph "
            "| tee $Q/policy_speed_wgather_p32.jsonl"},
    # ---- issues 16 / 23 side by side (14 processes at most): (1) the OOD-object question of headline3 (2026-12-23,
    # fourth session: with shifts and color, 94.7 / 84.5 / 58.7 timed; without augmentation 93.3 / 93.5 / 44.8): the
    # same defaults with color jitter alone, 3 seeds, every split, both protocols; if it keeps the grid and the OOD
    # object, it is the default and this run the headline; (2) the viewpoint curricula, seed 0. (1) ran as abl4
    # (2026-12-24, fifth session), (2) is study_viewpoint's.
    {"name": "science4", "est_s": 120, "done": f"{M}/study-augment-color-cells-h200-2026-12-24.json",
     "cmd": ABL4_BG + VP_SEED0
            + "wait; tail -n 25 $Q/abl4.out $Q/vp.out"},
    # ---- issue 16 for a short lease (the viewpoint cells of science4 need more than one call has, so they would
    # only slow these): the augment_color ablation and BIND from 5 demos side by side, 9 trainings at once; the
    # evaluations a call has no time for run on the CPU here from the weights `--ckpt-mib` brings back
    {"name": "science5", "est_s": 120, "done": f"{M}/study-bind5-ds2-cells-h200-2026-12-24.json",
     "cmd": ABL4_BG + BIND5_DS2
            + "; wait; tail -n 25 $Q/abl4.out $Q/ds2.out"},
    # ---- issue 16, the augment_color ablation alone (3 trainings), for a call with room for nothing more
    {"name": "abl4", "est_s": 120, "done": f"{M}/study-augment-color-cells-h200-2026-12-24.json",
     "cmd": ABL4_BG + "wait; tail -n 25 $Q/abl4.out"},
    # ---- issue 16, after abl4's answer (2026-12-24, fifth session, H200, 3 seeds, timed: color jitter alone 92.1 /
    # 46.1 / 92.1 in distribution / grid / OOD object, shifts and color 94.7 / 58.7 / 84.5, neither 93.3 / 44.8 /
    # 93.5): the shift buys the grid and costs the OOD object; does half of it (3 px) keep some of each?
    {"name": "abl7", "est_s": 120, "done": f"{M}/study-augment-shift3-cells-h200-2026-12-24.json",
     "cmd": _lever_bg("abl7", "augment_shift3") + "wait; tail -n 25 $Q/abl7.out"},
    # ---- issue 16, after abl7's answer (2026-12-24, sixth session, H200, 3 seeds, timed: shifts of up to 3 px give
    # 94.7 / 54.5 / 97.9, all three targets; the default since): the headline's other rows under it, 3 seeds, both
    # protocols: BIND from 5 demos (target >= 80; 75.6 with 6 px) and ACT / Motion Tracks from 50 demos with their
    # OOD-object and grid cells (the data-scaling study's own cells in ds3, so study_data_scaling finds them done;
    # ds2's cells trained with 6 px shifts). 9 trainings at once; about two calls, resumable on a warm machine.
    {"name": "science7", "est_s": 120, "done": None,
     "cmd": "(" + resumable("ds3b", "python3 -m bindgen.cli study data-scaling out=$Q/ds3b policies=bind demos=5 "
                                    "seeds=0,1,2 ood=false steps=4000 batch=32 jobs=3 device=cuda eval=ik=warp "
                                    "> $Q/ds3b.out 2>&1") + ") & "
            + resumable("ds3", "python3 -m bindgen.cli study data-scaling out=$Q/ds3 policies=act,motion_tracks "
                               "demos=50 seeds=0,1,2 steps=4000 batch=32 jobs=6 device=cuda eval=ik=warp "
                               "> $Q/ds3.out 2>&1")
            + "; wait; tail -n 25 $Q/ds3b.out $Q/ds3.out"},
    # ---- issue 16, after science5's answer: is the augmented runs' seed spread (OOD object 77-94) undertraining?
    # Today's defaults at 8,000 steps, 3 seeds, every split (about two calls: 6 trainings of twice 426 s)
    {"name": "science6", "est_s": 120, "done": None,
     "cmd": resumable("abl6", "python3 bench/ablation.py --root $Q/abl6 --jobs 6 --steps 4000 --levers defaults_2x "
                              "--study-words 'seeds=0,1,2 eval=ik=warp' > $Q/abl6.out 2>&1; tail -30 $Q/abl6.out")},
    # ---- issue 16: BIND from 5 demos under today's defaults, 3 seeds, after headline3 when a call has room for one
    # of the two only (the data-scaling study's own cells in ds2, as in science3)
    {"name": "bind5_ds2", "est_s": 120, "done": f"{M}/study-bind5-ds2-cells-h200-2026-12-24.json",
     "cmd": BIND5_DS2 + "; tail -n 25 $Q/ds2.out"},
    # ---- issues 16 / 23, side by side on the card (14 processes at most, under the 17 that met CUDA out of memory
    # once): (1) headline3, then BIND from 5 demos under the same defaults, 3 seeds (the data-scaling study's own
    # cells in ds2, so study_data_scaling finds them done); (2) the viewpoint curricula, seed 0 (the new result; its
    # cells wait on their stream's simulated batches, so they fill the card's gaps). Both resumable on a warm
    # machine; a later `seeds=0,1,2` finds seed 0's cells done.
    {"name": "science3", "est_s": 120, "done": None,
     "cmd": "(" + resumable("head3", "python3 bench/ablation.py --root $Q/head3 --jobs 6 --steps 4000 --levers "
                                     "defaults --study-words 'seeds=0,1,2 eval=ik=warp' > $Q/head3.out 2>&1; ")
            + BIND5_DS2 + ") & "
            + VP_SEED0
            + "wait; tail -n 25 $Q/head3.out $Q/ds2.out $Q/vp.out"},
    # ---- issue 23: the viewpoint curricula (each cell: its 200-demo budget in ~13 simulated batches, see
    # policy/study.py VIEW_SIM_BATCHES), then data scaling (resumable the same way: .device/vp, .device/ds3), under
    # today's defaults: the cells of .device/ds (the headline rows, trained without augmentation) would be refused
    # by a study whose training words now augment, so data scaling starts a new folder. Evaluations with ik=warp.
    {"name": "study_viewpoint", "est_s": 200, "done": None,
     "cmd": resumable("vp", "python3 -m bindgen.cli study viewpoint out=$Q/vp policies=bind,act budget=200 "
                            "steps=4000 batch=32 jobs=8 seeds=0,1,2 device=cuda eval=ik=warp > $Q/vp.out 2>&1; "
                            "tail -40 $Q/vp.out")},
    {"name": "study_data_scaling", "est_s": 200, "done": None,
     "cmd": resumable("ds3", "python3 -m bindgen.cli study data-scaling out=$Q/ds3 steps=4000 batch=32 jobs=6 "
                             "device=cuda eval=ik=warp > $Q/ds3.out 2>&1; tail -40 $Q/ds3.out")},
    # ---- issue 20: the diffusion row on cube, and BIND / ACT / diffusion on stack (50 demos, one seed)
    {"name": "diffusion_stack", "est_s": 200, "done": None,
     # both studies at once (5 trainings: the card holds 14), evaluations with the batched Warp IK as the others
     "cmd": "(" + resumable("diff", "python3 -m bindgen.cli study data-scaling out=$Q/diff policies=diffusion "
                                   "demos=50 seeds=0 steps=4000 batch=32 jobs=3 device=cuda eval=ik=warp "
                                   "> $Q/diff.out 2>&1") + ") & "
            + resumable("stack", "python3 -m bindgen.cli study data-scaling out=$Q/stack scene=stack "
                                 "policies=bind,act,diffusion demos=50 seeds=0 ood=false view_eval=false steps=4000 "
                                 "batch=32 jobs=3 device=cuda eval=ik=warp > $Q/stack.out 2>&1")
            + "; wait; tail -n 20 $Q/diff.out $Q/stack.out"},
    # ---- issue 18: the >= 20,000-demo soak (about 5 min on an H100 at the best measured JPEG rate, 4,431/min)
    # (started when 4 minutes are left, below its ~5: a soak stopped at the call's limit still has every batch's
    # memory and rate samples, the flatness question, if not the 20,000 demos)
    {"name": "soak", "est_s": 240, "done": None,
     "cmd": "python3 bench/soak.py --jsonl $Q/soak.jsonl -- n=20000 image_format=jpeg out=/tmp/soak 2>&1 | tail -20"},
    {"name": "policy_speed_compile", "est_s": 120, "done": f"{M}/policy-speed-compile-h100-2026-12-21.jsonl",
     "cmd": "python3 bench/policy_speed.py --policies bind act --batch 64 --steps 20 "
            "--backend factored+amp+keep+compile | tee $Q/policy_speed_compile.jsonl"},
]

# issues 16 / 17: cgraph_study_check (then eval_levers on its checkpoints) and headline_rows side by side in one
# call (the check's two cells alone leave the card idle). All are resumable, so the same command on the same warm
# machine goes on; headline_rows' final `wait` also waits for the check.
_BY_NAME = {j["name"]: j for j in JOBS}
JOBS.insert(JOBS.index(_BY_NAME["headline_rows"]) + 1,
            {"name": "cg_and_headline_rows", "est_s": 200, "done": _BY_NAME["cgraph_study_check"]["done"],
             "cmd": f"({_BY_NAME['cgraph_study_check']['cmd']}; {_BY_NAME['eval_levers']['cmd']}) "
                    "> $Q/cg_job.log 2>&1 & "
                    f"{_BY_NAME['headline_rows']['cmd']}"})
