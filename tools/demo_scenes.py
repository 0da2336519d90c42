"""Synthetic road scenes for the demo model: one 3-D road (a straight run, a constant-curvature
arc, then straight again) seen by the five NAVSIM-layout cameras, the ego status the scene
implies, the ground-truth 4 s trajectory along the lane centre, and per-candidate metric labels.

Geometry. The ego frame is x forward, y left, z up, origin on the ground under the rear axle;
headings are counter-clockwise from +x. Traffic keeps right: the ego lane is centred on the
lane frame's y = 0, the oncoming lane lies to its left, and a scene places the ego
`lateral_offset` metres left of its lane centre with a heading `heading_error` relative to it.

Cameras are pinholes at (1.5, 0, 1.6) m with a 1545 px focal length and the principal point at
(960, 540) in a 1920x1080 image, yawed like nuPlan's CAM_L1/L0/F0/R0/R1. `render` colours any
set of pixel coordinates, so the training images can be made from exactly the source pixels the
planner's 8x INTER_LINEAR resize averages, without drawing the full frames.
"""
import math
from dataclasses import dataclass, field

import numpy as np

WIDTH, HEIGHT = 1920, 1080
FOCAL, CX, CY = 1545.0, 960.0, 540.0
CAMERA_POSITION = np.array([1.5, 0.0, 1.6])
CAMERA_YAW_DEG = {"CAM_L1": 110.0, "CAM_L0": 55.0, "CAM_F0": 0.0, "CAM_R0": -55.0, "CAM_R1": -110.0}
LANE_WIDTH = 3.5
# Lateral positions (metres left of the ego lane centre) of the painted lines.
RIGHT_EDGE, CENTRE_LINE, LEFT_EDGE = -LANE_WIDTH / 2, LANE_WIDTH / 2, 1.5 * LANE_WIDTH
SHOULDER = 0.6
LINE_WIDTH = 0.15
VEHICLE_HALF_WIDTH = 0.95
POSES, DT = 40, 0.1
COMMANDS = ["left", "straight", "right", "unknown"]
# A turn command is given when the lane heading 20 m ahead differs from today's by this much.
COMMAND_TURN_RAD = math.radians(10.0)


