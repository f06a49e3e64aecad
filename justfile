# bindgen recipes. Words after a recipe are key=value options, forwarded unchanged to the CLI,
# which rejects unknown keys:  just generate scene=cube n=50 seed=0 out=data/cube
set positional-arguments

python := env_var_or_default("PYTHON", "python")

default:
    @just --list

# Generate successful demos as a LeRobot v3 dataset (keys: scene n seed nworld out split cameras res device rerun overwrite ik_workers deterministic)
generate *args:
    {{python}} -m bindgen.cli generate "$@"

# Log a dataset (path=DIR; episodes=N play one after another, episode=E alone) or open a rerun file (path=FILE.rrd)
view *args:
    {{python}} -m bindgen.cli view "$@"

# Train a policy (policy=bind|act|motion_tracks|diffusion source=stream|DATASET_DIR ...)
train *args:
    {{python}} -m bindgen.cli train "$@"

# Closed-loop evaluation of a checkpoint (ckpt=... split=...)
eval *args:
    {{python}} -m bindgen.cli eval "$@"

# Studies: just study data-scaling ... | just study viewpoint ...
study *args:
    {{python}} -m bindgen.cli study "$@"

# Run the test suite
test *args:
    {{python}} -m pytest "$@"

# Lint
lint:
    {{python}} -m ruff check bindgen policy scenes tests bench

# Throughput benchmark (one JSON line per case)
bench *args:
    {{python}} bench/generate.py "$@"

# Soak: one generate to disk, memory and demos/min sampled every batch (--jsonl PATH, then generate's words)
soak *args:
    {{python}} bench/soak.py "$@"
