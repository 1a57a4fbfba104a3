"""Kinematic physics of the tabletop, vectorised over N envs (numpy, no per-env Python loops).

The gripper moves by the commanded CALVIN relative action; blocks are pushed by the fingers, grasped when
the closing fingers meet a block, carried while the gripper stays closed on it, and fall onto the highest
surface below them when released (table, compartment floor, drawer floor, lid, another block, ground).
Fixtures move only when a *closed* gripper holds their handle (drawer, lid knob, switch knob) or presses
down on them for several steps (button), so that random actions practically never operate them.
Every rule is a function of (robot_obs, scene_obs) only, so a state restored from disk behaves identically.
"""

from __future__ import annotations

import numpy as np

from vampo.envs.tabletop import scene as S
from vampo.envs.tabletop.scene import LayoutBatch, blocks_view, wrap_angle

BLOCK_W = 2 * S.BLOCK_HALF


def _local(dx: np.ndarray, dy: np.ndarray, yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World offsets (N, M) into the gripper frame: u along the closing axis, v across it."""
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    return dx * c + dy * s, -dx * s + dy * c


def between_fingers(tcp: np.ndarray, yaw: np.ndarray, blocks: np.ndarray) -> np.ndarray:
    """Blocks whose centre lies between the fingers at grasp height: (N, 3) bool."""
    u, v = _local(blocks[..., 0] - tcp[:, None, 0], blocks[..., 1] - tcp[:, None, 1], yaw)
    dz = np.abs(blocks[..., 2] - tcp[:, None, 2])
    return (np.abs(u) < S.GRASP_U) & (np.abs(v) < S.GRASP_V) & (dz < S.GRASP_Z)


def held_blocks(robot: np.ndarray, scene: np.ndarray) -> np.ndarray:
    """Blocks held by the gripper (closed on them, so stopped at the block width): (N, 3) bool."""
    closed_on_block = (robot[:, S.GRIP_ACTION] < 0) & (np.abs(robot[:, S.WIDTH] - BLOCK_W) < 1e-3)
    bet = between_fingers(robot[:, S.TCP], robot[:, S.YAW], blocks_view(scene))
    return bet & closed_on_block[:, None]


def block_support(scene: np.ndarray, layout: LayoutBatch, blocks: np.ndarray | None = None):
    """Height and kind of the highest surface below each block's bottom: ((N, 3) float, (N, 3) int)."""
    b = blocks_view(scene) if blocks is None else blocks
    n = b.shape[0]
    x, y, bottom = b[..., 0], b[..., 1], b[..., 2] - S.BLOCK_HALF
    eps = 0.005
    left, right = layout.compartments()
    in_cab_y = (y > S.CAB_Y[0]) & (y < S.CAB_Y[1])
    in_left = in_cab_y & (x > left[:, :1]) & (x < left[:, 1:])
    in_right = in_cab_y & (x > right[:, :1]) & (x < right[:, 1:])
    table_code = np.where(in_left, S.SUPPORT_SLIDER_L, np.where(in_right, S.SUPPORT_SLIDER_R, S.SUPPORT_TABLE))
    on_table = (y >= S.Y_FRONT) & (np.abs(x) <= S.TABLE_X) & (y <= S.TABLE_Y_BACK) & (bottom >= -eps)
    ty0, ty1 = layout.tray_y(scene[:, S.DRAWER])
    in_tray = (
        (np.abs(x - layout.drawer_x[:, None]) < S.DRAWER_HALF_W - 0.008)
        & (y > ty0[:, None])
        & (y < ty1[:, None])
        & (bottom >= S.DRAWER_FLOOR - eps)
    )
    lid_x = layout.lid_x(scene[:, S.SLIDER])
    on_lid = in_cab_y & (np.abs(x - lid_x[:, None]) < S.COMP_W / 2) & (bottom >= S.LID_Z - eps)
    # candidates (N, 3, 5 + 3): ground, table family, drawer, lid, blocks
    ninf = -np.inf
    cand = np.empty((n, S.NUM_BLOCKS, 4 + S.NUM_BLOCKS))
    cand[..., 0] = S.GROUND_Z
    cand[..., 1] = np.where(on_table, 0.0, ninf)
    cand[..., 2] = np.where(in_tray, S.DRAWER_FLOOR, ninf)
    cand[..., 3] = np.where(on_lid, S.LID_Z, ninf)
    top = b[..., 2] + S.BLOCK_HALF  # (N, 3)
    dxy = np.hypot(x[:, :, None] - x[:, None, :], y[:, :, None] - y[:, None, :])  # (N, 3 self, 3 other)
    ok = (dxy < 0.04) & (bottom[:, :, None] >= top[:, None, :] - eps) & ~np.eye(S.NUM_BLOCKS, dtype=bool)
    cand[..., 4:] = np.where(ok, top[:, None, :], ninf)
    k = cand.argmax(-1)
    height = np.take_along_axis(cand, k[..., None], -1)[..., 0]
    code = np.where(
        k == 1,
        table_code,
        np.where(
            k == 0,
            S.SUPPORT_GROUND,
            np.where(k == 2, S.SUPPORT_DRAWER, np.where(k == 3, S.SUPPORT_LID, S.SUPPORT_BLOCK0 + k - 4)),
        ),
    )
    return height, code


def resting_blocks(robot: np.ndarray, scene: np.ndarray, layout: LayoutBatch):
    """Blocks at rest on a surface and not held: ((N, 3) bool, support code (N, 3) int)."""
    height, code = block_support(scene, layout)
    z = blocks_view(scene)[..., 2]
    rest = ~held_blocks(robot, scene) & (np.abs(z - (height + S.BLOCK_HALF)) < 0.004)
    return rest, code


def _in_zone(tcp: np.ndarray, cx: np.ndarray, cy: np.ndarray, zone: tuple[float, float, float, float]) -> np.ndarray:
    hx, hy, z0, z1 = zone
    return (np.abs(tcp[:, 0] - cx) < hx) & (np.abs(tcp[:, 1] - cy) < hy) & (tcp[:, 2] >= z0) & (tcp[:, 2] <= z1)


def step(
    robot: np.ndarray, scene: np.ndarray, action: np.ndarray, layout: LayoutBatch
) -> tuple[np.ndarray, np.ndarray]:
    """One control step for N envs: robot (N, 15), scene (N, 24), action (N, 7) CALVIN relative action."""
    n = robot.shape[0]
    a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
    cmd = np.where(a[:, 6] > 0, 1.0, -1.0)  # +1 open, -1 close (CALVIN)
    tcp, yaw, width = robot[:, S.TCP], robot[:, S.YAW], robot[:, S.WIDTH]
    prev_cmd = robot[:, S.GRIP_ACTION]
    blocks = blocks_view(scene).copy()  # (N, 3, 6)
    held = held_blocks(robot, scene)
    carry = held & (cmd < 0)[:, None]
    support0, code0 = block_support(scene, layout)

    # which handle a closed gripper holds (decided from the pose before moving)
    grip_hold = (width < S.CLOSED_W) & (prev_cmd < 0) & (cmd < 0)
    hxy = layout.handle_xy(scene[:, S.DRAWER])
    on_handle = grip_hold & _in_zone(tcp, hxy[:, 0], hxy[:, 1], S.HANDLE_ZONE)
    on_knob = grip_hold & _in_zone(tcp, layout.lid_x(scene[:, S.SLIDER]), np.full(n, S.KNOB_Y), S.KNOB_ZONE)
    on_switch = grip_hold & _in_zone(tcp, layout.switch_knob_x(scene[:, S.SWITCH]), layout.switch_y, S.SWITCH_ZONE)

    # gripper motion: Δpos = a/50 m, Δyaw = a/20 rad (roll and pitch stay fixed: the gripper points down)
    new = np.clip(tcp + a[:, :3] / 50.0, S.WS_LO, S.WS_HI)
    new_yaw = wrap_angle(yaw + a[:, 5] / 20.0)
    below_top = tcp[:, 2] < -0.005  # in front of the table, below its top: the table edge is a wall
    new[:, 1] = np.where(below_top, np.minimum(new[:, 1], S.Y_FRONT - 0.01), new[:, 1])
    lid_x = layout.lid_x(scene[:, S.SLIDER])
    over_lid = (
        (np.abs(new[:, 0] - lid_x) < S.COMP_W / 2)
        & (new[:, 1] > S.CAB_Y[0])
        & (new[:, 1] < S.CAB_Y[1])
        & (tcp[:, 2] >= S.LID_Z - 0.005)
    )
    z_min = np.where(new[:, 1] < S.Y_FRONT - 0.01, S.WS_LO[2], np.where(over_lid, S.LID_Z, 0.0))
    new[:, 2] = np.maximum(new[:, 2], z_min)

    # button: a closed gripper pushing down moves it BUTTON_SPEED per step; it springs back otherwise
    button = scene[:, S.BUTTON]
    in_disc = np.hypot(new[:, 0] - layout.button_xy[:, 0], new[:, 1] - layout.button_xy[:, 1]) < S.BUTTON_R
    pressing = in_disc & (width < S.CLOSED_W) & (new[:, 2] < S.BUTTON_TOP - button)
    button_new = np.where(
        pressing, np.minimum(button + S.BUTTON_SPEED, S.BUTTON_TRAVEL), np.maximum(button - S.BUTTON_SPEED, 0.0)
    )
    new[:, 2] = np.where(pressing, np.maximum(new[:, 2], S.BUTTON_TOP - button_new), new[:, 2])

    # carried block follows the gripper (translation + rotation about the tcp)
    d_yaw = wrap_angle(new_yaw - yaw)
    c, s = np.cos(d_yaw)[:, None], np.sin(d_yaw)[:, None]
    ox, oy = blocks[..., 0] - tcp[:, None, 0], blocks[..., 1] - tcp[:, None, 1]
    carried = blocks.copy()
    carried[..., 0] = new[:, None, 0] + c * ox - s * oy
    carried[..., 1] = new[:, None, 1] + s * ox + c * oy
    carried[..., 2] += (new[:, 2] - tcp[:, 2])[:, None]
    carried[..., 5] = wrap_angle(carried[..., 5] + d_yaw[:, None])
    blocks = np.where(carry[..., None], carried, blocks)
    # a carried block cannot go through the surface below it: lift block and gripper together
    probe = blocks.copy()
    probe[..., 2] = np.where(carry, np.maximum(blocks[..., 2], blocks_view(scene)[..., 2]), blocks[..., 2])
    h_carry, _ = block_support(scene, layout, probe)
    lift = np.where(carry, np.maximum(h_carry + S.BLOCK_HALF - blocks[..., 2], 0.0), 0.0).max(-1)  # (N,)
    new[:, 2] += lift
    blocks[..., 2] += np.where(carry, lift[:, None], 0.0)

    # gripper opening; closing fingers stop at a block between them (a grasp)
    target = np.where(cmd > 0, S.GRIP_MAX, 0.0)
    width_new = width + np.clip(target - width, -S.GRIP_SPEED, S.GRIP_SPEED)
    bet = between_fingers(new, new_yaw, blocks) & ~carry
    grasp_now = bet & ((cmd < 0) & (width > BLOCK_W + 1e-6) & (width_new <= BLOCK_W))[:, None]
    grasp_now &= np.cumsum(grasp_now, -1) == 1  # at most one block
    width_new = np.where(grasp_now.any(-1) | carry.any(-1), BLOCK_W, width_new)

    # fixtures driven by a held handle
    drawer = scene[:, S.DRAWER]
    drawer_new = np.where(on_handle, np.clip(drawer - (new[:, 1] - tcp[:, 1]), 0.0, S.DRAWER_MAX), drawer)
    in_drawer = (code0 == S.SUPPORT_DRAWER) & ~carry
    blocks[..., 1] -= np.where(in_drawer, (drawer_new - drawer)[:, None], 0.0)
    slider_new = np.where(
        on_knob, np.clip(scene[:, S.SLIDER] + new[:, 0] - tcp[:, 0], 0.0, S.SLIDER_MAX), scene[:, S.SLIDER]
    )
    switch_new = np.where(
        on_switch, np.clip(scene[:, S.SWITCH] + new[:, 0] - tcp[:, 0], 0.0, S.SWITCH_MAX), scene[:, S.SWITCH]
    )

    # fingers push free blocks they overlap (in the plane, when their heights overlap)
    free = ~carry & ~grasp_now
    cu, su = np.cos(new_yaw), np.sin(new_yaw)
    # only fingertips below a block's mid-height push it sideways (higher up they slide over its top edge)
    z_ov = (new[:, None, 2] < blocks[..., 2]) & (new[:, None, 2] + S.FINGER_Z[1] > blocks[..., 2] - S.BLOCK_HALF)
    for side in (-1.0, 1.0):
        off = side * (width_new / 2 + S.FINGER_R)
        fx, fy = new[:, 0] + off * cu, new[:, 1] + off * su
        dx, dy = blocks[..., 0] - fx[:, None], blocks[..., 1] - fy[:, None]
        dist = np.maximum(np.hypot(dx, dy), 1e-9)
        pen = np.where(free & z_ov, S.FINGER_R + S.BLOCK_R - dist, 0.0)
        pen = np.maximum(pen, 0.0)
        blocks[..., 0] += dx / dist * pen
        blocks[..., 1] += dy / dist * pen
    # blocks do not interpenetrate (at overlapping heights)
    for _ in range(2):
        for i, j in ((0, 1), (0, 2), (1, 2)):
            dx = blocks[:, j, 0] - blocks[:, i, 0]
            dy = blocks[:, j, 1] - blocks[:, i, 1]
            dist = np.maximum(np.hypot(dx, dy), 1e-9)
            pen = np.where(np.abs(blocks[:, j, 2] - blocks[:, i, 2]) < BLOCK_W - 0.005, 2 * S.BLOCK_R - dist, 0.0)
            pen = np.maximum(pen, 0.0)
            wi = np.where(carry[:, i], 0.0, np.where(carry[:, j], 1.0, 0.5))
            wj = 1.0 - wi
            wi = np.where(carry[:, i] & carry[:, j], 0.0, wi)
            blocks[:, i, 0] -= dx / dist * pen * wi
            blocks[:, i, 1] -= dy / dist * pen * wi
            blocks[:, j, 0] += dx / dist * pen * wj
            blocks[:, j, 1] += dy / dist * pen * wj

    out_scene = scene.copy()
    out_scene[:, S.DRAWER] = drawer_new
    out_scene[:, S.SLIDER] = slider_new
    out_scene[:, S.SWITCH] = switch_new
    # free blocks fall onto (or sit on) the highest surface below them, and stay inside their region
    height, code = block_support(out_scene, layout, blocks)
    rest = height + S.BLOCK_HALF
    z = blocks[..., 2]
    blocks[..., 2] = np.where(carry, z, np.where(z > rest, np.maximum(z - S.FALL_STEP, rest), rest))
    contact = ~carry & (blocks[..., 2] <= rest + 1e-6)
    _clamp_regions(blocks, code, contact, out_scene, layout)
    out_scene[:, S.BLOCK0 :] = blocks.reshape(n, -1)
    out_scene[:, S.BUTTON] = button_new
    toggled = (button < S.BUTTON_TRAVEL - 1e-9) & (button_new >= S.BUTTON_TRAVEL - 1e-9)
    out_scene[:, S.LED] = np.where(toggled, 1.0 - scene[:, S.LED], scene[:, S.LED])
    out_scene[:, S.LIGHTBULB] = (switch_new > S.SWITCH_MAX / 2).astype(np.float64)

    out_robot = robot.copy()
    out_robot[:, S.TCP] = new
    out_robot[:, 3] = np.pi
    out_robot[:, 4] = 0.0
    out_robot[:, S.YAW] = new_yaw
    out_robot[:, S.WIDTH] = width_new
    out_robot[:, S.JOINTS] = S.synthetic_joints(new, new_yaw)
    out_robot[:, S.GRIP_ACTION] = cmd
    return out_robot, out_scene


def _clamp_regions(blocks: np.ndarray, code: np.ndarray, contact: np.ndarray, scene: np.ndarray, layout: LayoutBatch):
    """Keep resting blocks inside the region they rest in (table edges, cabinet front, compartment, tray)."""
    r = S.BLOCK_R
    x, y = blocks[..., 0], blocks[..., 1]
    on_table = contact & (code == S.SUPPORT_TABLE)
    cx = layout.cabinet_x[:, None]
    x_t = np.clip(x, -S.TABLE_X + r, S.TABLE_X - r)
    y_t = np.clip(y, S.Y_FRONT + r, S.TABLE_Y_BACK - r)
    at_cab = (np.abs(x_t - cx) < S.CAB_HALF_W + r) & (y_t > S.CAB_Y[0] - r) & (blocks[..., 2] < S.CAB_WALL_Z)
    y_t = np.where(at_cab, S.CAB_Y[0] - r, y_t)
    left, right = layout.compartments()
    for kind, rng_x in ((S.SUPPORT_SLIDER_L, left), (S.SUPPORT_SLIDER_R, right)):
        m = contact & (code == kind)
        x_t = np.where(m, np.clip(x, rng_x[:, :1] + r, rng_x[:, 1:] - r), x_t)
        y_t = np.where(m, np.clip(y, S.CAB_Y[0] + 0.005 + r, S.CAB_Y[1] - 0.005 - r), y_t)
    ty0, ty1 = layout.tray_y(scene[:, S.DRAWER])
    m = contact & (code == S.SUPPORT_DRAWER)
    dx = layout.drawer_x[:, None]
    inner = S.DRAWER_HALF_W - 0.008 - r
    x_t = np.where(m, np.clip(x, dx - inner, dx + inner), x_t)
    y_t = np.where(m, np.clip(y, ty0[:, None] + r, ty1[:, None] - r), y_t)
    keep = on_table | m | (contact & ((code == S.SUPPORT_SLIDER_L) | (code == S.SUPPORT_SLIDER_R)))
    blocks[..., 0] = np.where(keep, x_t, x)
    blocks[..., 1] = np.where(keep, y_t, y)
