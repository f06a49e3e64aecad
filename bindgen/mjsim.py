"""Plain-MuJoCo (CPU, `mujoco.mj_step`) rollouts: the reference for mujoco-warp and the CPU baseline.

Episode set-up shared with the batched simulator: the target body's position (and, for a scene with
`SceneTask.target_yaw`, its orientation: the yaw about +Z replaces the MJCF's), the scene camera's
pose and fovy are model fields (`body_pos`, `body_quat`, `cam_pos`, `cam_quat`, `cam_fovy`), and every episode
starts from `initial_qpos` (arm at home, gripper open, object at its sampled pose) at rest, with
the ctrl of the home pose and an open gripper.
"""

from __future__ import annotations

import numpy as np

from bindgen.camera import extrinsics_from_mujoco, intrinsics_from_fovy
from bindgen.errors import ConfigError, ShapeError
from bindgen.rotation import mat_to_quat, mat_to_rot6d, yaw_quat
from bindgen.types import EEFPlan, EpisodeParams, IKResult, Rollout, SceneTask


def load_model(task: SceneTask):
    """Compiles the task's MJCF into a fresh `mujoco.MjModel`.

    Raises:
        ConfigError: The MJCF is missing or does not compile (the message names the scene, the file and
            MuJoCo's first line of complaint).
    """
    import mujoco

    try:
        return mujoco.MjModel.from_xml_path(str(task.mjcf))
    except ValueError as err:  # mujoco's "XML Error: ..." / "XML parse error ..." (several lines)
        first = " ".join(str(err).split())
        raise ConfigError(f"scene {task.name!r}: its MJCF {str(task.mjcf)!r} does not load: {first}; "
                          "fix the file or choose another scene=") from None


class SceneIndex:
    """Ids and addresses of the task's named elements in a compiled model.

    Attributes:
        arm_qadr: (n_arm,) qpos addresses of the arm joints.
        finger_qadr: (n_fingers,) qpos addresses of the finger joints.
        obj_qadr: qpos address of the object's free joint (pos 3 + quat 4).
        obj_vadr: qvel address of the object's free joint (linear velocity first, world frame).
        target_body: Body id of the target.
        tcp_site: Site id of the TCP.
        cams: Camera ids in `task.cameras.names` order.
        ctrl_arm: (n_arm,) actuator ids of the arm actuators.
        ctrl_gripper: Actuator id of the gripper.
        pair_lut: (ngeom, ngeom) int64 bit k set when the geom pair belongs to contact pair k.
    """

    def __init__(self, task: SceneTask, model):
        import mujoco

        def ident(kind, name):
            i = mujoco.mj_name2id(model, kind, name)
            if i < 0:
                raise ConfigError(f"scene {task.name!r}: no {kind.name[6:].lower()} named {name!r} in {task.mjcf}")
            return i

        J, B, S, C, A, G = (mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_SITE,
                            mujoco.mjtObj.mjOBJ_CAMERA, mujoco.mjtObj.mjOBJ_ACTUATOR, mujoco.mjtObj.mjOBJ_GEOM)
        self.arm_qadr = np.array([model.jnt_qposadr[ident(J, n)] for n in task.arm_joints])
        self.finger_qadr = np.array([model.jnt_qposadr[ident(J, n)] for n in task.gripper_joints])
        obj_joint = ident(J, task.object_joint)
        if model.jnt_type[obj_joint] != mujoco.mjtJoint.mjJNT_FREE:
            raise ConfigError(f"scene {task.name!r}: object joint {task.object_joint!r} must be a free joint")
        self.obj_qadr = int(model.jnt_qposadr[obj_joint])
        self.obj_vadr = int(model.jnt_dofadr[obj_joint])
        self.obj_body = ident(B, task.object_body)
        self.target_body = ident(B, task.target_body)
        self.tcp_site = ident(S, task.tcp_site)
        self.cams = np.array([ident(C, n) for n in task.cameras.names])
        self.scene_cam = int(self.cams[0])
        self.ctrl_arm = np.array([ident(A, n) for n in task.arm_actuators])
        self.ctrl_gripper = ident(A, task.gripper_actuator)
        covered = set(self.ctrl_arm.tolist()) | {self.ctrl_gripper}
        if len(covered) != model.nu or len(self.ctrl_arm) != len(self.arm_qadr):
            raise ConfigError(f"scene {task.name!r}: the MJCF has {model.nu} actuators; the task names "
                              f"{len(covered)} (arm_actuators + gripper_actuator) and must name all of them, "
                              f"one per arm joint")
        self.pair_lut = np.zeros((model.ngeom, model.ngeom), dtype=np.int64)
        for k, (geoms_a, geoms_b) in enumerate(task.contact_pairs.values()):
            for ga in geoms_a:
                for gb in geoms_b:
                    a, b = ident(G, ga), ident(G, gb)
                    self.pair_lut[a, b] |= 1 << k
                    self.pair_lut[b, a] |= 1 << k
        self.n_pairs = len(task.contact_pairs)


