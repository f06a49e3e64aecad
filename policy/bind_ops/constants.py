"""BIND geometry constants, defined once: the torch reference and the Warp kernels (`kernels/`) both read them."""

MIN_DEPTH = 1e-4
"""Smallest depth [m] in front of a camera that counts as visible."""

PARALLEL_EPS = 1e-6
"""A ray with |dir_z| <= PARALLEL_EPS * |dir| is treated as parallel to the height planes."""

INVALID_LOGIT = -1e9
"""Logit given to invalid candidates by `CandidateScorer.forward` (finite, so a softmax never sees all -inf)."""

GATHER_BACKENDS = ("auto", "torch", "warp")
SCORER_BACKENDS = ("torch", "warp", "fused")
