"""Batched rendering of the tabletop: a static top-down perspective camera and a gripper camera.

All N envs are drawn at once. The scene's background is precomputed per (variant, size); the fixture
layer (drawer, lid, button, LED, switch, bulb) is cached per env and redrawn only for envs whose fixture
state changed; blocks, shadows and the gripper are anti-aliased boxes/discs composited into a small K×K
patch around each (one gather → blend → scatter on the flat canvas per call), so the cost is O(N · K²)
per part and there are no per-pixel Python loops.
The gripper camera looks straight down from the hand: a rotated crop of the static canvas taken before the
gripper is drawn (its field of view widens with height), with the two fingers overlaid.
"""

from __future__ import annotations

import numpy as np

from vampo.envs.tabletop import scene as S
from vampo.envs.tabletop.scene import SCENES, LayoutBatch, blocks_view

BLOCK_RGB = np.array([[0.86, 0.10, 0.10], [0.12, 0.32, 0.92], [1.00, 0.45, 0.78]]) * 255
FLOOR_RGB = np.array([0.20, 0.21, 0.24]) * 255
CABINET_RGB = np.array([0.33, 0.21, 0.12]) * 255
COMPARTMENT_RGB = np.array([0.55, 0.42, 0.30]) * 255
TRAY_RGB = np.array([0.45, 0.28, 0.14]) * 255
TRAY_FLOOR_RGB = np.array([0.66, 0.50, 0.33]) * 255
DARK_RGB = np.array([0.12, 0.12, 0.14]) * 255
FINGER_RGB = np.array([0.16, 0.16, 0.18]) * 255
BRIDGE_RGB = np.array([0.50, 0.50, 0.55]) * 255
BUTTON_RGB = np.array([0.92, 0.92, 0.95]) * 255
BUTTON_PRESSED_RGB = np.array([0.55, 0.55, 0.62]) * 255
LED_ON, LED_OFF = np.array([0.25, 1.0, 0.30]) * 255, np.array([0.08, 0.28, 0.10]) * 255
BULB_ON, BULB_OFF = np.array([1.0, 0.93, 0.35]) * 255, np.array([0.50, 0.50, 0.47]) * 255
MAX_IMAGE_SIZE = 256
GRIPPER_CAM_DZ = 0.12  # gripper camera sits this far above the tcp


