"""Batched simulation, recording and rendering of a scene in mujoco-warp.

`BatchSim` holds `nworld` copies of a scene on one Warp device (CUDA when present, else Warp's
CPU device). Everything is allocated once in `__init__`; a batch of episodes is *loaded* by
writing its inputs (initial state, per-world camera and target placement, the per-tick control
table) into the existing buffers, then *run* by replaying captured graphs:

  reset graph:    reset_data -> set initial qpos -> forward (kinematics for frame 0)
  observe graph:  record frame f (state, cameras, contact flags) -> render -> pack images
  tick graph:     apply ctrl(tick) -> substeps x step -> contact flags -> tick += 1

Open loop (`simulate`), per recorded frame the observe graph is replayed once and the tick graph
record_every times (`act`); kernels read the
tick counter from device memory, so no host round trip happens during an episode. Closed loop
(evaluation), the caller reads the observation between the two and writes the next ticks'
commands with `set_ctrl`. Per-world model fields (scene camera
pose and field of view, target body position, and its orientation for a scene with
`SceneTask.target_yaw`) are batched through `put_model(batch_sizes=...)`
and assigned in place, never replaced (the graphs hold their pointers).

Divergence (NaN/Inf in qpos/qvel) and contact/constraint overflow are flagged per world; the
generator rejects those episodes.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import mujoco
import numpy as np
import warp as wp

from bindgen.camera import intrinsics_from_fovy
from bindgen.errors import ConfigError, ShapeError
from bindgen.expert import plan_action
from bindgen.mjsim import SceneIndex, initial_qpos, load_model
from bindgen.rotation import mat_to_quat, yaw_quat
from bindgen.sim_kernels import (
    advance_tick,
    apply_ctrl,
    flag_contacts,
    image_histograms,
    pack_images,
    place_static_geoms,
    record_frame,
    set_initial_qpos,
)
from bindgen.types import EEFPlan, EpisodeParams, Rollout, SceneTask
from bindgen.warp_runtime import init_warp, require_cuda

log = logging.getLogger(__name__)
init_warp()  # log level: warnings (no per-module load lines); no missing-CUDA-driver line on CPU-only machines

# Overflow bits that invalidate physics (mujoco_warp OverflowType): nefc, njmax_nnz, broadphase,
# narrowphase, ccd. Solver iteration limits are not errors.
_OVERFLOW_FATAL = (1 << 0) | (1 << 1) | (1 << 2) | (1 << 3) | (1 << 4)

CONTACT_DIST_TOL = 1e-4
"""A contact counts as touching when its distance is below this [m] (penetration is negative)."""


def default_device() -> str:
    """'cuda' when Warp sees a CUDA device, else 'cpu'."""
    init_warp()
    return "cuda" if wp.is_cuda_available() else "cpu"


@dataclass(frozen=True)
class SimConfig:
    """Configuration of a `BatchSim`.

    Attributes:
        nworld: Number of parallel worlds (episodes per batch).
        device: Warp device ('cpu', 'cuda', 'cuda:1', ...); None picks `default_device()`.
        res: Rendered image size (width, height) [px] of every recorded camera.
        render: Render RGB images of every recorded camera at every frame.
        depth: Also render depth (not recorded in datasets yet; kept on device).
        store_images: Keep the images of every frame on the device (needed to return them);
            False renders every frame into one slot (throughput benchmarks).
        nconmax: Contacts allocated per world (also the CCD contact capacity, nccdmax).
        njmax: Constraint rows allocated per world.
        deterministic: mujoco-warp's deterministic mode (stable contact and constraint ordering,
            invariant atomics): bitwise run-to-run reproducible on CUDA, at some cost.
        textures: Render the MJCF's textures (False: flat material colors, faster).
        specular: Specular highlights of lights on materials (default False: diffuse and ambient light only;
            rendering is 1.45x faster on an H100 without them).
    """

    nworld: int
    device: str | None = None
    res: tuple[int, int] = (128, 128)
    render: bool = True
    depth: bool = False
    store_images: bool = True
    nconmax: int = 32
    njmax: int = 128
    deterministic: bool = False
    textures: bool = True
    specular: bool = False

    def __post_init__(self):
        if not isinstance(self.nworld, (int, np.integer)) or self.nworld < 1:
            raise ConfigError(f"nworld must be a positive integer, got {self.nworld!r}")
        w, h = self.res
        if not (8 <= w <= 2048 and 8 <= h <= 2048):
            raise ConfigError(f"res must be (width, height) with each in [8, 2048], got {self.res!r}")
        if self.nconmax < 1 or self.njmax < 1:
            raise ConfigError(f"nconmax and njmax must be positive, got {self.nconmax}, {self.njmax}")


# --------------------------------------------------------------------------------------------
# Scene set-up
# --------------------------------------------------------------------------------------------


def _static_target_geoms(task: SceneTask, mjm: mujoco.MjModel, body: int) -> wp.array | None:
    """Geoms of the target body when it is static (welded to the world, not mocap), else None.

    The target's position is a per-world `body_pos`; a static body's geoms then need their world poses
    written at reset (`sim_kernels.place_static_geoms`), which handles a child of the world body with its own geoms;
    a static target nested deeper, or with static descendants carrying geoms, is refused.
    """
    if mjm.body_weldid[body] != 0 or mjm.body_mocapid[mjm.body_rootid[body]] != -1:
        return None  # moving body: kinematics places its geoms
    if mjm.body_parentid[body] != 0:
        raise ConfigError(f"scene {task.name!r}: static target body {task.target_body!r} must be a child of the "
                          f"world body (its body_pos is set as a world position)")

    def below(b: int) -> bool:
        while b > 0:
            b = int(mjm.body_parentid[b])
            if b == body:
                return True
        return False

    nested = [b for b in range(mjm.nbody) if mjm.body_geomnum[b] > 0 and below(b)]
    if nested:
        names = [mujoco.mj_id2name(mjm, mujoco.mjtObj.mjOBJ_BODY, b) for b in nested]
        raise ConfigError(f"scene {task.name!r}: static target body {task.target_body!r} has bodies with geoms "
                          f"below it {names}; put the target's geoms on the body itself")
    geoms = np.flatnonzero(mjm.geom_bodyid == body).astype(np.int32)
    return wp.array(geoms, dtype=int) if len(geoms) else None


# --------------------------------------------------------------------------------------------
# Host side
# --------------------------------------------------------------------------------------------


def camera_intrinsics(mjm: mujoco.MjModel, idx: SceneIndex, params: EpisodeParams, res) -> np.ndarray:
    """K of every recorded camera (B, ncam, 3, 3) [px]; the scene camera's fovy varies per episode."""
    w, h = res
    fovy = np.tile(mjm.cam_fovy[idx.cams], (len(params), 1)).astype(np.float64)
    fovy[:, 0] = params.cam_fovy
    return intrinsics_from_fovy(fovy, w, h)