@dataclass
class Scene:
    """One road and the ego's state on it; everything else is derived."""

    curvature: float  # 1/m, positive turns left; 0 is a straight road
    curve_start: float  # metres of straight road before the arc
    arc_angle: float  # radians the arc turns through before the road straightens again
    lateral_offset: float  # ego position left of its lane centre, metres
    heading_error: float  # ego heading relative to the lane, radians
    speed: float  # m/s
    acceleration: float  # m/s^2, along the lane
    look: dict = field(default_factory=dict)  # colours and brightness

    def ego_status(self):
        """`ego.json`'s content: command one-hot, velocity and acceleration in the ego frame."""
        command = self.driving_command()
        one_hot = [1 if c == command else 0 for c in COMMANDS]
        return {"driving_command": one_hot, "velocity": [round(self.speed, 4), 0.0],
                "acceleration": [round(self.acceleration, 4), 0.0]}

    def driving_command(self):
        turn = self.lane_heading(20.0) - self.lane_heading(0.0)
        if turn > COMMAND_TURN_RAD:
            return "left"
        if turn < -COMMAND_TURN_RAD:
            return "right"
        return "straight"

    def lane_heading(self, s):
        if self.curvature == 0.0:
            return 0.0
        arc = np.clip((s - self.curve_start) * abs(self.curvature), 0.0, self.arc_angle)
        return float(np.sign(self.curvature) * arc)

    def centreline(self, s):
        """Points and headings of the lane centre at arc lengths `s` (lane frame)."""
        s = np.asarray(s, np.float64)
        x, y, h = s.copy(), np.zeros_like(s), np.zeros_like(s)
        if self.curvature != 0.0:
            k, sign = abs(self.curvature), np.sign(self.curvature)
            r = 1.0 / k
            along = np.clip(s - self.curve_start, 0.0, self.arc_angle * r)
            theta = along * k
            x = np.where(s > self.curve_start, self.curve_start + r * np.sin(theta), s)
            y = np.where(s > self.curve_start, sign * r * (1 - np.cos(theta)), 0.0)
            beyond = np.maximum(s - self.curve_start - self.arc_angle * r, 0.0)
            x = x + beyond * np.cos(theta)
            y = y + sign * beyond * np.sin(theta)
            h = sign * theta
        return x, y, h

    def ego_pose(self):
        """The ego's pose in the lane frame."""
        return 0.0, self.lateral_offset, self.heading_error

    def to_lane(self, px, py):
        x0, y0, h0 = self.ego_pose()
        c, s = math.cos(h0), math.sin(h0)
        return x0 + c * px - s * py, y0 + s * px + c * py

    def lane_coordinates(self, px, py):
        """Arc length and signed lateral offset (left positive) of ego-frame points."""
        return lane_coordinates(self, *self.to_lane(np.asarray(px, np.float64), np.asarray(py, np.float64)))

    def truth(self):
        """The ground-truth trajectory, (40, 3) in the ego frame: along the lane at the scene's
        speed and acceleration, merging from the ego's offset and heading error onto the lane
        centre with a quintic whose end has zero slope and curvature."""
        t = DT * np.arange(1, POSES + 1)
        stop_t = -self.speed / self.acceleration if self.acceleration < 0 else np.inf
        tt = np.minimum(t, stop_t)
        s = self.speed * tt + 0.5 * self.acceleration * tt ** 2
        merge = max(12.0, 2.5 * self.speed)
        e0, slope0 = self.lateral_offset, math.tan(self.heading_error)
        u = np.clip(s / merge, 0.0, 1.0)
        # Quintic with e(0)=e0, e'(0)=slope0, e''(0)=0 and e, e', e'' zero at the merge distance.
        a1 = slope0 * merge
        lateral = (e0 * (1 - 10 * u ** 3 + 15 * u ** 4 - 6 * u ** 5)
                   + a1 * (u - 6 * u ** 3 + 8 * u ** 4 - 3 * u ** 5))
        cx, cy, ch = self.centreline(s)
        lx, ly = cx - np.sin(ch) * lateral, cy + np.cos(ch) * lateral
        # Headings from the path itself (the tangent of the merge), the lane's where it stands still.
        fine = np.concatenate([[0.0], s])
        fx, fy, fh = self.centreline(fine)
        fl = np.concatenate([[e0], lateral])
        gx, gy = fx - np.sin(fh) * fl, fy + np.cos(fh) * fl
        dx, dy = np.diff(gx), np.diff(gy)
        moving = np.hypot(dx, dy) > 1e-4
        heading = np.where(moving, np.arctan2(dy, dx), ch)
        # Into the ego frame.
        x0, y0, h0 = self.ego_pose()
        c, sn = math.cos(h0), math.sin(h0)
        ex, ey = c * (lx - x0) + sn * (ly - y0), -sn * (lx - x0) + c * (ly - y0)
        eh = np.arctan2(np.sin(heading - h0), np.cos(heading - h0))
        return np.stack([ex, ey, eh], -1).astype(np.float32)


def lane_coordinates(scene, lx, ly):
    """(s, d) of lane-frame points: the nearest of the three road pieces decides."""
    best_d = np.full(lx.shape, np.inf)
    best_s = np.zeros(lx.shape)
    # Piece 1: the straight run, extended backwards.
    end1 = scene.curve_start if scene.curvature != 0.0 else np.inf
    s1 = np.minimum(lx, end1)
    dist1 = np.hypot(lx - s1, ly)
    best_d, best_s = ly.copy(), s1
    best_dist = dist1
    if scene.curvature == 0.0:
        return best_s, best_d
    k, sign = abs(scene.curvature), np.sign(scene.curvature)
    r = 1.0 / k
    # Mirror right turns onto left turns.
    my = sign * ly
    # Piece 2: the arc, centred at (curve_start, r).
    qx, qy = lx - scene.curve_start, my - r
    rho = np.hypot(qx, qy)
    alpha = np.arctan2(qx, -qy)  # 0 at the arc's start, growing along it
    on_arc = (alpha >= 0) & (alpha <= scene.arc_angle)
    dist2 = np.where(on_arc, np.abs(rho - r), np.inf)
    take = dist2 < best_dist
    best_dist = np.where(take, dist2, best_dist)
    best_d = np.where(take, sign * (r - rho), best_d)
    best_s = np.where(take, scene.curve_start + r * alpha, best_s)
    # Piece 3: the straight after the arc.
    th = scene.arc_angle
    ex, ey = scene.curve_start + r * math.sin(th), r * (1 - math.cos(th))
    tx, ty = math.cos(th), math.sin(th)
    along = np.maximum((lx - ex) * tx + (my - ey) * ty, 0.0)
    px, py = ex + along * tx, ey + along * ty
    dist3 = np.hypot(lx - px, my - py)
    lat3 = -(lx - ex) * ty + (my - ey) * tx
    take = dist3 < best_dist
    best_d = np.where(take, sign * lat3, best_d)
    best_s = np.where(take, scene.curve_start + r * th + along, best_s)
    return best_s, best_d


