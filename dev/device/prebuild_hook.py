"""Imported by sitecustomize.py when PREBUILD_CUDA=1: while a bindgen command runs on the CPU, every Warp module
it launches is also compiled for CUDA (sm_$PREBUILD_ARCH cubin, default 90, with the launch's block_dim) into the
kernel cache, so a bare H100/H200 finds those kernels cached. Modules whose code or block_dim differs between
CPU and CUDA (mujoco-warp's tiled solvers) are still compiled on the GPU. Not yet verified on a GPU."""

import os
import sys
import threading

import warp as wp
import warp._src.context as ctx

ARCH = int(os.environ.get("PREBUILD_ARCH", "90"))
_done: set = set()
_lock = threading.Lock()
_launch = ctx.launch


def _compile_cuda(kernel, block_dim, args) -> None:
    m = kernel.module
    if kernel.is_generic:
        try:
            kernel._add_normalized_overload(kernel.infer_argument_types(args))
        except Exception:
            return
    bd = block_dim if block_dim is not None else m.options["block_dim"]
    try:
        key = (m.name, m.get_module_hash(bd), bd)
    except Exception:
        return
    with _lock:
        if key in _done:
            return
        _done.add(key)
    try:
        out_dir = os.path.join(wp.config.kernel_cache_dir, m.get_module_identifier(bd))
        name = m._get_compile_output_name(None, ARCH, "", use_ptx=False, block_dim=bd)
        m._compile(None, out_dir, name, ARCH, use_ptx=False, options=m.resolved_options[bd])
    except Exception as e:  # reported, never breaks the CPU run
        print(f"[prebuild] {m.name} block_dim={bd}: {type(e).__name__}: {str(e)[:200]}", file=sys.stderr)


def launch(kernel, dim, inputs=(), outputs=(), *args, **kwargs):
    r = _launch(kernel, dim, inputs, outputs, *args, **kwargs)
    _compile_cuda(kernel, kwargs.get("block_dim"), list(inputs) + list(outputs))
    return r


ctx.launch = launch
wp.launch = launch
