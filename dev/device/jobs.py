"""The device queue's jobs, most valuable first (see gpu_queue.py). `done`: a path in the checkout whose existence
means the job's record is already committed; `$Q` is the folder packed into $OUT."""

M = "docs/measurements"
REF = ".device/ref/ref_gather.py"  # a copy of ../shared/bench/ref_gather.py (shared/ does not travel)

JOBS = [
    # ---- issue 17: the scorer's CUDA tests and timing, the torch baseline in the same call -----------------
    {"name": "scorer_tests_cuda", "est_s": 60, "done": None,
     "cmd": "python3 -m pytest -q -p no:cacheprovider tests/test_factored.py 2>&1 | tail -30"},
    {"name": "ref_gather", "est_s": 40, "done": None,
     "cmd": f"python3 {REF} | tee $Q/ref_gather.jsonl"},
    {"name": "scorer_bench", "est_s": 55, "done": None,  # 7 cases x 2 shapes
     "cmd": "OUT=$Q python3 bench/scorer.py --iters 5 --shapes reference train_b64_p32"},
    {"name": "policy_speed", "est_s": 90, "done": None,
     "cmd": "OUT=$Q python3 bench/policy_speed.py --policies bind act motion_tracks diffusion --batch 64 --steps 10 "
            "--backend torch torch+amp factored+amp factored+amp+keep | tee $Q/policy_speed.jsonl"},
    {"name": "equivalence", "est_s": 100, "done": None,
     "cmd": "OUT=$Q python3 bench/equivalence.py --backends torch factored+amp factored+amp+keep --steps 500"},
    {"name": "policy_speed_p56", "est_s": 60, "done": None,
     "cmd": "python3 bench/policy_speed.py --policies bind --batch 64 --steps 10 --grid 56 "
            "--backend torch factored+amp factored+amp+keep | tee $Q/policy_speed_p56.jsonl"},
    {"name": "policy_speed_profile", "est_s": 60, "done": None,
     "cmd": "OUT=$Q python3 bench/policy_speed.py --policies bind --batch 64 --steps 10 --profile 3 "
            "--backend factored+amp factored+amp+keep | tee $Q/policy_speed_profile.jsonl"},
    # ---- issue 16: the lever ablation (needs the staged packages: `. dev/device/inst.sh`) -----------------
    {"name": "ablation", "est_s": 300, "done": None,
     "cmd": "python3 bench/ablation.py --root $Q/abl --jobs 6 --steps 2000 --levers baseline factored height_data "
            "tcp_query stride2 all --study-words 'eval_n=50 grid_n=98 ood=false' 2>&1 | tail -40"},
    # ---- issue 16: the 3-seed headline with the levers together (resumable: carry $Q/head back to go on) -----
    {"name": "headline", "est_s": 480, "done": None,
     "cmd": "python3 bench/ablation.py --root $Q/head --jobs 6 --steps 4000 --levers all "
            "--study-words 'seeds=0,1,2' 2>&1 | tail -40"},
    {"name": "policy_speed_compile", "est_s": 120, "done": None,
     "cmd": "python3 bench/policy_speed.py --policies bind act --batch 64 --steps 20 "
            "--backend factored+amp+keep+compile | tee $Q/policy_speed_compile.jsonl"},
]
