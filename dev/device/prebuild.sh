#!/usr/bin/env bash
# Fill the Warp kernel cache with CUDA cubins on a machine without a GPU (NVRTC needs no driver), by running the
# device workloads on the CPU with prebuild_hook.py (spawned workers and study cells inherit it), then pack
# the CUDA part as .device/cache/warpcache.tgz for inst.sh. ~25 min on 2 cores with a cold cache.
set -euo pipefail
root=$(git rev-parse --show-toplevel); cd "$root"
export PREBUILD_CUDA=1 PYTHONPATH="$root/dev/device${PYTHONPATH:+:$PYTHONPATH}"
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
python -m bindgen.cli generate scene=cube n=8 nworld=8 out="$tmp/gen" ik=warp device=cpu
python -m bindgen.cli study viewpoint out="$tmp/vp" steps=4 batch=2 eval_n=2 grid_n=2 heldout_n=2 budget=8 jobs=1 \
  device=cpu policies=bind,act curricula=fixed,adaptive
python bench/kernels.py --device cpu --small
python dev/device/prebuild_tiled.py  # the tiled scorer at its CUDA block sizes (~12 min cold on 2 cores)
cache=$(python -c "import warp as wp; wp.init(); print(wp.config.kernel_cache_dir)" 2>/dev/null | tail -1)
mkdir -p .device/cache
(cd "$(dirname "$cache")/.." && find "warp/$(basename "$cache")" \( -name '*.cubin' -o -name '*.meta' \) -print) > "$tmp/list"
tar -C "$(dirname "$cache")/.." -czf .device/cache/warpcache.tgz -T "$tmp/list"
ls -la .device/cache/warpcache.tgz
