"""Scripted pick-and-place expert for LIBERO tasks whose goal is one `(On OBJ DEST)` or
`(In OBJ REGION)` predicate (LIBERO-Spatial, LIBERO-Object, and the pick-and-place tasks of the
other suites), with privileged object poses read from the simulator.

Used by `fram_sim_worker.py`'s EXPERT request (`fram-eval collect`). The controller is LIBERO's
OSC_POSE with delta actions in [-1, 1] (0.05 m and 0.5 rad per unit at 20 Hz); gripper -1 open,
+1 close. Phases: above the object, descend, close, lift, above the destination, lower, open,
retreat. Translation is a clipped proportional controller; the orientation is held top-down
(fingers closing along world y). Objects wider than the open gripper (bowls) are grasped at the
rim, on the side along y that is further from other objects. Narrower objects are grasped across
their narrow side, off-centre along the long side when the ~0.2 m wide hand would hit a tall
neighbour at the centre (ray casts against the scene). The carry height clears everything under
the held object's way to the destination (a basket's walls stand higher than its contain region,
a neighbour may stand in the way). Per-episode randomness (seeded)
perturbs approach offsets, heights, speeds and gains so demos are not identical.

Every action is rounded to float32 before it is executed, so the stored actions replay exactly
through the protocol's f32 STEP.
"""
import numpy as np

try:
    import mujoco
except ImportError:  # pragma: no cover
    mujoco = None

TRANS_SCALE = 0.05  # m per unit action (OSC_POSE output_max)
ROT_SCALE = 0.5  # rad per unit action
GRIPPER_OPEN_WIDTH = 0.075  # an object narrower than this along y is grasped across its centre
FINGER_BELOW_SITE = 0.01  # fingertips are about this far below the grip site


class UnsupportedTask(Exception):
    """The task's goal is not a single On/In predicate."""


def goal_of(inner):
    """(predicate, object, destination) from the env's parsed BDDL goal, or UnsupportedTask."""
    goal = inner.parsed_problem.get("goal_state", [])
    text = " ".join("(" + " ".join(str(x) for x in g) + ")" for g in goal) or "(none)"
    if len(goal) != 1 or len(goal[0]) != 3 or str(goal[0][0]).lower() not in ("on", "in"):
        raise UnsupportedTask(
            f"goal {text}: the scripted expert only does one (On OBJECT DESTINATION) or (In OBJECT REGION)")
    pred, obj, dest = (str(x) for x in goal[0])
    if obj not in inner.objects_dict:
        raise UnsupportedTask(f"goal {text}: {obj} is not a movable object of the scene")
    if dest not in inner.objects_dict and dest not in inner.fixtures_dict and dest not in inner.object_sites_dict:
        raise UnsupportedTask(f"goal {text}: destination {dest} not found in the scene")
    return pred.lower(), obj, dest, text


def _subtree(model, root):
    sub = {root}
    for b in range(root + 1, model.nbody):
        if model.body_parentid[b] in sub:
            sub.add(b)
    return sub


def body_extent(sim, body_id):
    """World AABB (lo, hi) of the collision geoms of a body and its children."""
    m, d = sim.model, sim.data
    sub = _subtree(m, body_id)
    pts = []
    for g in range(m.ngeom):
        if m.geom_bodyid[g] not in sub or (m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0):
            continue
        R = d.geom_xmat[g].reshape(3, 3)
        p = d.geom_xpos[g]
        t, s = m.geom_type[g], m.geom_size[g]
        if t == 7:  # mesh
            mid = m.geom_dataid[g]
            a, n = m.mesh_vertadr[mid], m.mesh_vertnum[mid]
            local = m.mesh_vert[a:a + n]
        elif t == 6:  # box
            local = np.array([[x, y, z] for x in (-s[0], s[0]) for y in (-s[1], s[1]) for z in (-s[2], s[2])])
        elif t in (5, 3):  # cylinder, capsule
            h = s[1] + (s[0] if t == 3 else 0.0)
            local = np.array([[x, y, z] for x in (-s[0], s[0]) for y in (-s[0], s[0]) for z in (-h, h)])
        elif t == 2:  # sphere
            local = np.array([[x, y, z] for x in (-s[0], s[0]) for y in (-s[0], s[0]) for z in (-s[0], s[0])])
        else:
            r = m.geom_rbound[g]
            local = np.array([[-r, -r, -r], [r, r, r]])
        pts.append(local @ R.T + p)
    if not pts:
        p = d.body_xpos[body_id]
        return p - 0.02, p + 0.02
    P = np.concatenate(pts)
    return P.min(0), P.max(0)