def initial_qpos(task: SceneTask, model, params: EpisodeParams) -> np.ndarray:
    """(B, nq) initial joint positions: model.qpos0 with the arm at home, the fingers open (the
    opening split evenly) and the object at (object_pos, yaw about +Z)."""
    idx = SceneIndex(task, model)
    B = len(params)
    q = np.repeat(np.asarray(model.qpos0, dtype=np.float64)[None], B, axis=0)
    q[:, idx.arm_qadr] = np.asarray(task.home_qpos)
    q[:, idx.finger_qadr] = task.gripper_open / len(idx.finger_qadr)
    q[:, idx.obj_qadr:idx.obj_qadr + 3] = params.object_pos
    q[:, idx.obj_qadr + 3:idx.obj_qadr + 7] = yaw_quat(params.object_yaw)
    return q


def initial_ctrl(task: SceneTask, model) -> np.ndarray:
    """(nu,) ctrl holding the home pose with the gripper open."""
    idx = SceneIndex(task, model)
    ctrl = np.zeros(model.nu)
    ctrl[idx.ctrl_arm] = task.home_qpos
    ctrl[idx.ctrl_gripper] = task.gripper_open
    return ctrl


def set_episode(task: SceneTask, model, data, params: EpisodeParams, row: int) -> None:
    """Sets `model` and `data` to episode `row` of `params` (model fields, initial state, mj_forward)."""
    import mujoco

    idx = SceneIndex(task, model)
    model.body_pos[idx.target_body] = params.target_pos[row]
    if task.target_yaw is not None:
        model.body_quat[idx.target_body] = yaw_quat(params.target_yaw[row])
    model.cam_pos[idx.scene_cam] = params.cam_pos[row]
    model.cam_quat[idx.scene_cam] = params.cam_quat[row]
    model.cam_fovy[idx.scene_cam] = params.cam_fovy[row]
    mujoco.mj_resetData(model, data)
    data.qpos[:] = initial_qpos(task, model, params.take(slice(row, row + 1)))[0]
    data.ctrl[:] = initial_ctrl(task, model)
    mujoco.mj_forward(model, data)


def build_model(task: SceneTask, params: EpisodeParams | None = None, row: int = 0):
    """A fresh (MjModel, MjData) pair, set to episode `row` of `params` when given (else the MJCF's
    defaults with the arm at home and the gripper open)."""
    import mujoco

    model = load_model(task)
    data = mujoco.MjData(model)
    if params is not None:
        set_episode(task, model, data, params, row)
    else:
        idx = SceneIndex(task, model)
        data.qpos[idx.arm_qadr] = task.home_qpos
        data.qpos[idx.finger_qadr] = task.gripper_open / len(idx.finger_qadr)
        data.ctrl[:] = initial_ctrl(task, model)
        mujoco.mj_forward(model, data)
    return model, data


