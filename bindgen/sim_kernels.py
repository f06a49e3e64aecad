"""The Warp kernels of `bindgen.sim.BatchSim`, one per step of its graphs (reset, observe, tick) and the image
histograms of its sanity check. Parameters are fenced as in mujoco_warp (`# Model:`, `# Data in:`, `# In:`,
`# Data out:`, `# Out:`); every kernel is launched with one thread per world (and per joint, geom, camera or
pixel run where its `dim` says so).
"""

import warp as wp


@wp.kernel
def set_initial_qpos(
    # In:
    qpos_init_in: wp.array2d[float],
    # Data out:
    qpos_out: wp.array2d[float],
):
    worldid, i = wp.tid()
    qpos_out[worldid, i] = qpos_init_in[worldid, i]


@wp.func
def mat_from_wxyz(q: wp.quat) -> wp.mat33:
    """Rotation matrix of a MuJoCo-order (w, x, y, z) quaternion stored in a wp.quat (Warp's order is xyzw)."""
    return wp.quat_to_matrix(wp.quat(q[1], q[2], q[3], q[0]))


@wp.kernel
def place_static_geoms(
    # Model:
    body_pos: wp.array2d[wp.vec3],
    body_quat: wp.array2d[wp.quat],
    geom_pos: wp.array2d[wp.vec3],
    geom_quat: wp.array2d[wp.quat],
    # In:
    body_id: int,
    geom_ids_in: wp.array[int],
    # Data out:
    geom_xpos_out: wp.array2d[wp.vec3],
    geom_xmat_out: wp.array2d[wp.mat33],
):
    """World poses of a static body's geoms from its per-world body_pos (mujoco-warp sets static geom
    poses once, in put_data, and kinematics never updates them)."""
    worldid, k = wp.tid()
    g = geom_ids_in[k]
    rb = mat_from_wxyz(body_quat[worldid % body_quat.shape[0], body_id])
    p = body_pos[worldid % body_pos.shape[0], body_id]
    geom_xpos_out[worldid, g] = p + rb * geom_pos[worldid % geom_pos.shape[0], g]
    geom_xmat_out[worldid, g] = rb * mat_from_wxyz(geom_quat[worldid % geom_quat.shape[0], g])


@wp.kernel
def apply_ctrl(
    # Data in:
    tick_in: wp.array[int],
    # In:
    ctrl_table_in: wp.array3d[float],
    # Data out:
    ctrl_out: wp.array2d[float],
):
    worldid, actid = wp.tid()
    tick = wp.min(tick_in[0], ctrl_table_in.shape[0] - 1)
    ctrl_out[worldid, actid] = ctrl_table_in[tick, worldid, actid]


@wp.kernel
def advance_tick(
    # Data out:
    tick_out: wp.array[int],
):
    tick_out[0] = tick_out[0] + 1


@wp.kernel
def flag_contacts(
    # Data in:
    nacon_in: wp.array[int],
    contact_dist_in: wp.array[float],
    contact_geom_in: wp.array[wp.vec2i],
    contact_worldid_in: wp.array[int],
    # In:
    pair_lut_in: wp.array2d[int],
    npair: int,
    dist_tol: float,
    # Out:
    flags_out: wp.array2d[int],
):
    conid = wp.tid()
    if conid >= nacon_in[0]:
        return
    if contact_dist_in[conid] > dist_tol:
        return
    g = contact_geom_in[conid]
    if g[0] < 0 or g[1] < 0:
        return
    bits = pair_lut_in[g[0], g[1]]
    if bits == 0:
        return
    worldid = contact_worldid_in[conid]
    for k in range(npair):
        if bits & (1 << k):
            flags_out[worldid, k] = 1  # benign race: every writer stores 1