def sample_scene(rng, kind=None):
    """A random scene; `kind` forces 'straight', 'left' or 'right'."""
    kind = kind or rng.choice(["straight", "left", "right"], p=[0.3, 0.35, 0.35])
    if kind == "straight":
        curvature, start, angle = 0.0, 0.0, 0.0
    else:
        radius = math.exp(rng.uniform(math.log(25.0), math.log(200.0)))
        curvature = (1.0 if kind == "left" else -1.0) / radius
        start, angle = rng.uniform(0.0, 25.0), rng.uniform(math.radians(45), math.radians(120))
    speed = rng.uniform(2.0, 13.0)
    acceleration = rng.uniform(-1.0, 1.0) if speed > 4.0 else rng.uniform(0.0, 1.0)
    look = {
        "asphalt": rng.uniform(55, 105),
        "grass": [rng.uniform(60, 110), rng.uniform(95, 140), rng.uniform(50, 85)],
        "sky": [rng.uniform(150, 200), rng.uniform(175, 215), rng.uniform(215, 250)],
        "brightness": rng.uniform(0.8, 1.15),
        "dash_phase": rng.uniform(0, 9.0),
    }
    return Scene(curvature, start, angle, rng.uniform(-0.6, 0.6), math.radians(rng.uniform(-4, 4)), speed,
                 acceleration, look)


def render(scene, camera, u, v, rng):
    """RGB float values (0..255) of the pixels at (u, v) of `camera`, with sensor noise."""
    yaw = math.radians(CAMERA_YAW_DEG[camera])
    fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    a, b = (u + 0.5 - CX) / FOCAL, (v + 0.5 - CY) / FOCAL
    dx = fwd[0] + right[0] * a
    dy = fwd[1] + right[1] * a
    dz = -b
    look = scene.look
    out = np.empty(u.shape + (3,))
    sky_t = np.clip(-dz * 3.0, 0.0, 1.0)[..., None]
    sky = np.array(look["sky"])
    out[:] = sky * (1 - 0.35 * sky_t)
    ground = dz < -1e-4
    t = CAMERA_POSITION[2] / np.where(ground, -dz, 1.0)
    gx, gy = CAMERA_POSITION[0] + t * dx, CAMERA_POSITION[1] + t * dy
    s, d = scene.lane_coordinates(gx, gy)
    dist = t * np.sqrt(dx * dx + dy * dy)
    grass = np.array(look["grass"])
    # A faint pattern on the grass so distance is visible, fading out with distance.
    pattern = 0.08 * np.sin(gx * 0.9) * np.sin(gy * 1.3)
    colour = grass * (1 + pattern)[..., None]
    asphalt = (RIGHT_EDGE - SHOULDER <= d) & (d <= LEFT_EDGE + SHOULDER)
    colour = np.where(asphalt[..., None], look["asphalt"], colour)
    half = LINE_WIDTH / 2
    edge = (np.abs(d - RIGHT_EDGE) < half) | (np.abs(d - LEFT_EDGE) < half)
    colour = np.where(edge[..., None], 235.0, colour)
    dashed = (np.abs(d - CENTRE_LINE) < half) & (np.mod(s + look["dash_phase"], 9.0) < 3.0)
    colour = np.where(dashed[..., None], np.array([240.0, 200.0, 60.0]), colour)
    haze = np.clip(dist / 350.0, 0.0, 1.0)[..., None]
    colour = colour * (1 - haze) + sky * 0.9 * haze
    out = np.where(ground[..., None], colour, out) * look["brightness"]
    out += rng.normal(0.0, 3.0, out.shape)
    return np.clip(out, 0, 255)


def camera_image(scene, camera, rng):
    """The full 1920x1080 uint8 RGB image."""
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float64)
    return np.rint(render(scene, camera, u, v, rng)).astype(np.uint8)