def plan_to_ctrl(task: SceneTask, plan: EEFPlan, ik: IKResult, model=None) -> np.ndarray:
    """(B, N, nu) actuator commands in actuator order: arm actuators from the IK joint solution,
    the gripper actuator from the plan's gripper command."""
    model = load_model(task) if model is None else model
    idx = SceneIndex(task, model)
    B, N = plan.gripper.shape
    if ik.qpos.shape != (B, N, len(idx.ctrl_arm)):
        raise ShapeError(f"IKResult.qpos must be (B, N, n_arm) = {(B, N, len(idx.ctrl_arm))}, got {ik.qpos.shape}")
    ctrl = np.full((B, N, model.nu), np.nan)
    ctrl[..., idx.ctrl_arm] = ik.qpos
    ctrl[..., idx.ctrl_gripper] = plan.gripper
    return ctrl


def _action_from_ctrl(task: SceneTask, model, idx: SceneIndex, ctrl_frames: np.ndarray) -> np.ndarray:
    """(F, 10) TCP [pos, rot6d, gripper] that the commanded arm joints reach (forward kinematics)."""
    import mujoco

    data = mujoco.MjData(model)
    out = np.empty((len(ctrl_frames), 10))
    for f, c in enumerate(ctrl_frames):
        data.qpos[idx.arm_qadr] = c[idx.ctrl_arm]
        mujoco.mj_kinematics(model, data)
        out[f, :3] = data.site_xpos[idx.tcp_site]
        out[f, 3:9] = mat_to_rot6d(data.site_xmat[idx.tcp_site].reshape(3, 3))
        out[f, 9] = c[idx.ctrl_gripper]
    return out