@wp.kernel
def record_frame(
    # Data in:
    tick_in: wp.array[int],
    qpos_in: wp.array2d[float],
    qvel_in: wp.array2d[float],
    xpos_in: wp.array2d[wp.vec3],
    xquat_in: wp.array2d[wp.quat],
    site_xpos_in: wp.array2d[wp.vec3],
    site_xmat_in: wp.array2d[wp.mat33],
    cam_xpos_in: wp.array2d[wp.vec3],
    cam_xmat_in: wp.array2d[wp.mat33],
    overflow_in: wp.array[int],
    # In:
    record_every: int,
    tcp_site: int,
    object_body: int,
    object_dofadr: int,
    arm_qposadr_in: wp.array[int],
    finger_qposadr_in: wp.array[int],
    cam_ids_in: wp.array[int],
    overflow_mask: int,
    # Data out (flags are consumed and cleared):
    flags_out: wp.array2d[int],
    # Out:
    tcp_pos_out: wp.array2d[wp.vec3],
    tcp_mat_out: wp.array2d[wp.mat33],
    gripper_out: wp.array2d[float],
    arm_qpos_out: wp.array3d[float],
    object_pos_out: wp.array2d[wp.vec3],
    object_quat_out: wp.array2d[wp.quat],
    object_linvel_out: wp.array2d[wp.vec3],
    contacts_out: wp.array3d[wp.int8],
    extrinsics_out: wp.array2d[wp.mat44],
    bad_out: wp.array[int],
):
    worldid = wp.tid()
    frame = tick_in[0] / record_every
    if frame >= tcp_pos_out.shape[1]:
        return

    tcp_pos_out[worldid, frame] = site_xpos_in[worldid, tcp_site]
    tcp_mat_out[worldid, frame] = site_xmat_in[worldid, tcp_site]
    opening = wp.float32(0.0)
    for i in range(finger_qposadr_in.shape[0]):
        opening += qpos_in[worldid, finger_qposadr_in[i]]
    gripper_out[worldid, frame] = opening
    for i in range(arm_qposadr_in.shape[0]):
        arm_qpos_out[worldid, frame, i] = qpos_in[worldid, arm_qposadr_in[i]]
    object_pos_out[worldid, frame] = xpos_in[worldid, object_body]
    object_quat_out[worldid, frame] = xquat_in[worldid, object_body]
    object_linvel_out[worldid, frame] = wp.vec3(
        qvel_in[worldid, object_dofadr], qvel_in[worldid, object_dofadr + 1], qvel_in[worldid, object_dofadr + 2]
    )
    for k in range(flags_out.shape[1]):
        contacts_out[worldid, frame, k] = wp.int8(flags_out[worldid, k])
        flags_out[worldid, k] = 0

    # World-to-camera extrinsics in the OpenCV convention (bindgen.camera): R_cw = diag(1,-1,-1) R^T.
    for c in range(cam_ids_in.shape[0]):
        cid = cam_ids_in[c]
        r = wp.transpose(cam_xmat_in[worldid, cid])
        p = cam_xpos_in[worldid, cid]
        t = -(r @ p)
        extrinsics_out[worldid, frame * cam_ids_in.shape[0] + c] = wp.mat44(
            r[0, 0], r[0, 1], r[0, 2], t[0],
            -r[1, 0], -r[1, 1], -r[1, 2], -t[1],
            -r[2, 0], -r[2, 1], -r[2, 2], -t[2],
            0.0, 0.0, 0.0, 1.0,
        )  # fmt: skip

    bad = wp.int32(0)
    for i in range(qpos_in.shape[1]):
        if not wp.isfinite(qpos_in[worldid, i]):
            bad = 1
    for i in range(qvel_in.shape[1]):
        if not wp.isfinite(qvel_in[worldid, i]):
            bad = 1
    if overflow_in[worldid] & overflow_mask:
        bad = bad | 2
    bad_out[worldid] = bad_out[worldid] | bad


@wp.kernel
def pack_images(
    # Data in:
    tick_in: wp.array[int],
    # In:
    rgb_data_in: wp.array2d[wp.uint32],
    rgb_adr_in: wp.array[int],
    record_every: int,
    nworld: int,
    store_all: int,
    # Out:
    images_out: wp.array4d[wp.uint8],
):
    cam, worldid, pix = wp.tid()
    slot = wp.int32(0)
    if store_all:
        slot = tick_in[0] / record_every
        if slot >= images_out.shape[1]:
            return
    val = rgb_data_in[worldid, rgb_adr_in[cam] + pix]
    row = cam * nworld + worldid
    images_out[row, slot, pix, 0] = wp.uint8((val >> wp.uint32(16)) & wp.uint32(0xFF))
    images_out[row, slot, pix, 1] = wp.uint8((val >> wp.uint32(8)) & wp.uint32(0xFF))
    images_out[row, slot, pix, 2] = wp.uint8(val & wp.uint32(0xFF))


@wp.kernel
def image_histograms(
    # In:
    images_in: wp.array4d[wp.uint8],
    nworld: int,
    width: int,
    height: int,
    # Out:
    hist_out: wp.array4d[int],
):
    """hist_out[cam, b, ch, v] += pixels of value v in channel ch over every frame of episode b; one thread per
    image row, counting runs of equal values so a row of background costs one atomic add, not 128."""
    cam, b, row = wp.tid()  # row over T * height
    t = row / height
    base = (row - t * height) * width
    k = cam * nworld + b
    for ch in range(3):
        run = int(images_in[k, t, base, ch])
        count = wp.int32(0)
        for x in range(width):
            v = int(images_in[k, t, base + x, ch])
            if v != run:
                wp.atomic_add(hist_out, cam, b, ch, run, count)
                run = v
                count = 0
            count += 1
        wp.atomic_add(hist_out, cam, b, ch, run, count)