def network_input(scene, rng, width=512, height=128):
    """The planner's input for this scene, uint8 (height, width, 3): the crop, stitch and
    INTER_LINEAR resize of the three front cameras, computed from only the source pixels an
    exact 8x resize reads (rows/cols 8i+3 and 8i+4, averaged as (sum + 2) >> 2)."""
    scale = 4096 // width
    assert scale == 1024 // height and scale % 2 == 0
    cols = scale * np.arange(width)[:, None] + np.array([scale // 2 - 1, scale // 2])
    rows = scale * np.arange(height)[:, None] + np.array([scale // 2 - 1, scale // 2])
    cols = cols.reshape(-1)
    rr = (rows.reshape(-1) + 28).astype(np.float64)
    # Stitched column -> (camera, its source column): l0[:, 416:-416] | f0 | r0[:, 416:-416].
    pieces = [("CAM_L0", 0, 1088, 416), ("CAM_F0", 1088, 3008, -1088), ("CAM_R0", 3008, 4096, 416 - 3008)]
    values = np.zeros((rr.size, cols.size, 3))
    for camera, lo, hi, shift in pieces:
        sel = (cols >= lo) & (cols < hi)
        vv, uu = np.meshgrid(rr, (cols[sel] + shift).astype(np.float64), indexing="ij")
        values[:, sel] = render(scene, camera, uu, vv, rng)
    px = np.rint(values).astype(np.int64).reshape(height, 2, width, 2, 3)
    stitched = (px.sum((1, 3)) + 2) >> 2
    return stitched.astype(np.uint8)


def metric_labels(scene, vocab, truth):
    """Per-candidate labels in the official head order, computable from the road alone
    (no other agents, no traffic lights): (len(vocab), 8) float32, plus the imitation target."""
    n = vocab.shape[0]
    s, d = scene.lane_coordinates(vocab[..., 0], vocab[..., 1])
    s0, _ = scene.lane_coordinates(np.zeros(1), np.zeros(1))
    inside = ((d - VEHICLE_HALF_WIDTH >= RIGHT_EDGE - SHOULDER) & (d + VEHICLE_HALF_WIDTH <= LEFT_EDGE + SHOULDER))
    drivable = inside.all(1)
    oncoming = (d > CENTRE_LINE).any(1)
    # Within 0.5 m of the lane centre, or no further out than the truth's merge onto it allows.
    _, truth_d = scene.lane_coordinates(truth[:, 0], truth[:, 1])
    lane_keeping = (np.abs(d) <= np.maximum(0.5, np.abs(truth_d) + 0.3)).all(1)
    progress = s[:, -1] - s0[0]
    truth_s, _ = scene.lane_coordinates(truth[:, 0], truth[:, 1])
    truth_progress = max(truth_s[-1] - s0[0], 0.5)
    # Progress along the lane relative to the truth's: the distance the scene's speed and
    # acceleration carry the ego is full credit; 10% short of it or beyond it costs 0.2.
    ratio = progress / truth_progress
    ego_progress = np.clip(1.0 - 2.0 * np.abs(ratio - 1.0), 0.0, 1.0) * drivable
    # Comfort with the history: the candidate's speed over its first and its last second against
    # what the ego's speed and acceleration give (the truth's).
    def speeds(traj):
        first = np.hypot(traj[..., 9, 0], traj[..., 9, 1])
        last = np.hypot(traj[..., 39, 0] - traj[..., 29, 0], traj[..., 39, 1] - traj[..., 29, 1])
        return first, last
    (first, last), (truth_first, truth_last) = speeds(vocab), speeds(truth)
    comfort = (np.abs(first - truth_first) < 0.75) & (np.abs(last - truth_last) < 1.0)
    ones = np.ones(n)
    labels = np.stack([
        drivable.astype(float),  # no_at_fault_collisions: leaving the road is the collision here
        drivable.astype(float),  # drivable_area_compliance
        ones,  # time_to_collision_within_bound
        ego_progress,  # ego_progress
        (~oncoming).astype(float),  # driving_direction_compliance
        lane_keeping.astype(float),  # lane_keeping
        ones,  # traffic_light_compliance
        comfort.astype(float),  # history_comfort
    ], 1).astype(np.float32)
    return labels


def imitation_target(vocab, truth, sigma=0.5):
    """The official soft target: softmax(-sum (vocab[:, 4::5] - truth[4::5])^2 / sigma)."""
    diff = vocab[:, 4::5] - truth[None, 4::5]
    cost = (diff ** 2).sum((1, 2)) / sigma
    e = np.exp(-(cost - cost.min()))
    return (e / e.sum()).astype(np.float32)


def turn_of(trajectory, threshold_deg=5.0):
    """left / straight / right from the heading at 4 s."""
    h = math.degrees(float(trajectory[-1][2]))
    return "left" if h > threshold_deg else "right" if h < -threshold_deg else "straight"


def displacement_error(plan, truth):
    plan, truth = np.asarray(plan, np.float64), np.asarray(truth, np.float64)
    return float(np.hypot(plan[:, 0] - truth[:, 0], plan[:, 1] - truth[:, 1]).mean())
