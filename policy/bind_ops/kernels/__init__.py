"""Warp kernels for BIND: candidate volume, projection + bilinear gathering (forward and backward), the fused
candidate scorer and nearest-candidate targets. Host functions take Warp arrays and are short sequences of
`wp.launch`; the torch adapter (zero-copy, autograd) is `policy.bind_ops.warp_adapter`. Design and determinism:
docs/kernels.md.
"""

from bindgen.warp_runtime import init_warp
from policy.bind_ops.kernels.binned import binned_scratch_sizes, gather_backward_binned
from policy.bind_ops.kernels.gather import (
    gather_backward_atomic,
    gather_backward_scatter,
    gather_forward,
    scatter_plan,
)
from policy.bind_ops.kernels.nearest import n_chunks, nearest_candidate
from policy.bind_ops.kernels.volume import candidate_volume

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