def _quat_xyzw_to_mat(q):
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _axis_angle(R):
    """Axis-angle vector of a rotation matrix."""
    c = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(c)
    if angle < 1e-6:
        return np.zeros(3)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if np.pi - angle < 1e-3:  # near 180°: axis from the diagonal
        axis = np.sqrt(np.maximum((np.diag(R) + 1) / 2, 0))
        k = int(np.argmax(axis))
        axis[[i for i in range(3) if i != k]] *= np.sign(R[k, [i for i in range(3) if i != k]] + 1e-12)
        return axis / np.linalg.norm(axis) * angle
    return v / (2 * np.sin(angle)) * angle


# Top-down: 180° about world x (the EE z axis points down, fingers close along world y).
DOWN = np.diag([1.0, -1.0, -1.0])


def _rz(yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class Expert:
    """One episode of the scripted expert. `step_fn(action) -> done` executes an action."""

    def __init__(self, inner, rng):
        self.inner = inner
        self.pred, self.obj, self.dest, self.goal_text = goal_of(inner)
        self.rng = rng
        # Per-episode variation.
        self.speed = rng.uniform(0.55, 1.0)  # max |action| of translation
        self.gain = rng.uniform(0.8, 1.2)  # proportional gain (per 0.05 m of error)
        self.jitter = rng.uniform(-0.006, 0.006, size=2)  # grasp offset in xy
        self.above = rng.uniform(0.06, 0.10)  # approach height above the object top
        self.depth = rng.uniform(-0.004, 0.006)  # extra grasp depth
        self.close_steps = int(rng.integers(10, 15))
        self.open_steps = int(rng.integers(8, 12))
        self.place_jitter = rng.uniform(-0.01, 0.01, size=2)
        self.lift_margin = rng.uniform(0.04, 0.07)
        self.yaw = 0.0  # 0: fingers close along world y; pi/2: along world x
        self.tried = []  # grasp sides already tried: (axis, sign) at a rim, (axis, offset) across
        self.side = None
        m = self.sim.model
        self._robot_bodies = {b for b in range(m.nbody)
                              if (m.body(b).name or "").startswith(("robot", "gripper", "mount"))}

    # ----- scene
    @property
    def sim(self):
        return self.inner.sim

    def obj_pos(self):
        return np.array(self.sim.data.body_xpos[self.inner.obj_body_id[self.obj]])

    def obj_extent(self):
        return body_extent(self.sim, self.inner.obj_body_id[self.obj])

    def dest_geometry(self):
        """(centre xy, top z) of the destination."""
        inner, sim = self.inner, self.sim
        if self.dest in inner.object_sites_dict:
            sid = sim.model.site_name2id(self.dest)
            p = np.array(sim.data.site_xpos[sid])
            size = sim.model.site_size[sid]
            return p[:2], p[2] + (size[2] if self.pred == "on" else 0.0)
        bid = inner.obj_body_id[self.dest]
        lo, hi = body_extent(sim, bid)
        return np.array(sim.data.body_xpos[bid][:2]), hi[2]

    def eef(self, obs):
        return np.asarray(obs["robot0_eef_pos"], dtype=np.float64)

    # ----- control
    def action(self, obs, target, grip):
        err = target - self.eef(obs)
        trans = np.clip(self.gain * err / TRANS_SCALE, -self.speed, self.speed)
        R = _quat_xyzw_to_mat(np.asarray(obs["robot0_eef_quat"], dtype=np.float64))
        rot = np.clip(_axis_angle(_rz(self.yaw) @ DOWN @ R.T) / ROT_SCALE * 0.8, -0.5, 0.5)
        a = np.concatenate([trans, rot, [grip]])
        return np.clip(a, -1.0, 1.0).astype(np.float32).astype(np.float64)

    def _ray_down(self, x, y, z, sub):
        """First hit of a vertical ray from (x, y, z) down, skipping the robot and non-colliding
        geoms: ('obj' | 'other' | None, hit z)."""
        m, d = self.sim.model, self.sim.data
        gid = np.zeros(1, dtype=np.int32)
        for _ in range(20):
            dist = mujoco.mj_ray(m._model, d._data, np.array([x, y, z], dtype=np.float64),
                                 np.array([0.0, 0.0, -1.0]), None, 1, -1, gid)
            if dist < 0 or gid[0] < 0:
                return None, -np.inf
            g = int(gid[0])
            hz = z - dist
            b = int(m.geom_bodyid[g])
            if b in self._robot_bodies or (m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0):
                z = hz - 1e-4
                continue
            return ("obj" if b in sub else "other"), hz
        return None, -np.inf

    def _blocked(self, xy, z, axis):
        """How far (m) obstacles other than the object rise above what the fingers (and the hand
        above them) need, for a top-down grasp at site (xy, z) closing along world `axis`
        (0: x, 1: y). <= 0: clear."""
        if mujoco is None:
            return 0.0
        sub = _subtree(self.sim.model, self.inner.obj_body_id[self.obj])
        u = np.zeros(2)
        u[axis] = 1.0
        v = np.array([-u[1], u[0]])
        tip = z - FINGER_BELOW_SITE
        start = z + 0.3
        worst = -np.inf
        pts = [(a, b, tip) for a in (-0.045, -0.03, 0.03, 0.045) for b in (-0.01, 0.01)]
        pts += [(a, b, tip + 0.055) for a in (-0.09, -0.05, 0.0, 0.05, 0.09) for b in (-0.03, 0.03)]
        for a, b, allowed in pts:
            p = xy + a * u + b * v
            kind, hz = self._ray_down(p[0], p[1], start, sub)
            if kind == "other":
                worst = max(worst, hz - allowed)
        return worst

    def path_top(self, start_xy, end_xy, margin=0.01):
        """Highest obstacle (z) under the held object's footprint (its AABB now, `margin`
        wider) while its centre travels from `start_xy` to `end_xy`: along the straight line and
        along the per-axis clipped controller's path (diagonal first, then along one axis)."""
        if mujoco is None:
            return -np.inf
        sub = _subtree(self.sim.model, self.inner.obj_body_id[self.obj])
        lo, hi = self.obj_extent()
        pos = self.obj_pos()[:2]
        rel_lo, rel_hi = lo[:2] - pos - margin, hi[:2] - pos + margin
        d = end_xy - start_xy
        corner = start_xy + np.sign(d) * np.min(np.abs(d))
        segments = [(start_xy, end_xy), (start_xy, corner), (corner, end_xy)]
        top = -np.inf
        for a, b in segments:
            n = int(np.ceil(np.linalg.norm(b - a) / 0.02)) + 1
            for t in np.linspace(0.0, 1.0, n):
                c = a + t * (b - a)
                for fx in (0.0, 0.5, 1.0):
                    for fy in (0.0, 0.5, 1.0):
                        q = c + rel_lo + np.array([fx, fy]) * (rel_hi - rel_lo)
                        kind, hz = self._ray_down(q[0], q[1], 1.0, sub)
                        if kind == "other":
                            top = max(top, hz)
        return top

    def clear_drop_xy(self, dest_xy, dest_top):
        """Where in the destination region to lower the held object: the point (object
        position) whose footprint (the held object's and the fingers' extent) meets the lowest
        obstacles (a basket's handle and rim are avoided), the centre preferred on ties."""
        if mujoco is None:
            return dest_xy
        try:
            sid = self.sim.model.site_name2id(self.dest)
            half = np.abs(self.sim.data.site_xmat[sid].reshape(3, 3) @ self.inner.object_sites_dict[self.dest].size)[:2]
        except Exception:  # noqa: BLE001
            return dest_xy
        sub = _subtree(self.sim.model, self.inner.obj_body_id[self.obj])
        lo, hi = self.obj_extent()
        pos = self.obj_pos()[:2]
        rel_lo, rel_hi = lo[:2] - pos, hi[:2] - pos
        start = max(hi[2], dest_top) + 0.3
        best = None
        lim = np.maximum(half - 0.015, 0.0)
        for dx in np.linspace(-lim[0], lim[0], 5):
            for dy in np.linspace(-lim[1], lim[1], 5):
                c = dest_xy + np.array([dx, dy])
                worst = -np.inf
                for fx in (0.0, 0.5, 1.0):
                    for fy in (0.0, 0.5, 1.0):
                        q = c + rel_lo + np.array([fx, fy]) * (rel_hi - rel_lo)
                        kind, hz = self._ray_down(q[0], q[1], start, sub)
                        if kind == "other":
                            worst = max(worst, hz)
                key = (round(worst, 2), dx * dx + dy * dy)
                if best is None or key < best[0]:
                    best = (key, c)
        return best[1]

    def _pick_side(self, cands, z):
        """The grasp side to take from `cands`, [(side, site xy)] in order of preference, each
        side's first element the closing axis: the first not yet tried (all, if every one was)
        whose fingers and hand are clear at height z, else the least blocked."""
        order = [c for c in cands if c[0] not in self.tried] or cands
        scored = [(self._blocked(p, z, side[0]), i, side) for i, (side, p) in enumerate(order)]
        clear = [t for t in scored if t[0] <= 0.0]
        return (clear[0] if clear else min(scored, key=lambda t: (t[0], t[1])))[2]

    def grasp_point(self, side=None):
        lo, hi = self.obj_extent()
        centre = self.obj_pos()
        width_y = hi[1] - lo[1]
        width_x = hi[0] - lo[0]
        xy = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2])
        height = hi[2] - lo[2]
        if min(width_y, width_x) > GRIPPER_OPEN_WIDTH:
            # Rim grasp: a wall of the object, the fingers closing across it. Sides along y
            # first (the one further from other objects), then along x (the gripper turned 90°);
            # a side where the fingers or hand would hit something else (a drawer, a cabinet,
            # a neighbour) is skipped.
            z = hi[2] - 0.028 - self.depth
            if side is None:
                others = [self.sim.data.body_xpos[self.inner.obj_body_id[o]][:2]
                          for o in self.inner.objects_dict if o not in (self.obj, self.dest)]
                cands = []
                for axis, w in ((1, width_y), (0, width_x)):
                    r = w / 2 - 0.012
                    for sg in (1.0, -1.0):
                        p = xy.copy()
                        p[axis] += sg * r
                        dmin = min((np.linalg.norm(p - o) for o in others), default=1.0)
                        cands.append(((axis, sg), p, dmin))
                y_c = sorted(cands[:2], key=lambda c: -c[2])
                x_c = sorted(cands[2:], key=lambda c: -c[2])
                side = self._pick_side([(c[0], c[1]) for c in y_c + x_c], z)
            axis, sg = side
            w = width_y if axis == 1 else width_x
            self.side = side
            xy = xy.copy()
            xy[axis] += sg * (w / 2 - 0.012)
            self.yaw = 0.0 if axis == 1 else np.pi / 2
            self.rim = True
        else:
            # Fingers close across the narrower horizontal side, at the centre if the hand is
            # clear of the neighbours there (the hand is ~0.2 m wide along the closing axis and
            # hits a tall neighbour beside a flat box); else shifted along the object's long
            # side, or closing across the other side where that fits the open gripper.
            # The pads reach ~1.2 cm below the grip site and the descent stops within 6 mm of
            # its target: a site at least 1.4 cm above the support keeps a flat box's grasp
            # at least 1 cm deep.
            z = max(lo[2] + 0.014, min(hi[2] - 0.025, lo[2] + 0.55 * height) - self.depth)
            if side is None:
                first = 1 if width_y <= width_x or width_y <= GRIPPER_OPEN_WIDTH - 0.01 else 0
                cands = []
                for axis in (first, 1 - first):
                    w_close, w_long = (width_y, width_x) if axis == 1 else (width_x, width_y)
                    if axis != first and w_close > GRIPPER_OPEN_WIDTH - 0.01:
                        continue
                    reach = max(0.0, w_long / 2 - 0.015)
                    for off in (0.0, reach / 2, -reach / 2, reach, -reach) if reach > 0.005 else (0.0,):
                        off = round(off, 4)
                        p = xy.copy()
                        p[1 - axis] += off
                        cands.append(((axis, off), p))
                side = self._pick_side(cands, z)
            axis, off = side
            self.side = side
            xy = xy.copy()
            xy[1 - axis] += off
            self.yaw = 0.0 if axis == 1 else np.pi / 2
            self.rim = False
        xy = xy + self.jitter * (0.3 if self.rim else 1.0)
        return np.array([xy[0], xy[1], z]), lo, hi, centre

    def run(self, step_fn, obs, max_steps):
        """Runs the phases; returns (actions, success, phase reached, steps)."""
        actions = []
        state = {"obs": obs, "done": False}

        def act(target, grip):
            a = self.action(state["obs"], target, grip)
            obs, done = step_fn(a)
            actions.append(a)
            state["obs"], state["done"] = obs, done
            return done or len(actions) >= max_steps

        self.trace = []

        def go(target_fn, grip, tol, limit, tol_z=None):
            """Moves until within tolerance (xy and z), stalled, or `limit` steps."""
            recent = []
            for _ in range(limit):
                target = target_fn()
                eef = self.eef(state["obs"])
                err = target - eef
                if np.linalg.norm(err[:2]) < tol and abs(err[2]) < (tol_z or tol):
                    break
                recent.append(eef)
                if len(recent) > 8 and np.linalg.norm(recent[-1] - recent[-9]) < 0.002:
                    break  # blocked (e.g. the object touches its support): go on from here
                if act(target, grip):
                    return True
            self.trace.append((phase, len(actions), self.eef(state["obs"]).round(3).tolist(),
                               self.obj_pos().round(3).tolist(), np.round(target_fn(), 3).tolist()))
            return False

        def hold(target, grip, n):
            for _ in range(n):
                if act(target, grip):
                    return True
            return False

        grasp, lo, hi, _ = self.grasp_point()
        top = hi[2]
        approach_z = max(self.eef(obs)[2], top + self.above)
        lifted = False
        for _try in range(3):
            side = self.side
            phase = "approach"
            if go(lambda: np.array([grasp[0], grasp[1], approach_z]), -1.0, 0.008, 120, 0.02):
                return actions, state["done"], phase
            phase = "descend"
            # Re-aim at the object as it is now (it may have settled since the reset).
            grasp, lo, hi, _ = self.grasp_point(side)
            if go(lambda: grasp, -1.0, 0.005, 80, 0.006):
                return actions, state["done"], phase
            if self.rim and self.eef(state["obs"])[2] > grasp[2] + 0.015 and _try < 2:
                # Blocked above the rim (a wall, a drawer): back up and take another side.
                phase = "back up"
                self.tried.append(self.side)
                up = self.eef(state["obs"]).copy()
                up[2] = approach_z
                if go(lambda: up, -1.0, 0.01, 40, 0.015):
                    return actions, state["done"], phase
                grasp, lo, hi, _ = self.grasp_point()
                continue
            phase = "close"
            if hold(grasp, 1.0, self.close_steps):
                return actions, state["done"], phase
            obj_z0 = self.obj_pos()[2]
            dest_xy, dest_top = self.dest_geometry()
            # Carry height: the object's bottom clears the destination's top, what it lifted
            # from, and everything under its way there (a basket's walls, a tall neighbour).
            grasp_above_bottom = self.eef(state["obs"])[2] - lo[2]
            way_top = self.path_top(self.obj_pos()[:2], dest_xy)
            carry_z = max(dest_top, top, way_top) + grasp_above_bottom + self.lift_margin
            phase = "lift"
            here = self.eef(state["obs"]).copy()
            if go(lambda: np.array([here[0], here[1], carry_z]), 1.0, 0.01, 80, 0.015):
                return actions, state["done"], phase
            if self.obj_pos()[2] >= obj_z0 + 0.02:
                lifted = True
                break
            if _try == 2:
                break
            # Not lifted (slipped, or a finger caught on a neighbour): open, back up, retry
            # from another side.
            phase = "regrasp"
            here = self.eef(state["obs"]).copy()
            if hold(here, -1.0, self.open_steps):
                return actions, state["done"], phase
            self.tried.append(self.side)
            up = here.copy()
            up[2] = approach_z
            if go(lambda: up, -1.0, 0.01, 40, 0.015):
                return actions, state["done"], phase
            grasp, lo, hi, _ = self.grasp_point()
            top = hi[2]
        if not lifted:
            return actions, state["done"], "lift (object not lifted)"
        phase = "carry"
        if self.pred == "in" and self.dest in self.inner.object_sites_dict:
            dest_xy = self.clear_drop_xy(dest_xy, dest_top)

        def carry_target():
            offset = self.eef(state["obs"])[:2] - self.obj_pos()[:2]
            xy = dest_xy + self.place_jitter + offset
            return np.array([xy[0], xy[1], carry_z])

        if go(carry_target, 1.0, 0.008, 150, 0.02):
            return actions, state["done"], phase
        phase = "lower"
        if self.pred == "on":
            place_bottom = dest_top + 0.01
        else:
            place_bottom = dest_top + 0.02
        place_z = place_bottom + grasp_above_bottom

        def lower_target():
            t = carry_target()
            t[2] = place_z
            return t

        if go(lower_target, 1.0, 0.01, 80, 0.008):
            return actions, state["done"], phase
        phase = "open"
        here = self.eef(state["obs"]).copy()
        if hold(here, -1.0, self.open_steps):
            return actions, state["done"], phase
        phase = "retreat"
        up = here + np.array([0.0, 0.0, 0.12])
        while len(actions) < max_steps:
            if act(up, -1.0):
                break
        return actions, state["done"], phase