class Renderer:
    """Renders (N envs) → rgb_static (N, H, H, 3), rgb_gripper (N, h, h, 3) uint8 and optional depth."""

    def __init__(
        self, image_size: int = 64, gripper_size: int = 32, depth: bool = False, gripper_filter: str = "bilinear"
    ):
        for name, v in (("image_size", image_size), ("gripper_size", gripper_size)):
            if not 16 <= int(v) <= MAX_IMAGE_SIZE:
                raise ValueError(f"{name} must be in [16, {MAX_IMAGE_SIZE}], got {v}")
        self.H = self.W = int(image_size)
        self.gh = self.gw = int(gripper_size)
        self.depth = depth
        if gripper_filter not in ("nearest", "bilinear"):
            raise ValueError(f"gripper_filter must be 'nearest' or 'bilinear', got {gripper_filter!r}")
        self.gripper_filter = gripper_filter
        self.s = (self.W / 2) / S.VIEW  # pixels per metre at table height
        self.row_front = self.H / 2 - S.Y_FRONT * self.s  # table front edge (pixel row) at z = 0
        self._bg = None  # (scenes, H, W, 3) uint8
        self._bg_h = None  # (scenes, H, W) float32 surface height
        self._cache = None  # fixture layer per env: rgb (N, H, W, 3), height (N, H, W), key (N, 7)
        self.lids = np.array([SCENES[s].lid_rgb for s in sorted(SCENES)]) * 255

    # --- drawing ------------------------------------------------------------------------------------
    def _patch(self, extent_m: float, z: np.ndarray | float = 0.0) -> int:
        """Patch size (pixels) that holds an object of half-diagonal `extent_m` at heights up to max(z)."""
        k = S.CAM_Z / (S.CAM_Z - min(float(np.max(z)), 0.5)) if np.size(z) else 1.0
        return min(2 * int(np.ceil(extent_m * self.s * k)) + 3, self.H)

    def _draw(self, cv, hc, env, x, y, z, yaw, parts, K, hide=None):
        """Composite `parts` around (x, y, z) of each listed env into the canvas, in one gather/scatter.

        env, x, y, z, yaw: (M,) (yaw None = axis-aligned); parts: list of (kind, ou, ov, hu, hv, rgb, alpha, z_top)
        with offsets/half sizes in metres in the rotated frame (kind "box" or "disc", hu = radius);
        rgb (3,) or (M, 3); alpha None or (M,). hide(rows (M, K), cols (M, K)) -> (M, K, K) bool mask.
        """
        m = len(env)
        if m == 0:
            return
        z = np.broadcast_to(np.asarray(z, np.float32), (m,))
        k = S.CAM_Z / (S.CAM_Z - z)
        sk = (self.s * k).astype(np.float32)
        col = self.W / 2 + np.broadcast_to(np.asarray(x, np.float32), (m,)) * sk
        row = self.H / 2 - np.broadcast_to(np.asarray(y, np.float32), (m,)) * sk
        c0 = np.clip(np.floor(col).astype(np.int64) - K // 2, 0, self.W - K)
        r0 = np.clip(np.floor(row).astype(np.int64) - K // 2, 0, self.H - K)
        ar = np.arange(K)
        rows, cols = r0[:, None] + ar, c0[:, None] + ar  # (m, K)
        dc = ((cols + 0.5) - col[:, None]).astype(np.float32)[:, None, :]  # (m, 1, K)
        dr = ((rows + 0.5) - row[:, None]).astype(np.float32)[:, :, None]  # (m, K, 1)
        if yaw is None:
            u, v = dc, -dr  # image rows point to -y
        else:
            c = np.cos(yaw).astype(np.float32)[:, None, None]
            s_ = np.sin(yaw).astype(np.float32)[:, None, None]
            u, v = dc * c - dr * s_, -dc * s_ - dr * c
        skm = sk[:, None, None]
        mask = None if hide is None else ~hide(rows, cols)
        idx = (np.asarray(env) * (self.H * self.W))[:, None, None] + rows[:, :, None] * self.W + cols[:, None, :]
        flat = cv.view(np.uint32).reshape(-1)  # RGBA pixels as one 32-bit word: single-element gathers
        patch = flat[idx].view(np.uint8).reshape(m, K, K, 4)[..., :3].astype(np.float32)  # (m, K, K, 3)
        hflat = hc.reshape(-1) if hc is not None else None
        hpatch = hflat[idx] if hc is not None else None
        for kind, ou, ov, hu, hv, rgb, alpha, z_top in parts:
            uu = np.abs(u) if kind == "pair" else u  # "pair": two boxes mirrored at u = ±ou
            pu = uu - (np.broadcast_to(np.asarray(ou, np.float32), (m,))[:, None, None] * skm)
            pv = v - (np.broadcast_to(np.asarray(ov, np.float32), (m,))[:, None, None] * skm)
            hu_px = np.broadcast_to(np.asarray(hu, np.float32), (m,))[:, None, None] * skm
            if kind == "disc":
                d = np.sqrt(pu * pu + pv * pv) - hu_px
            else:
                hv_px = np.broadcast_to(np.asarray(hv, np.float32), (m,))[:, None, None] * skm
                d = np.maximum(np.abs(pu) - hu_px, np.abs(pv) - hv_px)
            a = np.clip(0.5 - d, 0.0, 1.0)  # (m, K, K) coverage, anti-aliased over one pixel
            if alpha is not None:
                a = a * np.asarray(alpha, np.float32)[:, None, None]
            if mask is not None:
                a = a * mask
            rgb = np.broadcast_to(np.asarray(rgb, np.float32), (m, 3))[:, None, None, :]
            patch += a[..., None] * (rgb - patch)
            if hpatch is not None and z_top is not None:
                hpatch = np.where(a > 0.5, np.broadcast_to(np.asarray(z_top, np.float32), (m,))[:, None, None], hpatch)
        out = np.full((m, K, K, 4), 255, np.uint8)
        out[..., :3] = patch + 0.5
        flat[idx] = out.view(np.uint32)[..., 0]
        if hpatch is not None:
            hflat[idx] = hpatch

    @staticmethod
    def _box(ou, ov, hu, hv, rgb, alpha=None, z_top=None):
        return ("box", ou, ov, hu, hv, rgb, alpha, z_top)

    @staticmethod
    def _disc(r, rgb, alpha=None, z_top=None, ou=0.0, ov=0.0):
        return ("disc", ou, ov, r, r, rgb, alpha, z_top)

    # --- static background ---------------------------------------------------------------------
    def _background(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        lay = S.get_layout(name)
        W, H = self.W, self.H
        X = (np.arange(W) + 0.5 - W / 2) / self.s
        Y = -(np.arange(H) + 0.5 - H / 2) / self.s
        XX, YY = np.meshgrid(X, Y)
        c1, c2 = np.array(lay.table_rgb) * 255, np.array(lay.table_rgb2) * 255
        if lay.texture == "wood":
            t = 0.5 + 0.5 * np.sin(XX * 55 + 2.5 * np.sin(YY * 9) + 1.5 * np.sin(XX * 7))
        elif lay.texture == "checker":
            t = ((np.floor(XX / 0.0875) + np.floor(YY / 0.0875)) % 2).astype(float)
        elif lay.texture == "stripes":
            t = (np.sin((XX + YY) * 45) > 0.3).astype(float)
        else:
            t = np.random.default_rng(7).uniform(0, 1, XX.shape) * 0.6
        table = c1 + t[..., None] * (c2 - c1)
        on_table = np.clip((YY - S.Y_FRONT) * self.s + 0.5, 0, 1)[..., None]
        img = (on_table * table + (1 - on_table) * FLOOR_RGB)[None].astype(np.float32)
        cv = np.full((1, H, W, 4), 255, np.uint8)
        cv[..., :3] = img + 0.5
        hc = np.where(YY >= S.Y_FRONT, 0.0, S.GROUND_Z).astype(np.float32)[None]
        one = LayoutBatch([name])
        e = np.zeros(1, int)
        edge = table.mean((0, 1)) * 0.7
        self._draw(
            cv, hc, e, 0.0, S.Y_FRONT + 0.004, 0.0, None, [self._box(0, 0, S.TABLE_X, 0.004, edge, None, 0.0)], W
        )
        kb = self._patch(0.2, 0.1)
        self._draw(
            cv,
            hc,
            e,
            lay.drawer_x,
            S.Y_FRONT + 0.006,
            0.0,
            None,
            [self._box(0, 0, S.DRAWER_HALF_W, 0.006, TRAY_RGB, None, 0.0)],
            kb,
        )
        # cabinet: wall tops, then the two compartment floors (perspective shows the inner walls)
        cy, hy = sum(S.CAB_Y) / 2, (S.CAB_Y[1] - S.CAB_Y[0]) / 2
        self._draw(
            cv,
            hc,
            e,
            lay.cabinet_x,
            cy,
            S.CAB_WALL_Z,
            None,
            [self._box(0, 0, S.CAB_HALF_W, hy, CABINET_RGB, None, S.CAB_WALL_Z)],
            kb,
        )
        left, right = one.compartments()
        for rng_x in (left, right):
            self._draw(
                cv,
                hc,
                e,
                rng_x.mean(),
                cy,
                0.0,
                None,
                [self._box(0, 0, S.COMP_W / 2, hy - 0.005, COMPARTMENT_RGB, None, 0.0)],
                kb,
            )
        # button base, LED housing, switch track, bulb socket
        k1 = self._patch(0.08)
        self._draw(
            cv, hc, e, *lay.button_xy, 0.01, None, [self._disc(S.BUTTON_R + 0.008, DARK_RGB * 1.6, None, 0.01)], k1
        )
        self._draw(cv, hc, e, *lay.led_xy, 0.005, None, [self._disc(0.017, DARK_RGB, None, 0.005)], k1)
        sx = lay.switch_x0 + S.SWITCH_MAX / 2
        self._draw(
            cv,
            hc,
            e,
            sx,
            lay.switch_y,
            0.005,
            None,
            [self._box(0, 0, S.SWITCH_MAX / 2 + 0.02, 0.012, DARK_RGB * 1.8, None, 0.005)],
            self._patch(0.1),
        )
        self._draw(cv, hc, e, *lay.bulb_xy, 0.005, None, [self._disc(0.026, DARK_RGB * 2.2, None, 0.005)], k1)
        return cv[0], hc[0]

    def _backgrounds(self):
        if self._bg is None:
            bgs = [self._background(name) for name in sorted(SCENES)]
            self._bg = np.stack([b[0] for b in bgs])
            self._bg_h = np.stack([b[1] for b in bgs])
        return self._bg, self._bg_h

    def _fixtures(self, scene: np.ndarray, layout: LayoutBatch):
        """The per-env fixture layer (background + drawer, lid, button, LED, switch, bulb), cached."""
        n = scene.shape[0]
        key = np.concatenate([layout.scene_index[:, None].astype(np.float64), scene[:, :6]], 1)
        if self._cache is None or self._cache[2].shape[0] != n:
            bg, bg_h = self._backgrounds()
            self._cache = [
                bg[layout.scene_index],
                bg_h[layout.scene_index] if self.depth else None,
                np.full_like(key, np.nan),
            ]
        rgb, height, old = self._cache
        env = np.flatnonzero((key != old).any(1))
        if len(env):
            bg, bg_h = self._backgrounds()
            rgb[env] = bg[layout.scene_index[env]]
            if height is not None:
                height[env] = bg_h[layout.scene_index[env]]
            self._draw_fixtures(rgb, height, env, scene[env], layout.subset(env))
            old[env] = key[env]
        return rgb, height

    def _draw_fixtures(self, cv, hc, env, scene, lay):
        drawer, slider = scene[:, S.DRAWER], scene[:, S.SLIDER]
        m = len(env)
        # drawer tray (only the part in front of the table edge shows) and its handle
        hd = S.DRAWER_DEPTH / 2
        ty = S.Y_FRONT - drawer + hd
        open_ = np.flatnonzero(drawer > 0.004)
        front = lambda rows, cols: (rows <= self.row_front)[:, :, None]  # noqa: E731
        self._draw(cv, hc, env[open_], lay.drawer_x[open_], ty[open_], S.DRAWER_FLOOR, None, [
            self._box(0, 0, S.DRAWER_HALF_W / 0.945, hd / 0.945, TRAY_RGB, None, -0.005),
            self._box(0, 0, S.DRAWER_HALF_W - 0.008, hd - 0.008, TRAY_FLOOR_RGB, None, S.DRAWER_FLOOR),
        ], self._patch(0.12), hide=front)  # fmt: skip
        hxy = lay.handle_xy(drawer)
        self._draw(
            cv,
            hc,
            env,
            hxy[:, 0],
            hxy[:, 1],
            S.HANDLE_Z,
            None,
            [self._box(0, 0, 0.045, 0.006, DARK_RGB, None, S.HANDLE_Z)],
            self._patch(0.05),
        )
        # button cap (darker while pressed) with the LED; switch knob; bulb with a glow when lit
        press = (scene[:, S.BUTTON] / S.BUTTON_TRAVEL)[:, None]
        cap = BUTTON_RGB + press * (BUTTON_PRESSED_RGB - BUTTON_RGB)
        k1 = self._patch(0.045, 0.05)
        self._draw(
            cv,
            hc,
            env,
            lay.button_xy[:, 0],
            lay.button_xy[:, 1],
            S.BUTTON_TOP - scene[:, S.BUTTON],
            None,
            [self._disc(S.BUTTON_R, cap, None, S.BUTTON_TOP)],
            k1,
        )
        led = scene[:, S.LED][:, None] > 0.5
        self._draw(
            cv,
            hc,
            env,
            lay.led_xy[:, 0],
            lay.led_xy[:, 1],
            0.01,
            None,
            [self._disc(0.012, np.where(led, LED_ON, LED_OFF), None, 0.01)],
            k1,
        )
        self._draw(
            cv,
            hc,
            env,
            lay.switch_knob_x(scene[:, S.SWITCH]),
            lay.switch_y,
            0.03,
            None,
            [self._box(0, 0, 0.013, 0.018, BUTTON_RGB, None, 0.03)],
            k1,
        )
        bulb = scene[:, S.LIGHTBULB] > 0.5
        self._draw(cv, hc, env, lay.bulb_xy[:, 0], lay.bulb_xy[:, 1], 0.04, None, [
            self._disc(0.040, BULB_ON, 0.45 * bulb),
            self._disc(0.02, np.where(bulb[:, None], BULB_ON, BULB_OFF), None, 0.04),
        ], self._patch(0.05, 0.04))  # fmt: skip
        # the sliding lid with its knob
        lid_x = lay.lid_x(slider)
        cy, hy = sum(S.CAB_Y) / 2, (S.CAB_Y[1] - S.CAB_Y[0]) / 2
        self._draw(cv, hc, env, lid_x, np.full(m, cy), S.LID_Z, None, [
            self._box(0, 0, S.COMP_W / 2 + 0.004, hy, self.lids[lay.scene_index], None, S.LID_Z),
            self._box(0, S.KNOB_Y - cy, S.KNOB_R * 1.4, S.KNOB_R * 0.6, DARK_RGB, None, S.LID_Z + 0.02),
        ], self._patch(0.12, S.LID_Z))  # fmt: skip

    # --- frame ------------------------------------------------------------------------------------
    def render(self, robot: np.ndarray, scene: np.ndarray, layout: LayoutBatch) -> dict[str, np.ndarray]:
        """Observation images for N envs: rgb_static, rgb_gripper (+ depth_static, depth_gripper)."""
        n = robot.shape[0]
        fix_rgb, fix_h = self._fixtures(scene, layout)
        cv = fix_rgb.copy()
        hc = fix_h.copy() if self.depth else None
        blocks = blocks_view(scene)
        tcp, yaw, width = robot[:, S.TCP], robot[:, S.YAW], robot[:, S.WIDTH]
        envs = np.arange(n)

        # shadows of the gripper and of lifted blocks (on the table plane)
        kb = self._patch(0.04)
        shown = np.flatnonzero(tcp[:, 2] > 0.0)
        self._draw(
            cv,
            None,
            shown,
            tcp[shown, 0],
            tcp[shown, 1],
            0.0,
            None,
            [self._disc(0.03, (0, 0, 0), np.full(len(shown), 0.28))],
            kb,
        )
        z = blocks[..., 2]
        e, b = np.nonzero((z > S.BLOCK_HALF + 0.012) & (z < 0.45))
        self._draw(
            cv,
            None,
            e,
            blocks[e, b, 0],
            blocks[e, b, 1],
            0.0,
            blocks[e, b, 5],
            [self._box(0, 0, S.BLOCK_HALF, S.BLOCK_HALF, (0, 0, 0), np.full(len(e), 0.3))],
            kb,
        )

        # blocks sorted by height; a block below the lid height is hidden where the lid covers it, a block in
        # the drawer where the table top covers it
        order = np.argsort(z, axis=1)
        lid_x = layout.lid_x(scene[:, S.SLIDER])
        k_lid = S.CAM_Z / (S.CAM_Z - S.LID_Z)
        lid_c0 = self.W / 2 + (lid_x - S.COMP_W / 2 - 0.004) * self.s * k_lid
        lid_c1 = self.W / 2 + (lid_x + S.COMP_W / 2 + 0.004) * self.s * k_lid
        lid_r0 = self.H / 2 - S.CAB_Y[1] * self.s * k_lid
        lid_r1 = self.H / 2 - S.CAB_Y[0] * self.s * k_lid
        for layer in range(S.NUM_BLOCKS):
            bi = order[:, layer]
            pose = blocks[envs, bi]  # (n, 6)
            below = pose[:, 2] - S.BLOCK_HALF < S.LID_Z - 0.005
            in_drawer = pose[:, 2] < 0.0

            def hide(rows, cols, below=below, in_drawer=in_drawer):
                rc, cc = rows + 0.5, cols + 0.5
                under_lid = ((rc > lid_r0) & (rc < lid_r1))[:, :, None] & (
                    (cc > lid_c0[:, None]) & (cc < lid_c1[:, None])
                )[:, None, :]
                under_table = (rc <= self.row_front)[:, :, None] & in_drawer[:, None, None]
                return (under_lid & below[:, None, None]) | under_table

            top = pose[:, 2] + S.BLOCK_HALF
            rgb = BLOCK_RGB[bi]
            self._draw(cv, hc, envs, pose[:, 0], pose[:, 1], top, pose[:, 5], [
                self._box(0, 0, S.BLOCK_HALF + 0.004, S.BLOCK_HALF + 0.004, rgb * 0.5, None, top),
                self._box(0, 0, S.BLOCK_HALF - 0.002, S.BLOCK_HALF - 0.002, rgb),
            ], self._patch(0.04, top), hide=hide)  # fmt: skip

        out = {}
        out["rgb_gripper"], depth_g = self._gripper_view(cv, hc, tcp, yaw, width)
        # the gripper: two fingers and the bridge between them (thin, so a held block stays visible)
        off = width / 2 + S.FINGER_R
        extent = float(np.hypot(off.max() + 0.009, 0.013))
        self._draw(cv, hc, envs, tcp[:, 0], tcp[:, 1], tcp[:, 2] + 0.05, yaw, [
            ("pair", off, 0.0, 0.009, 0.013, FINGER_RGB, None, tcp[:, 2] + 0.04),
            self._box(0.0, 0.0, width / 2 + 2 * S.FINGER_R, 0.0055, BRIDGE_RGB, None, tcp[:, 2] + 0.07),
        ], self._patch(extent, tcp[:, 2] + 0.05))  # fmt: skip
        out["rgb_static"] = np.ascontiguousarray(cv[..., :3])
        if self.depth:
            out["depth_static"] = (S.CAM_Z - hc).astype(np.float32)
            out["depth_gripper"] = depth_g
        return out

    def _gripper_view(self, cv, hc, tcp, yaw, width):
        """A downward crop centred on the gripper, rotated with it, fingers overlaid: (n, h, w, 3)."""
        n, gh, gw, W, H = cv.shape[0], self.gh, self.gw, self.W, self.H
        half = 0.05 + 0.45 * np.clip(tcp[:, 2], 0.0, None)  # half field of view (m) at the table
        u = (np.arange(gw) + 0.5) / gw * 2 - 1  # (gw,) along the closing axis
        v = 1 - (np.arange(gh) + 0.5) / gh * 2  # (gh,)
        cu, su = np.cos(yaw), np.sin(yaw)
        # the crop is an affine map of (u, v): col = c0 + du[j] + dv[i], row = r0 + eu[j] + ev[i] (separable)
        sh = (self.s * half)[:, None]
        du, eu = sh * cu[:, None] * u, -sh * su[:, None] * u  # (n, gw)
        dv, ev = -sh * su[:, None] * v, -sh * cu[:, None] * v  # (n, gh)
        c0 = W / 2 + tcp[:, 0] * self.s - 0.5
        r0 = H / 2 - tcp[:, 1] * self.s - 0.5
        col = np.clip(((c0[:, None] + du)[:, None, :] + dv[:, :, None]).astype(np.float32), 0, W - 1.001)
        row = np.clip(((r0[:, None] + eu)[:, None, :] + ev[:, :, None]).astype(np.float32), 0, H - 1.001)
        flat = cv.view(np.uint32).reshape(-1)
        off = (np.arange(n, dtype=np.int32) * (H * W))[:, None, None]
        # fingers: dark bars from the bottom edge, closer to the camera than the table (so larger)
        uf = np.abs(u)[None, :] * half[:, None] / 1.3  # (n, gw) metres at finger depth
        wf = width[:, None] / 2
        finger = ((uf > wf) & (uf < wf + 2 * S.FINGER_R))[:, None, :] & (v[:, None] < 0.2)[None, :, :]  # (n, gh, gw)
        if self.gripper_filter == "nearest":
            base = off + (row + 0.5).astype(np.int32) * W + (col + 0.5).astype(np.int32)
            word = np.where(
                finger, np.array([*FINGER_RGB.astype(np.uint8), 255], np.uint8).view(np.uint32)[0], flat[base]
            )
            img = np.ascontiguousarray(word.view(np.uint8).reshape(n, gh, gw, 4)[..., :3])
        else:
            ci, ri = col.astype(np.int32), row.astype(np.int32)
            fc, fr = (col - ci)[..., None], (row - ri)[..., None]
            base = off + ri * W + ci

            def rgb_at(i):
                return flat[i].view(np.uint8).reshape(n, gh, gw, 4)[..., :3].astype(np.float32)

            top = rgb_at(base) * (1 - fc) + rgb_at(base + 1) * fc
            bottom = rgb_at(base + W) * (1 - fc) + rgb_at(base + W + 1) * fc
            img = top * (1 - fr) + bottom * fr
            img = np.where(finger[..., None], FINGER_RGB.astype(np.float32), img)
            img = (img + 0.5).astype(np.uint8)
        depth = None
        if hc is not None:
            h = hc.reshape(-1)[off + (row + 0.5).astype(np.int32) * W + (col + 0.5).astype(np.int32)]
            depth = np.clip(tcp[:, 2, None, None] + GRIPPER_CAM_DZ - h, 0.0, None)
            depth = np.where(finger, 0.05, depth).astype(np.float32)
        return img, depth
