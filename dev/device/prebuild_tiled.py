"""Compiles the tiled scorer's CUDA kernels (policy/bind_ops/kernels/tiled.py) into the Warp kernel cache on a
machine without a GPU, for prebuild.sh: the CPU never launches them at CUDA's block sizes (its blocks are one
thread), so prebuild_hook's launch hook cannot see them, and their cuBLASDx GEMMs cost minutes each to compile
cold (forward ~100 s, backward ~250 s on 2 cores). Variants: BIND's default shapes (C 32, hidden 64-64, chunk 8,
32 heights) in bf16, and tests/test_tiled.py's CUDA test shapes in bf16 and float32; each with the logits and the
fused cross-entropy (`ce`). Prints each kernel's shared
memory per block (the cache's .meta), which must stay under an H100 SM's 232,448 bytes."""

from __future__ import annotations

import glob
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
import prebuild_hook  # noqa: E402  (sets the CUDA arch from PREBUILD_ARCH)
import warp as wp  # noqa: E402

from policy.bind_ops.kernels import tiled  # noqa: E402

VARIANTS = [(32, 64, 64, 8, 32, True), (5, 16, 16, 3, 5, True), (5, 16, 16, 3, 5, False)]
"""(C, H1, H2, T, D, bf16)."""


def main() -> int:
    wp.init()
    only = sys.argv[1:]  # "logits" / "ce": one variant (two processes share the cores)
    for C, H1, H2, T, D, bf16 in VARIANTS:
        for ce, i in ((ce, i) for ce in (False, True) for i in (0, 1)):
            if only and only[0] != ("ce" if ce else "logits"):
                continue
            direction = ("forward", "backward")[i]
            M = tiled.CUDA_BLOCK[direction]
            kernel = tiled.tiled_kernels(C, H1, H2, T, D, M, bf16, ce)[i]
            t = time.time()
            prebuild_hook._compile_cuda(kernel, M, [])
            ident = kernel.module.get_module_identifier(M)
            meta = glob.glob(os.path.join(wp.config.kernel_cache_dir, ident, "*.meta"))
            smem = max((v for f in meta for v in json.loads(open(f).read()).values()), default=None)
            print(f"[prebuild_tiled] {direction} ce={ce} C={C} H={H1}/{H2} T={T} D={D} M={M} bf16={bf16}: "
                  f"{time.time() - t:.0f} s, shared memory {smem} B", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