class BatchSim:
    """`nworld` worlds of one scene in mujoco-warp with captured step, record and render graphs."""

    def __init__(self, task: SceneTask, cfg: SimConfig):
        import mujoco_warp as mjw

        self.task = task
        self.cfg = cfg
        if isinstance(cfg.device, str) and cfg.device.startswith("cuda"):
            require_cuda(cfg.device)
        self.device = wp.get_device(cfg.device or default_device())
        self.mjm = load_model(task)
        mjm = self.mjm
        self.idx = SceneIndex(task, mjm)
        if mjm.cam_mode[self.idx.scene_cam] != mujoco.mjtCamLight.mjCAMLIGHT_FIXED or \
                mjm.cam_bodyid[self.idx.scene_cam] != 0:
            raise ConfigError(f"scene camera {task.cameras.scene_camera!r} must be a fixed camera on the world body")
        self.nworld = nw = int(cfg.nworld)
        self.n_frames = task.n_frames
        self.substeps = int(round(task.control_dt / mjm.opt.timestep))
        if not np.isclose(self.substeps * mjm.opt.timestep, task.control_dt):
            raise ConfigError(f"control_dt {task.control_dt} is not a multiple of the timestep {mjm.opt.timestep}")
        ncam = len(self.idx.cams)
        npair = len(task.contact_pairs)
        W, H = cfg.res

        with wp.ScopedDevice(self.device):
            batch = {"cam_pos": nw, "cam_quat": nw, "cam_fovy": nw, "body_pos": nw}
            if task.target_yaw is not None:
                batch["body_quat"] = nw  # the target's yaw; other scenes keep the shared field
            self.m = mjw.put_model(mjm, batch_sizes=batch)
            self.m.opt.warn_overflow = 0  # we read d.overflow per world instead of printing
            if cfg.deterministic:
                self.m.opt.deterministic = 7  # DeterminismType.ALL
            mjd = mujoco.MjData(mjm)
            mujoco.mj_forward(mjm, mjd)
            self.d = mjw.put_data(mjm, mjd, nworld=nw, nconmax=cfg.nconmax, njmax=cfg.njmax, nccdmax=cfg.nconmax)
            self.rc = None
            if cfg.render:
                self.rc = mjw.create_render_context(
                    mjm, nw, cam_res=(W, H), render_rgb=True, render_depth=cfg.depth,
                    cam_active=[int(c) for c in self.idx.cams], use_precomputed_rays=False,
                    use_textures=cfg.textures, enable_specular=cfg.specular,
                )
                # mujoco-warp orders active cameras by id; map our camera order onto its slots.
                order = np.argsort(np.argsort(self.idx.cams))
                self._rgb_adr = wp.array(self.rc.rgb_adr.numpy()[order].astype(np.int32), dtype=int)
            # Inputs written per batch (never replaced):
            self.qpos_init = wp.zeros((nw, mjm.nq), dtype=float)
            self.ctrl_table = wp.zeros((task.episode_ticks, nw, mjm.nu), dtype=float)
            self.tick = wp.zeros(1, dtype=int)
            self.flags = wp.zeros((nw, max(npair, 1)), dtype=int)
            self.pair_lut = wp.array(self.idx.pair_lut.astype(np.int32), dtype=int)
            self.arm_qposadr = wp.array(self.idx.arm_qadr.astype(np.int32), dtype=int)
            self.finger_qposadr = wp.array(self.idx.finger_qadr.astype(np.int32), dtype=int)
            self.cam_ids = wp.array(self.idx.cams.astype(np.int32), dtype=int)
            self._target_geoms = _static_target_geoms(task, mjm, self.idx.target_body)
            # Outputs (nworld, T, ...):
            T = self.n_frames
            self.out = dict(
                tcp_pos=wp.zeros((nw, T), dtype=wp.vec3),
                tcp_mat=wp.zeros((nw, T), dtype=wp.mat33),
                gripper=wp.zeros((nw, T), dtype=float),
                qpos=wp.zeros((nw, T, len(task.arm_joints)), dtype=float),
                object_pos=wp.zeros((nw, T), dtype=wp.vec3),
                object_quat=wp.zeros((nw, T), dtype=wp.quat),
                object_linvel=wp.zeros((nw, T), dtype=wp.vec3),
                contacts=wp.zeros((nw, T, max(npair, 1)), dtype=wp.int8),
                extrinsics=wp.zeros((nw, T * ncam), dtype=wp.mat44),
                bad=wp.zeros(nw, dtype=int),
            )
            nslot = T if cfg.store_images else 1
            self.images = wp.zeros((ncam * nw, nslot, H * W, 3), dtype=wp.uint8) if cfg.render else None
            # Per-episode pixel-value counts of the stored images (`rollout(image_hist=True)`), zeroed per use.
            self._hist = wp.zeros((ncam, nw, 3, 256), dtype=int) if cfg.render and cfg.store_images else None

            # Warm up (compiles and loads every kernel), then capture. A frame's control ticks replay the one
            # tick graph (`act`): capturing them as one graph would record record_every x substeps steps'
            # launches (seconds of host work on the CPU) for a graph that does the same.
            self._reset_ops()
            self._observe_ops()
            self._tick_ops()
            self.reset_graph = self._capture(self._reset_ops)
            self.observe_graph = self._capture(self._observe_ops)
            self.tick_graph = self._capture(self._tick_ops)
        self.params: EpisodeParams | None = None
        self.n_active = 0
        self.frame = 0  # host mirror of the device tick counter / record_every
        self.ticks = 0  # host mirror of the device tick counter

    # ---------------------------------------------------------------- captured sequences

    def _capture(self, fn):
        with wp.ScopedCapture(device=self.device) as cap:
            fn()
        return cap.graph

    def _reset_ops(self):
        import mujoco_warp as mjw

        m, d = self.m, self.d
        mjw.reset_data(m, d)
        wp.launch(set_initial_qpos, dim=(self.nworld, self.mjm.nq), inputs=[self.qpos_init], outputs=[d.qpos])
        if self._target_geoms is not None:
            wp.launch(place_static_geoms, dim=(self.nworld, self._target_geoms.shape[0]),
                      inputs=[m.body_pos, m.body_quat, m.geom_pos, m.geom_quat, self.idx.target_body,
                              self._target_geoms],
                      outputs=[d.geom_xpos, d.geom_xmat])
        mjw.forward(m, d)
        self.tick.zero_()
        self.flags.zero_()
        self.out["bad"].zero_()

    def _observe_ops(self):
        import mujoco_warp as mjw

        m, d, o, task, idx = self.m, self.d, self.out, self.task, self.idx
        wp.launch(
            record_frame,
            dim=self.nworld,
            inputs=[self.tick, d.qpos, d.qvel, d.xpos, d.xquat, d.site_xpos, d.site_xmat, d.cam_xpos, d.cam_xmat,
                    d.overflow, task.record_every, idx.tcp_site, idx.obj_body, idx.obj_vadr,
                    self.arm_qposadr, self.finger_qposadr, self.cam_ids, _OVERFLOW_FATAL],
            outputs=[self.flags, o["tcp_pos"], o["tcp_mat"], o["gripper"], o["qpos"], o["object_pos"],
                     o["object_quat"], o["object_linvel"], o["contacts"], o["extrinsics"], o["bad"]],
        )
        if self.rc is not None:
            mjw.refit_bvh(m, d, self.rc)
            mjw.render(m, d, self.rc)
            W, H = self.cfg.res
            wp.launch(
                pack_images,
                dim=(len(idx.cams), self.nworld, W * H),
                inputs=[self.tick, self.rc.rgb_data, self._rgb_adr, task.record_every, self.nworld,
                        int(self.cfg.store_images)],
                outputs=[self.images],
            )

    def _tick_ops(self):
        import mujoco_warp as mjw

        m, d, task = self.m, self.d, self.task
        npair = len(task.contact_pairs)
        wp.launch(apply_ctrl, dim=(self.nworld, self.mjm.nu), inputs=[self.tick, self.ctrl_table],
                  outputs=[d.ctrl])
        for _ in range(self.substeps):
            mjw.step(m, d)
            if npair:
                wp.launch(
                    flag_contacts,
                    dim=d.naconmax,
                    inputs=[d.nacon, d.contact.dist, d.contact.geom, d.contact.worldid, self.pair_lut, npair,
                            CONTACT_DIST_TOL],
                    outputs=[self.flags],
                )
        wp.launch(advance_tick, dim=1, outputs=[self.tick])

    # ---------------------------------------------------------------- batches

    def load(self, params: EpisodeParams, ctrl: np.ndarray | None = None) -> None:
        """Writes a batch of B <= nworld episodes into the simulator's buffers.

        Args:
            params: The episodes' randomization.
            ctrl: (B, episode_ticks, nu) actuator commands per control tick, or None for closed-loop
                control (`set_ctrl` before each `act`).
        """
        B = len(params)
        N, nu = self.task.episode_ticks, self.mjm.nu
        if not 1 <= B <= self.nworld:
            raise ConfigError(f"batch of {B} episodes does not fit nworld={self.nworld}")
        if ctrl is not None and ctrl.shape != (B, N, nu):
            raise ConfigError(f"ctrl must have shape {(B, N, nu)}, got {ctrl.shape}")
        self._pad = pad = np.r_[np.arange(B), np.zeros(self.nworld - B, dtype=np.int64)]  # idle worlds copy row 0
        full = params.take(pad)
        self.qpos_init.assign(initial_qpos(self.task, self.mjm, full))
        if ctrl is not None:
            self.ctrl_table.assign(np.ascontiguousarray(np.swapaxes(ctrl[pad], 0, 1)))
        else:
            self.ctrl_table.zero_()
        sc = self.idx.scene_cam
        cam_pos = self.m.cam_pos.numpy()
        cam_quat = self.m.cam_quat.numpy()
        cam_fovy = self.m.cam_fovy.numpy()
        body_pos = self.m.body_pos.numpy()
        cam_pos[:, sc] = full.cam_pos
        cam_quat[:, sc] = full.cam_quat
        cam_fovy[:, sc] = full.cam_fovy
        body_pos[:, self.idx.target_body] = full.target_pos
        if self.task.target_yaw is not None:
            body_quat = self.m.body_quat.numpy()
            body_quat[:, self.idx.target_body] = yaw_quat(full.target_yaw)
            self.m.body_quat.assign(body_quat)
        self.m.cam_pos.assign(cam_pos)
        self.m.cam_quat.assign(cam_quat)
        self.m.cam_fovy.assign(cam_fovy)
        self.m.body_pos.assign(body_pos)
        self.params = params
        self.n_active = B

    def simulate(self, on_frame=None) -> None:
        """Runs the loaded batch to the end of the episode (asynchronous on CUDA).

        Args:
            on_frame: Called with the number of frames done after each frame's ticks were launched (on the
                CPU: simulated; on CUDA: only enqueued), e.g. for a progress bar.
        """
        self.reset()
        for f in range(self.n_frames):
            self.observe()
            self.act()
            if on_frame is not None:
                on_frame(f + 1)

    # Closed-loop stepping: reset(), then per frame observe() -> (read obs, set_ctrl) -> act().

    def reset(self) -> None:
        """Resets every world to its loaded initial state (frame 0)."""
        if self.params is None:
            raise ConfigError("BatchSim.reset called before load")
        wp.capture_launch(self.reset_graph)
        self.frame = 0
        self.ticks = 0

    def observe(self) -> None:
        """Records and renders the current frame (into slot `self.frame`)."""
        if self.frame >= self.n_frames:
            raise ConfigError(f"episode is over: all {self.n_frames} frames were observed")
        if self.ticks % self.task.record_every:
            raise ConfigError(f"observe at tick {self.ticks}, between frames: frames are recorded every "
                              f"{self.task.record_every} ticks")
        wp.capture_launch(self.observe_graph)

    def act(self) -> None:
        """Runs the `record_every` control ticks that follow the current frame."""
        if self.ticks % self.task.record_every:
            raise ConfigError(f"act at tick {self.ticks}, between frames; finish the frame with act_tick")
        for _ in range(self.task.record_every):
            wp.capture_launch(self.tick_graph)
        self.frame += 1
        self.ticks += self.task.record_every

    # Closed loop at the control rate: reset(), then per tick [observe() at every frame boundary] ->
    # set_ctrl_tick() -> act_tick(); `tcp_now()` reads the TCP between ticks.

    def act_tick(self) -> None:
        """Runs one control tick (its command from `set_ctrl_tick`); every record_every ticks a frame is due."""
        wp.capture_launch(self.tick_graph)
        self.ticks += 1
        self.frame = self.ticks // self.task.record_every

    def set_ctrl_tick(self, ctrl: np.ndarray) -> None:
        """Sets the command of the next tick: ctrl (B, nu) for the B loaded episodes (host array)."""
        nu, B = self.mjm.nu, self.n_active
        if tuple(ctrl.shape) != (B, nu):
            raise ConfigError(f"set_ctrl_tick expects shape {(B, nu)}, got {tuple(ctrl.shape)}")
        if self.ticks >= self.ctrl_table.shape[0]:
            raise ConfigError(f"episode is over: all {self.ctrl_table.shape[0]} ticks were run")
        self.ctrl_table[self.ticks:self.ticks + 1].assign(
            np.ascontiguousarray(np.asarray(ctrl)[self._pad][None], dtype=np.float32))

    def tcp_now(self) -> np.ndarray:
        """(B, 3) [m] TCP positions of the B loaded episodes now (host copy; kinematics of the last substep)."""
        return np.array(self.d.site_xpos.numpy()[:self.n_active, self.idx.tcp_site], dtype=np.float64)

    def set_ctrl(self, ctrl: np.ndarray) -> None:
        """Sets the commands of the ticks following the current frame.

        Args:
            ctrl: (B, record_every, nu) for the B loaded episodes (host array or torch tensor).
        """
        k, nu, B = self.task.record_every, self.mjm.nu, self.n_active
        if tuple(ctrl.shape) != (B, k, nu):
            raise ConfigError(f"set_ctrl expects shape {(B, k, nu)}, got {tuple(ctrl.shape)}")
        t0 = self.ticks
        rows = self.ctrl_table[t0:t0 + k]
        if hasattr(ctrl, "detach"):  # torch: stays on the device
            import torch

            full = torch.as_tensor(ctrl, dtype=torch.float32)[torch.as_tensor(self._pad, device=ctrl.device)]
            wp.copy(rows, wp.from_torch(full.transpose(0, 1).contiguous().to(wp.device_to_torch(self.device))))
        else:
            rows.assign(np.ascontiguousarray(np.swapaxes(np.asarray(ctrl)[self._pad], 0, 1), dtype=np.float32))

    def torch_views(self) -> dict:
        """Zero-copy torch views of the device records (all nworld rows; the first n_active are live).

        Keys: images (ncam, nworld, T, H, W, 3) uint8 (when images are stored), tcp_pos (nworld, T, 3),
        tcp_mat (nworld, T, 3, 3), gripper (nworld, T), qpos (nworld, T, n_arm), object_pos (nworld, T, 3),
        extrinsics (nworld, T, ncam, 4, 4).
        """
        import torch

        B, T, ncam = self.nworld, self.n_frames, len(self.idx.cams)
        o = self.out
        v = {
            "tcp_pos": wp.to_torch(o["tcp_pos"]),
            "tcp_mat": wp.to_torch(o["tcp_mat"]).reshape(B, T, 3, 3),
            "gripper": wp.to_torch(o["gripper"]),
            "qpos": wp.to_torch(o["qpos"]),
            "object_pos": wp.to_torch(o["object_pos"]),
            "extrinsics": wp.to_torch(o["extrinsics"]).reshape(B, T, ncam, 4, 4),
        }
        if self.images is not None and self.cfg.store_images:
            W, H = self.cfg.res
            v["images"] = wp.to_torch(self.images).view(torch.uint8).reshape(ncam, B, T, H, W, 3)
        return v

    def rollout(self, plan: EEFPlan | None = None, with_images: bool = True,
                image_out: dict[str, np.ndarray] | None = None, image_hist: bool = False) -> Rollout:
        """Copies the finished batch to the host as a `Rollout` of the B active episodes.

        The arrays are copies (on Warp's CPU device `.numpy()` would alias the simulator's buffers,
        which the next batch overwrites); images are copied once, device to host, for the B active worlds only.

        Args:
            plan: The batch's plan (for the recorded actions).
            with_images: Copy the images too.
            image_out: Where the images go (camera -> uint8 (>= B, T, H, W, 3), C-contiguous; e.g. a
                `DatasetWriter.frame_buffer`'s shared memory): copied there straight from the device, and
                `rollout.images` are views of its first B rows. None: fresh arrays.
            image_hist: Also count each episode's pixel values per channel on the device
                (`Rollout.image_hist`, (B, 3, 256) per camera: what the dataset writer's image stats need, so
                its encoders do not recount them on the host).
        """
        B, T = self.n_active, self.n_frames
        o = {k: np.array(v.numpy()[:B]) for k, v in self.out.items()}
        ncam = len(self.idx.cams)
        tcp_mat = o["tcp_mat"].reshape(B, T, 3, 3)
        images = {}
        if with_images and self.images is not None and self.cfg.store_images:
            W, H = self.cfg.res
            nw, alias = self.nworld, self.device.is_cpu
            for c, name in enumerate(self.task.cameras.names):
                src = self.images[c * nw:c * nw + B]
                if image_out is None:
                    im = src.numpy().reshape(B, T, H, W, 3)
                    images[name] = np.array(im) if alias else im
                    continue
                dst = image_out.get(name)
                if dst is None or dst.dtype != np.uint8 or dst.shape[0] < B or dst.shape[1:] != (T, H, W, 3) \
                        or not dst.flags.c_contiguous or not dst.flags.writeable:
                    got = None if dst is None else (dst.dtype, dst.shape)
                    raise ShapeError(f"image_out[{name!r}] must be a writable C-contiguous uint8 array of shape "
                                     f"(>= {B}, {T}, {H}, {W}, 3), got {got}")
                view = dst[:B]
                wp.copy(wp.array(view.reshape(B, T, H * W, 3), dtype=wp.uint8, device="cpu", copy=False), src)
                images[name] = view
            if image_out is not None:
                wp.synchronize_device(self.device)
        hists = {}
        if with_images and image_hist and self._hist is not None and B:
            W, H = self.cfg.res
            self._hist.zero_()
            wp.launch(image_histograms, dim=(self._hist.shape[0], B, T * H),
                      inputs=[self.images, self.nworld, W, H], outputs=[self._hist], device=self.device)
            hn = self._hist.numpy()[:, :B].astype(np.int64)  # a copy (the buffer is reused)
            hists = {name: hn[c] for c, name in enumerate(self.task.cameras.names)}
        K = camera_intrinsics(self.mjm, self.idx, self.params, self.cfg.res)
        action = (plan_action(plan, self.task.record_every, T) if plan is not None
                  else np.zeros((B, T, 10), np.float32))
        return Rollout(
            tcp_pos=o["tcp_pos"].reshape(B, T, 3).astype(np.float64),
            tcp_quat=mat_to_quat(tcp_mat),
            gripper=o["gripper"].astype(np.float64),
            qpos=o["qpos"].astype(np.float64),
            object_pos=o["object_pos"].reshape(B, T, 3).astype(np.float64),
            object_quat=o["object_quat"].reshape(B, T, 4).astype(np.float64),  # mujoco-warp stores wxyz
            object_linvel=o["object_linvel"].reshape(B, T, 3).astype(np.float64),
            target_pos=np.asarray(self.params.target_pos, dtype=np.float64),
            target_yaw=np.asarray(self.params.target_yaw, dtype=np.float64),
            contacts=o["contacts"][..., : len(self.task.contact_pairs)].astype(bool),
            action=action,
            intrinsics=np.broadcast_to(K[:, None], (B, T, ncam, 3, 3)).astype(np.float32),
            extrinsics=o["extrinsics"].reshape(B, T, ncam, 4, 4).astype(np.float32),
            images=images,
            image_hist=hists,
            diverged=(o["bad"] & 1).astype(bool),
            overflow=(o["bad"] & 2).astype(bool),
        )
