"""Warp kernels for BIND: candidate volume, projection + bilinear gathering (forward and backward), the fused
candidate scorer and nearest-candidate targets. Host functions take Warp arrays and are short sequences of
`wp.launch`; the torch adapter (zero-copy, autograd) is `policy.ops`. Design and determinism: docs/kernels.md.
"""

from bindgen.kernels.gather import (
    binned_scratch_sizes,
    gather_backward_atomic,
    gather_backward_binned,
    gather_backward_scatter,
    gather_forward,
    scatter_plan,
)
from bindgen.kernels.nearest import n_chunks, nearest_candidate
from bindgen.kernels.volume import candidate_volume
from bindgen.warp_runtime import init_warp

init_warp()

__all__ = [
    "binned_scratch_sizes",
    "candidate_volume",
    "gather_backward_atomic",
    "gather_backward_binned",
    "gather_backward_scatter",
    "gather_forward",
    "n_chunks",
    "nearest_candidate",
    "scatter_plan",
]