def rollout_mujoco(task: SceneTask, params: EpisodeParams, ctrl: np.ndarray, plan: EEFPlan | None = None, *,
                   width: int = 128, height: int = 128, render: bool = False) -> Rollout:
    """Simulates B episodes one after another with `mujoco.mj_step` and records them.

    Each control tick writes ctrl[b, i] and takes round(control_dt / timestep) physics steps;
    frame f is recorded after f * record_every ticks, so (T - 1) * record_every ticks run.

    Args:
        task: The scene.
        params: B episodes.
        ctrl: (B, N >= (T - 1) * record_every, nu) actuator commands per tick.
        plan: The EEF plan behind `ctrl`; when given, Rollout.action is its target at each frame,
            otherwise the TCP pose the commanded joints reach (forward kinematics).
        width: Image width for the intrinsics [px].
        height: Image height for the intrinsics [px].
        render: Also render every recorded camera at every frame with MuJoCo's own OpenGL renderer
            (`mujoco.Renderer`; headless needs `MUJOCO_GL=egl` or `osmesa`).

    Returns:
        Rollout of B episodes, T = task.n_frames frames; images only when `render`.
    """
    import mujoco

    model = load_model(task)
    data = mujoco.MjData(model)
    idx = SceneIndex(task, model)
    B, T, R = len(params), task.n_frames, task.record_every
    ticks = (T - 1) * R
    ctrl = np.asarray(ctrl, dtype=np.float64)
    if ctrl.ndim != 3 or ctrl.shape[0] != B or ctrl.shape[1] < ticks or ctrl.shape[2] != model.nu:
        raise ShapeError(f"ctrl must be (B={B}, N>={ticks}, nu={model.nu}), got {ctrl.shape}")
    substeps = int(round(task.control_dt / model.opt.timestep))
    if not np.isclose(substeps * model.opt.timestep, task.control_dt):
        raise ConfigError(f"control_dt {task.control_dt} is not a multiple of the MJCF timestep {model.opt.timestep}")
    ncam = len(idx.cams)
    n_arm = len(idx.arm_qadr)

    def nan(*shape):
        return np.full(shape, np.nan)

    out = dict(tcp_pos=nan(B, T, 3), tcp_quat=nan(B, T, 4), gripper=nan(B, T), qpos=nan(B, T, n_arm),
               object_pos=nan(B, T, 3), object_quat=nan(B, T, 4), object_linvel=nan(B, T, 3),
               target_pos=nan(B, 3), target_yaw=nan(B), extrinsics=nan(B, T, ncam, 4, 4),
               intrinsics=nan(B, T, ncam, 3, 3))
    contacts = np.zeros((B, T, idx.n_pairs), dtype=bool)
    renderer = mujoco.Renderer(model, height, width) if render else None
    images = {name: np.zeros((B, T, height, width, 3), np.uint8) for name in task.cameras.names} if render else {}
    diverged = np.zeros(B, dtype=bool)
    overflow = np.zeros(B, dtype=bool)
    bits = 1 << np.arange(idx.n_pairs)
    full_warnings = [mujoco.mjtWarning.mjWARN_CONTACTFULL, mujoco.mjtWarning.mjWARN_CNSTRFULL]

    def record(b, f, mask):
        site_mat = data.site_xmat[idx.tcp_site].reshape(3, 3)
        out["tcp_pos"][b, f] = data.site_xpos[idx.tcp_site]
        out["tcp_quat"][b, f] = mat_to_quat(site_mat)
        out["gripper"][b, f] = data.qpos[idx.finger_qadr].sum()
        out["qpos"][b, f] = data.qpos[idx.arm_qadr]
        out["object_pos"][b, f] = data.qpos[idx.obj_qadr:idx.obj_qadr + 3]
        out["object_quat"][b, f] = data.qpos[idx.obj_qadr + 3:idx.obj_qadr + 7]
        out["object_linvel"][b, f] = data.qvel[idx.obj_vadr:idx.obj_vadr + 3]
        out["extrinsics"][b, f] = extrinsics_from_mujoco(data.cam_xpos[idx.cams], data.cam_xmat[idx.cams])
        contacts[b, f] = (mask & bits) != 0
        for name in images:
            renderer.update_scene(data, camera=name)
            images[name][b, f] = renderer.render()

    def touching() -> int:
        n = data.ncon
        if n == 0:
            return 0
        g = data.contact.geom[:n]
        return int(np.bitwise_or.reduce(idx.pair_lut[g[:, 0], g[:, 1]]))

    for b in range(len(params)):
        set_episode(task, model, data, params, b)
        out["target_pos"][b] = data.xpos[idx.target_body]
        xmat = data.xmat[idx.target_body]  # row-major 3x3: yaw of the body's x axis
        out["target_yaw"][b] = np.arctan2(xmat[3], xmat[0])
        out["intrinsics"][b] = intrinsics_from_fovy(model.cam_fovy[idx.cams], width, height)[None]
        record(b, 0, touching())
        mask = 0
        for i in range(ticks):
            data.ctrl[:] = ctrl[b, i]
            for _ in range(substeps):
                mujoco.mj_step(model, data)
                mask |= touching()
            if (i + 1) % R == 0:
                record(b, (i + 1) // R, mask)
                mask = 0
        # MuJoCo resets the state on a bad acceleration (mjWARN_BADQACC): count it as divergence.
        unstable = data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0
        diverged[b] = unstable or not np.isfinite(out["object_pos"][b]).all() or not np.isfinite(data.qvel).all()
        overflow[b] = any(data.warning[w].number > 0 for w in full_warnings)

    frames = np.arange(T) * R
    if plan is not None:
        from bindgen.expert import plan_action

        action = plan_action(plan, R, T, dtype=np.float64)
    else:
        action = np.stack([_action_from_ctrl(task, model, idx, ctrl[b, frames]) for b in range(B)])
    if renderer is not None:
        renderer.close()
    return Rollout(contacts=contacts, action=action, diverged=diverged, overflow=overflow, images=images, **out)
