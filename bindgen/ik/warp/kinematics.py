"""The TCP site's pose and Jacobian at q, from the arm's chain of bodies and joints, in one Warp function.

The solver's kernel evaluates the TCP site's pose and Jacobian itself, from the chain of bodies
and hinge/slide joints between the world and the site, read from the model (`site_chain`):
MuJoCo's `mj_kinematics` recursion (parent frame * body offset, then each joint's rotation about
its anchor) and `mj_jacSite`'s columns (hinge: [axis x (p - anchor); axis], slide: [axis; 0]).
This keeps a whole tick - kinematics, Jacobian, QP, integration, kinematics at the new q and the
TCP errors - in one thread per world (registers and ~200 B of local memory), and a whole plan in
ONE kernel launch that loops over its ticks, instead of several mujoco-warp launches per tick over
every body of the scene (`mjw.kinematics`, `mjw.com_pos`, `support.jac`) with their state in
global memory.
`tests/test_ik_warp.py` compares it with `mj_kinematics`/`mj_jacSite` on the full scene.
"""

import functools

import mujoco
import numpy as np
import warp as wp

from bindgen.errors import ConfigError

CHAIN_BODY, CHAIN_HINGE, CHAIN_SLIDE = 0, 1, 2
"""Kinds of chain entries: a body's offset from its parent, a hinge joint, a slide joint."""


@functools.cache
def site_kinematics_func(nv: int):
    """`site_kinematics` for an arm of `nv` dofs (q a length-nv vector, Jacobians 3 x nv)."""
    vecn = wp.types.vector(nv, float)
    mat3n = wp.types.matrix((3, nv), float)

    @wp.func
    def site_kinematics(
        # Model:
        chain_type: wp.array[int],
        chain_dof: wp.array[int],
        chain_pos: wp.array[wp.vec3],
        chain_axis: wp.array[wp.vec3],
        chain_quat: wp.array[wp.quat],
        chain_qpos0: wp.array[float],
        site_pos: wp.vec3,
        site_quat: wp.quat,
        # In:
        q: vecn,
    ):
        """Site position, orientation and world-aligned Jacobian (jacp, jacr) at q, as mj_kinematics/mj_jacSite."""
        p = wp.vec3(0.0)
        r = wp.quat_identity(float)
        jacp = mat3n()
        jacr = mat3n()
        for e in range(chain_type.shape[0]):
            kind = chain_type[e]
            if kind == CHAIN_BODY:
                p = p + wp.quat_rotate(r, chain_pos[e])
                r = wp.normalize(r * chain_quat[e])
            else:
                dof = chain_dof[e]
                axis = wp.quat_rotate(r, chain_axis[e])
                anchor = p + wp.quat_rotate(r, chain_pos[e])
                angle = q[dof] - chain_qpos0[e]
                if kind == CHAIN_HINGE:
                    r = wp.normalize(r * wp.quat_from_axis_angle(chain_axis[e], angle))
                    p = anchor - wp.quat_rotate(r, chain_pos[e])
                    lin = -wp.cross(axis, anchor)  # + axis x p_site, added below
                    for k in range(3):
                        jacp[k, dof] = lin[k]
                        jacr[k, dof] = axis[k]
                else:
                    p = p + angle * axis
                    for k in range(3):
                        jacp[k, dof] = axis[k]
        p_site = p + wp.quat_rotate(r, site_pos)
        r_site = wp.normalize(r * site_quat)
        for i in range(nv):
            lin = wp.cross(wp.vec3(jacr[0, i], jacr[1, i], jacr[2, i]), p_site)
            for k in range(3):
                jacp[k, i] = jacp[k, i] + lin[k]
        return p_site, r_site, jacp, jacr

    return site_kinematics


def site_chain(model: mujoco.MjModel, site_id: int) -> dict[str, np.ndarray]:
    """The bodies and joints from the world to a site's body, in kinematic order.

    Returns:
        type (E,) int (0 body offset, 1 hinge, 2 slide), dof (E,) int, pos (E, 3) (body offset or
        joint anchor in its body), axis (E, 3) (joint axis in its body), quat (E, 4) xyzw (body
        offset rotation), qpos0 (E,) (joint reference position).
    """
    path = []
    b = int(model.site_bodyid[site_id])
    while b != 0:
        path.append(b)
        b = int(model.body_parentid[b])
    rows = []
    for b in reversed(path):
        w, x, y, z = model.body_quat[b]
        rows.append((CHAIN_BODY, -1, model.body_pos[b], np.zeros(3), (x, y, z, w), 0.0))
        for j in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b]):
            kind = {int(mujoco.mjtJoint.mjJNT_HINGE): CHAIN_HINGE, int(mujoco.mjtJoint.mjJNT_SLIDE): CHAIN_SLIDE}.get(
                int(model.jnt_type[j]))
            if kind is None:
                raise ConfigError(f"WarpIK supports hinge and slide arm joints; joint {model.joint(j).name!r} "
                                  f"has type {mujoco.mjtJoint(model.jnt_type[j]).name}")
            rows.append((kind, int(model.jnt_dofadr[j]), model.jnt_pos[j], model.jnt_axis[j], (0.0, 0.0, 0.0, 1.0),
                         float(model.qpos0[model.jnt_qposadr[j]])))
    cols = list(zip(*rows, strict=True))
    return dict(type=np.array(cols[0], np.int32), dof=np.array(cols[1], np.int32),
                pos=np.array(cols[2], np.float32), axis=np.array(cols[3], np.float32),
                quat=np.array(cols[4], np.float32), qpos0=np.array(cols[5], np.float32))
