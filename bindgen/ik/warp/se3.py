"""SE(3) and SO(3) in Warp functions, with mink's conventions (float32; the solver's frame error and its Jacobian).

Quaternions are Warp's (xyzw) inside the functions; `target_quat` reads bindgen's wxyz targets. Angles in [rad].
"""

import warp as wp

SERIES_THETA = 0.5
"""Below this rotation angle [rad] the SE(3) Jacobian coefficients use their Taylor series (float32)."""

JLOG_IDENTITY_THETA2 = 1.0e-10
"""mink returns jlog = I when the squared rotation angle of T_tb is below this (its EPS) [rad^2]."""


@wp.func
def series_or(theta: float, direct: float, s0: float, s1: float, s2: float, s3: float) -> float:
    if theta < SERIES_THETA:
        t2 = theta * theta
        return s0 + t2 * (s1 + t2 * (s2 + t2 * s3))
    return direct


@wp.func
def cot_coeff(theta: float) -> float:
    """(1 - (theta/2) cot(theta/2)) / theta^2, the W^2 coefficient of SO(3)'s ljacinv (= SE(3)'s V^-1)."""
    direct = 0.0
    if theta >= SERIES_THETA:
        half = 0.5 * theta
        direct = (1.0 - half * wp.cos(half) / wp.sin(half)) / (theta * theta)
    return series_or(theta, direct, 1.0 / 12.0, 1.0 / 720.0, 1.0 / 30240.0, 1.0 / 1209600.0)


@wp.func
def so3_log(r: wp.quat) -> wp.vec3:
    """Rotation vector [rad] of a unit quaternion (mink's SO3.log: w >= 0, 2 atan2(|v|, w) v/|v|)."""
    v = wp.vec3(r[0], r[1], r[2])
    w = r[3]
    if w < 0.0:
        v = -v
        w = -w
    n = wp.length(v)
    if n < 1.0e-30:
        return wp.vec3(0.0)
    return (2.0 * wp.atan2(n, w) / n) * v


@wp.func
def so3_ljacinv(omega: wp.vec3) -> wp.mat33:
    """SO(3) left-Jacobian inverse I - W/2 + k W^2 (also SE(3) log's V^-1)."""
    W = wp.skew(omega)
    return wp.identity(3, float) - 0.5 * W + cot_coeff(wp.length(omega)) * (W @ W)


@wp.func
def se3_q(rho: wp.vec3, omega: wp.vec3) -> wp.mat33:
    """The Q(rho, omega) block of SE(3)'s left Jacobian (mink's _getQ, Sola et al. eq. 180)."""
    theta = wp.length(omega)
    b = 0.0
    c = 0.0
    d = 0.0
    if theta >= SERIES_THETA:
        t2 = theta * theta
        t4 = t2 * t2
        st = wp.sin(theta)
        ct = wp.cos(theta)
        b = (theta - st) / (t2 * theta)
        c = (1.0 - 0.5 * t2 - ct) / t4
        d = (2.0 * theta - 3.0 * st + theta * ct) / (2.0 * t4 * theta)
    b = series_or(theta, b, 1.0 / 6.0, -1.0 / 120.0, 1.0 / 5040.0, -1.0 / 362880.0)
    c = series_or(theta, c, -1.0 / 24.0, 1.0 / 720.0, -1.0 / 40320.0, 1.0 / 3628800.0)
    d = series_or(theta, d, 1.0 / 120.0, -1.0 / 2520.0, 1.0 / 120960.0, -1.0 / 9979200.0)
    V = wp.skew(rho)
    W = wp.skew(omega)
    VW = V @ W
    WV = wp.transpose(VW)
    WVW = WV @ W
    VWW = VW @ W
    return 0.5 * V + b * (WV + VW + WVW) - c * (VWW - wp.transpose(VWW) - 3.0 * WVW) + d * (WVW @ W + W @ WVW)


@wp.func
def target_quat(quat_in: wp.array3d[float], tick: int, worldid: int) -> wp.quat:
    """Target orientation (wxyz in memory) as a normalized Warp quaternion (xyzw)."""
    return wp.normalize(wp.quat(quat_in[tick, worldid, 1], quat_in[tick, worldid, 2], quat_in[tick, worldid, 3],
                                quat_in[tick, worldid, 0]))


@wp.func
def rotation_angle(a: wp.quat, b: wp.quat) -> float:
    """Angle [rad] of the rotation between two unit quaternions, accurate near 0."""
    rel = wp.quat_inverse(a) * b
    return 2.0 * wp.atan2(wp.length(wp.vec3(rel[0], rel[1], rel[2])), wp.abs(rel[3]))
