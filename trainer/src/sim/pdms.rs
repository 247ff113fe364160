//! The NAVSIM PDM score of a planned trajectory in a scene (model.md §5), on 2D geometry:
//! PDMS = NC × DAC × (5·EP + 5·TTC + 2·C) / 12.
//!
//! The plan (8 poses at 2 Hz in the ego frame, as the policy outputs it) is prefixed with the
//! ego's start pose and interpolated to 10 Hz (41 states over 4 s) by a Catmull-Rom spline; that
//! is the reference a kinematic bicycle tracks from the ego's start speed ([`track`]), as
//! NAVSIM's `PDMSimulator` does, and the 41 simulated states are scored:
//! - NC (no collision): the ego box overlapping a vehicle gives 0, a static object ½ (min); a
//!   vehicle crossing the ego's route counts only where the ego's front edge meets it or while
//!   it stands (one driving into the ego's side or rear is not the ego's fault: NAVSIM's
//!   at-fault rule, kept here for the crossing traffic it is most about);
//! - DAC (drivable area): 0 if any ego corner leaves every drivable polygon;
//! - TTC: the ego box projected ahead at its speed and heading by 0, 0.3, 0.6, 0.9 s meeting an
//!   object that is in front of the ego gives 0 (ignored below 5e-3 m/s);
//! - C (comfort): the six NAVSIM bounds on longitudinal/lateral acceleration, jerk, yaw rate and
//!   yaw acceleration, by finite differences;
//! - EP (ego progress): the end's progress along the route centerline, relative to a reference
//!   planner's (1 when neither gets 5 m).
//!
//! Simplifications against NAVSIM, stated so results are read right: the tracker is a
//! critically damped PD law on the along-track error plus a curvature-feedforward law on the
//! lateral and heading errors, in place of NAVSIM's LQR, and its bicycle has no actuator lag
//! (NAVSIM: 0.2 s on acceleration, 0.05 s on steering) but rate and angle limits instead; the
//! ego cannot reverse; the start steering angle is the plan's own initial curvature (the scene
//! carries no logged yaw rate); comfort uses plain finite differences of the simulated poses
//! instead of Savitzky–Golay filters; and "at fault" collision types are not distinguished (any
//! overlap counts) except for crossing vehicles.

use crate::sim::world::WHEELBASE;

/// x, y (metres) and heading (radians).
pub type Pose = [f64; 3];

/// An oriented box.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Footprint {
    pub length: f64,
    pub width: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ObjectKind {
    Vehicle,
    /// A vehicle driving across the ego's route: a collision counts only where the ego's front
    /// edge meets it or while it stands.
    Crossing,
    Static,
}

/// Another road user or obstacle: its pose at every 10 Hz state (a static one may give one).
#[derive(Clone, Debug, PartialEq)]
pub struct Object {
    pub kind: ObjectKind,
    pub footprint: Footprint,
    pub poses: Vec<Pose>,
    /// Per state, whether the object is in the scene (it entered or left it during the clip);
    /// empty: at every state. Beyond its end the last entry holds, as for `poses`.
    pub present: Vec<bool>,
}

/// Below this speed (m/s) an object stands (NAVSIM's stopped-track threshold).
const STOPPED_SPEED: f64 = 5e-2;

impl Object {
    /// Its pose at state `i`, if it is in the scene then.
    fn pose_at(&self, i: usize) -> Option<Pose> {
        let present = self.present.is_empty() || self.present[i.min(self.present.len() - 1)];
        present.then(|| self.poses[i.min(self.poses.len() - 1)])
    }

    /// Its speed at state `i` from its poses (0 for a single pose).
    fn speed_at(&self, i: usize) -> f64 {
        let last = self.poses.len() - 1;
        let (a, b) = if i < last { (i, i + 1) } else { (last.saturating_sub(1), last) };
        let (p, q) = (self.poses[a], self.poses[b]);
        ((q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2)).sqrt() / DT
    }
}

/// What a plan is scored against, in the ego frame at t = 0.
#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    pub ego: Footprint,
    /// How far ahead of the ego's pose (its rear axle, which the tracker moves) along the
    /// heading the centre of its box lies.
    pub ego_centre_ahead: f64,
    /// Ego speed at t = 0 (m/s): the knot before the start of a plan too short to extrapolate.
    pub start_speed: f64,
    /// Drivable area: polygons (vertices in order).
    pub drivable: Vec<Vec<[f64; 2]>>,
    /// Route centerline, in driving order.
    pub centerline: Vec<[f64; 2]>,
    pub objects: Vec<Object>,
}

/// The sub-scores and the PDMS (of one plan, or their means over scenes).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Pdm {
    pub nc: f64,
    pub dac: f64,
    pub ttc: f64,
    pub c: f64,
    pub ep: f64,
    pub pdms: f64,
}

impl Pdm {
    /// Every score of `self` plus `other`'s (for means over scenes).
    pub fn add(&mut self, other: &Pdm) {
        for (s, o) in self.fields_mut().into_iter().zip(other.fields()) {
            *s += o;
        }
    }

    /// Every score divided by `n` (a sum over `n` scenes → their mean).
    pub fn divided(mut self, n: f64) -> Pdm {
        self.fields_mut().into_iter().for_each(|s| *s /= n);
        self
    }

    /// NC, DAC, TTC, C, EP, PDMS.
    pub fn fields(&self) -> [f64; 6] {
        [self.nc, self.dac, self.ttc, self.c, self.ep, self.pdms]
    }

    fn fields_mut(&mut self) -> [&mut f64; 6] {
        [&mut self.nc, &mut self.dac, &mut self.ttc, &mut self.c, &mut self.ep, &mut self.pdms]
    }
}

pub const DT: f64 = 0.1;
pub const PLAN_DT: f64 = 0.5;

/// 2 Hz plan poses → 41 states at 10 Hz from the start pose (0, 0, 0), through a uniform
/// Catmull-Rom spline of x, y and (unwrapped) heading. A piecewise-linear path would put an
/// acceleration step and so a jerk spike at every knot, failing comfort for any plan that is
/// not a straight cruise; the spline reproduces constant-acceleration motion exactly. The knots
/// before the start and after the end extrapolate the nearest three quadratically (linearly
/// with fewer knots; a plan of one pose continues the start speed back).
pub fn interpolate(plan: &[Pose], start_speed: f64) -> Vec<Pose> {
    let mut knots = vec![[0.0, 0.0, 0.0]];
    knots.extend_from_slice(plan);
    for i in 1..knots.len() {
        knots[i][2] = knots[i - 1][2] + wrap(knots[i][2] - knots[i - 1][2]);
    }
    let n = knots.len();
    let k = |i: usize, c: usize| knots[i][c];
    let (before, after): (Pose, Pose) = if n >= 3 {
        (
            std::array::from_fn(|c| 3.0 * k(0, c) - 3.0 * k(1, c) + k(2, c)),
            std::array::from_fn(|c| 3.0 * k(n - 1, c) - 3.0 * k(n - 2, c) + k(n - 3, c)),
        )
    } else {
        let after = if n == 2 { std::array::from_fn(|c| 2.0 * k(1, c) - k(0, c)) } else { knots[0] };
        // A reversing start (signed speeds, docs/data-format.md) is scored as standing.
        ([-start_speed.max(0.0) * PLAN_DT, 0.0, 0.0], after)
    };
    let at = |i: isize| -> Pose {
        if i < 0 {
            before
        } else if i as usize >= n {
            after
        } else {
            knots[i as usize]
        }
    };
    let per = (PLAN_DT / DT).round() as usize;
    let mut out = Vec::with_capacity(plan.len() * per + 1);
    for seg in 0..n.saturating_sub(1) as isize {
        let (p0, p1, p2, p3) = (at(seg - 1), at(seg), at(seg + 1), at(seg + 2));
        for j in 0..per {
            let t = j as f64 / per as f64;
            out.push(std::array::from_fn(|c| {
                0.5 * (2.0 * p1[c]
                    + (p2[c] - p0[c]) * t
                    + (2.0 * p0[c] - 5.0 * p1[c] + 4.0 * p2[c] - p3[c]) * t * t
                    + (3.0 * p1[c] - p0[c] - 3.0 * p2[c] + p3[c]) * t * t * t)
            }));
        }
    }
    out.push(knots[n - 1]);
    out
}

/// Longitudinal bandwidth ω (rad/s) of the tracker: acceleration = reference acceleration +
/// 2ω·(speed error) + ω²·(along-track position error), so the along-track error obeys
/// ë + 2ωė + ω²e = 0, critically damped. At 1 rad/s a speed offset between the log and the
/// plan is closed within about 2 s, and a 0.5 m/s offset costs a jerk near 3ω²·0.5 = 1.5 m/s³,
/// well inside the 4.13 m/s³ comfort bound, so the tracker itself does not fail comfort. (NAVSIM's
/// LQR tracks speed alone, with Q = 10, R = 1 over a 1 s horizon: a similar ~1 s⁻¹ gain.)
const LONGITUDINAL_BANDWIDTH: f64 = 1.0;
/// Lateral convergence rate λ (1/m): curvature = reference curvature − 2λ·(heading error) −
/// λ²·(lateral error), so the lateral error obeys e'' + 2λe' + λ²e = 0 in distance travelled,
/// critically damped, settling in about 4/λ = 20 m regardless of speed — what a driver does on
/// a lane change, and a steering demand that stays small at low speed.
const LATERAL_RATE: f64 = 0.2;
/// Cap (rad/s) on the lateral bandwidth λ·v: above 7.5 m/s λ shrinks so the time-domain
/// response stays near 1.5 rad/s rather than growing with speed into the steering-rate limit.
const LATERAL_BANDWIDTH_MAX: f64 = 1.5;
/// Acceleration limits (m/s²): 4 m/s² is a strong passenger car (NAVSIM's Pacifica is slower);
/// 8 m/s² is an ABS stop on dry asphalt (≈ 0.8 g). A plan asking more is not followed.
pub const MAX_ACCEL: f64 = 4.0;
pub const MAX_BRAKE: f64 = 8.0;
/// Front-wheel angle limit (rad), as the data's own pure-pursuit driver (`sim::world`): a
/// turning radius of L / tan 0.6 ≈ 4.2 m at the 2.9 m wheelbase.
pub const MAX_STEER: f64 = 0.6;
/// Front-wheel rate limit (rad/s): about 550°/s at the steering wheel with a 16:1 rack, a quick
/// but human hand. It is what keeps an impossible plan from being followed: yaw acceleration
/// is bounded by v/L·MAX_STEER_RATE (up to the cos² of the angle).
pub const MAX_STEER_RATE: f64 = 0.6;
/// Reference curvature is the reference yaw rate over the reference speed, floored here
/// (m/s) so a plan that turns in place asks a bounded curvature.
const CURVATURE_MIN_SPEED: f64 = 1.0;

/// Track a 2 Hz plan with a kinematic bicycle at 10 Hz, from the start pose (0, 0, 0) at
/// `start_speed`, as NAVSIM's `PDMSimulator` does before scoring: the reference is the spline
/// of [`interpolate`]; the controls are the acceleration and front-wheel angle of the laws
/// above, clamped to the limits above; the state is integrated by explicit Euler
/// (x += v cos θ dt, y += v sin θ dt, θ += v/L tan δ dt, v += a dt, v ≥ 0). Returns the same
/// number of states as [`interpolate`] (41 for 8 poses), the first one the start pose.
pub fn track(plan: &[Pose], start_speed: f64) -> Vec<Pose> {
    let reference = interpolate(plan, start_speed);
    let n = reference.len();
    if n < 2 {
        return reference;
    }
    // Per 0.1 s interval of the reference: speed along its mean heading (the chord direction of
    // a circular arc, so a constant-curvature plan gives its true speed), and yaw rate. The Euler
    // step moves by v_k·dt over interval k, so these are what v_k and the yaw increment must be.
    let mut speed = Vec::with_capacity(n - 1);
    let mut yaw_rate = Vec::with_capacity(n - 1);
    for w in reference.windows(2) {
        let turn = wrap(w[1][2] - w[0][2]);
        let mid = w[0][2] + 0.5 * turn;
        speed.push(((w[1][0] - w[0][0]) * mid.cos() + (w[1][1] - w[0][1]) * mid.sin()) / DT);
        yaw_rate.push(turn / DT);
    }
    // The last interval keeps the previous acceleration: dropping it to 0 would be a jerk step.
    let accel: Vec<f64> = (0..n - 1)
        .map(|k| match (speed.get(k + 1), k) {
            (Some(next), _) => (next - speed[k]) / DT,
            (None, 0) => 0.0,
            (None, _) => (speed[k] - speed[k - 1]) / DT,
        })
        .collect();
    let curvature = |k: usize| yaw_rate[k] / speed[k].abs().max(CURVATURE_MIN_SPEED);

    let (kv, kp) = (2.0 * LONGITUDINAL_BANDWIDTH, LONGITUDINAL_BANDWIDTH * LONGITUDINAL_BANDWIDTH);
    let [mut x, mut y, mut heading] = [0.0; 3];
    let mut v = start_speed.max(0.0);
    let mut steer = (WHEELBASE * curvature(0)).atan().clamp(-MAX_STEER, MAX_STEER);
    let mut states = Vec::with_capacity(n);
    states.push([x, y, heading]);
    for (k, r) in reference.iter().take(n - 1).enumerate() {
        // Errors of the ego in the reference pose's frame.
        let (c, s) = (r[2].cos(), r[2].sin());
        let (dx, dy) = (x - r[0], y - r[1]);
        let ahead = dx * c + dy * s;
        let left = -dx * s + dy * c;
        let heading_error = wrap(heading - r[2]);

        let a = (accel[k] + kv * (speed[k] - v) - kp * ahead).clamp(-MAX_BRAKE, MAX_ACCEL);
        // The heading (relative to the reference) that closes the lateral error, saturating at
        // a right angle so a large offset is approached, not circled; linearised, the law is
        // κ = κ_ref − 2λ·e_θ − λ²·e_y.
        let lambda = LATERAL_RATE.min(LATERAL_BANDWIDTH_MAX / v.max(1e-3));
        let approach = -(0.5 * lambda * left).atan();
        let kappa = curvature(k) + 2.0 * lambda * wrap(approach - heading_error);
        let wanted = (WHEELBASE * kappa).atan();
        steer = wanted.clamp(steer - MAX_STEER_RATE * DT, steer + MAX_STEER_RATE * DT).clamp(-MAX_STEER, MAX_STEER);

        x += v * heading.cos() * DT;
        y += v * heading.sin() * DT;
        heading += v / WHEELBASE * steer.tan() * DT;
        v = (v + a * DT).max(0.0);
        states.push([x, y, heading]);
    }
    states
}

fn wrap(a: f64) -> f64 {
    let two_pi = 2.0 * std::f64::consts::PI;
    (a + std::f64::consts::PI).rem_euclid(two_pi) - std::f64::consts::PI
}

fn corners(p: Pose, f: Footprint) -> [[f64; 2]; 4] {
    let (c, s) = (p[2].cos(), p[2].sin());
    let (hl, hw) = (f.length / 2.0, f.width / 2.0);
    [(hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw)].map(|(dx, dy)| [p[0] + c * dx - s * dy, p[1] + s * dx + c * dy])
}

/// The centre of a box `ahead` metres ahead of pose `p` along its heading.
fn ahead_of(p: Pose, ahead: f64) -> Pose {
    if ahead == 0.0 { p } else { [p[0] + ahead * p[2].cos(), p[1] + ahead * p[2].sin(), p[2]] }
}

/// Whether the front edge of the box `f` centred on `p` meets the box `fb` centred on `b`.
fn front_edge_meets(p: Pose, f: Footprint, b: Pose, fb: Footprint) -> bool {
    boxes_overlap(ahead_of(p, f.length / 2.0), Footprint { length: 0.0, width: f.width }, b, fb)
}

/// Separating-axis test of two oriented boxes (centred on the poses).
pub fn boxes_overlap(a: Pose, fa: Footprint, b: Pose, fb: Footprint) -> bool {
    let (ca, cb) = (corners(a, fa), corners(b, fb));
    for h in [a[2], a[2] + std::f64::consts::FRAC_PI_2, b[2], b[2] + std::f64::consts::FRAC_PI_2] {
        let axis = [h.cos(), h.sin()];
        let project = |cs: &[[f64; 2]; 4]| {
            cs.iter()
                .map(|p| p[0] * axis[0] + p[1] * axis[1])
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)))
        };
        let ((a0, a1), (b0, b1)) = (project(&ca), project(&cb));
        if a1 < b0 || b1 < a0 {
            return false;
        }
    }
    true
}

/// Even-odd point-in-polygon.
fn inside(p: [f64; 2], poly: &[[f64; 2]]) -> bool {
    let mut hit = false;
    for i in 0..poly.len() {
        let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
        if (a[1] > p[1]) != (b[1] > p[1]) && p[0] < a[0] + (p[1] - a[1]) / (b[1] - a[1]) * (b[0] - a[0]) {
            hit = !hit;
        }
    }
    hit
}

/// The point's projection onto a polyline: (arc length to its foot, signed distance, positive
/// to the left of the driving direction).
pub fn project(line: &[[f64; 2]], p: [f64; 2]) -> (f64, f64) {
    let (mut best, mut best_d, mut run) = ((0.0, 0.0), f64::INFINITY, 0.0);
    for w in line.windows(2) {
        let (a, b) = (w[0], w[1]);
        let seg = [b[0] - a[0], b[1] - a[1]];
        let len2 = seg[0] * seg[0] + seg[1] * seg[1];
        let t =
            if len2 > 0.0 { (((p[0] - a[0]) * seg[0] + (p[1] - a[1]) * seg[1]) / len2).clamp(0.0, 1.0) } else { 0.0 };
        let q = [a[0] + t * seg[0], a[1] + t * seg[1]];
        let d = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2);
        if d < best_d {
            let cross = seg[0] * (p[1] - a[1]) - seg[1] * (p[0] - a[0]);
            (best_d, best) = (d, (run + t * len2.sqrt(), d.sqrt() * cross.signum()));
        }
        run += len2.sqrt();
    }
    best
}

/// Arc length along the centerline of the point's projection.
pub fn progress_along(centerline: &[[f64; 2]], p: [f64; 2]) -> f64 {
    project(centerline, p).0
}

/// Comfort: all six bounds at every state (finite differences at 10 Hz) of the tracked motion.
/// The first interval moves at the logged start speed (the tracker starts there), so a plan
/// that disagrees with it shows up as the tracker's catch-up acceleration, bounded by its
/// gains, rather than as a speed step; there is no jerk before the first acceleration.
fn comfortable(states: &[Pose]) -> bool {
    let n = states.len();
    if n < 3 {
        return true;
    }
    // Speed and yaw rate between consecutive states.
    let mut speed = Vec::with_capacity(n);
    let mut yaw_rate = Vec::new();
    for w in states.windows(2) {
        let (dx, dy) = (w[1][0] - w[0][0], w[1][1] - w[0][1]);
        // Signed along the heading, so reversing is negative speed.
        speed.push((dx * w[0][2].cos() + dy * w[0][2].sin()) / DT);
        yaw_rate.push(wrap(w[1][2] - w[0][2]) / DT);
    }
    let lon_accel: Vec<f64> = speed.windows(2).map(|w| (w[1] - w[0]) / DT).collect();
    let lat_accel: Vec<f64> = speed.iter().zip(&yaw_rate).map(|(v, w)| v * w).collect();
    let lon_jerk: Vec<f64> = lon_accel.windows(2).map(|w| (w[1] - w[0]) / DT).collect();
    let jerk: Vec<f64> = lon_accel
        .windows(2)
        .zip(lat_accel.windows(2))
        .map(|(a, l)| (((a[1] - a[0]) / DT).powi(2) + ((l[1] - l[0]) / DT).powi(2)).sqrt())
        .collect();
    let yaw_accel: Vec<f64> = yaw_rate.windows(2).map(|w| (w[1] - w[0]) / DT).collect();
    lon_accel.iter().all(|&a| a > -4.05 && a < 2.40)
        && lat_accel.iter().all(|a| a.abs() < 4.89)
        && jerk.iter().all(|j| j.abs() < 8.37)
        && lon_jerk.iter().all(|j| j.abs() < 4.13)
        && yaw_rate.iter().all(|w| w.abs() < 0.95)
        && yaw_accel.iter().all(|w| w.abs() < 1.93)
}

/// Score a 2 Hz plan; `reference_progress` is the reference planner's progress in the same
/// scene (metres).
pub fn score(scene: &Scene, plan: &[Pose], reference_progress: f64) -> Pdm {
    score_with_progress(scene, plan, reference_progress).0
}

/// [`score`], and the plan's progress along the centerline (metres).
pub fn score_with_progress(scene: &Scene, plan: &[Pose], reference_progress: f64) -> (Pdm, f64) {
    let states = track(plan, scene.start_speed);
    let mut nc: f64 = 1.0;
    let mut dac = 1.0;
    let mut ttc = 1.0;
    for (i, &pose) in states.iter().enumerate() {
        // The speed comes from the poses; the geometry from the box around them.
        let ego = ahead_of(pose, scene.ego_centre_ahead);
        for o in &scene.objects {
            let Some(op) = o.pose_at(i) else { continue };
            if boxes_overlap(ego, scene.ego, op, o.footprint) {
                let at_fault = match o.kind {
                    ObjectKind::Crossing => {
                        front_edge_meets(ego, scene.ego, op, o.footprint) || o.speed_at(i) < STOPPED_SPEED
                    }
                    ObjectKind::Vehicle | ObjectKind::Static => true,
                };
                if at_fault {
                    nc = nc.min(if o.kind == ObjectKind::Static { 0.5 } else { 0.0 });
                }
            }
        }
        if corners(ego, scene.ego).iter().any(|c| !scene.drivable.iter().any(|poly| inside(*c, poly))) {
            dac = 0.0;
        }
        let speed =
            states.get(i + 1).map_or(0.0, |n| ((n[0] - pose[0]).powi(2) + (n[1] - pose[1]).powi(2)).sqrt() / DT);
        if speed >= 5e-3 {
            for k in 0..4 {
                let ahead = k as f64 * 0.3;
                let projected = [ego[0] + ahead * speed * ego[2].cos(), ego[1] + ahead * speed * ego[2].sin(), ego[2]];
                for o in &scene.objects {
                    let Some(op) = o.pose_at(i + 3 * k) else { continue };
                    let in_front = (op[0] - ego[0]) * ego[2].cos() + (op[1] - ego[1]) * ego[2].sin() > 0.0;
                    if in_front && boxes_overlap(projected, scene.ego, op, o.footprint) {
                        ttc = 0.0;
                    }
                }
            }
        }
    }
    let c = if comfortable(&states) { 1.0 } else { 0.0 };
    let end = *states.last().unwrap_or(&[0.0; 3]);
    let progress =
        (progress_along(&scene.centerline, [end[0], end[1]]) - progress_along(&scene.centerline, [0.0, 0.0])).max(0.0);
    let best = progress.max(reference_progress);
    let ep = if best > 5.0 { progress / best } else { 1.0 };
    let pdms = nc * dac * (5.0 * ep + 5.0 * ttc + 2.0 * c) / 12.0;
    (Pdm { nc, dac, ttc, c, ep, pdms }, progress)
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_reversing_start_is_tracked_as_standing() {
        let one = vec![[2.0, 0.0, 0.0]];
        let eight: Vec<Pose> = (1..=8).map(|i| [i as f64 * 1.5, 0.0, 0.0]).collect();
        for plan in [one, eight] {
            assert_eq!(track(&plan, -3.0), track(&plan, 0.0));
        }
    }

    use super::*;

    const CAR: Footprint = Footprint { length: 4.5, width: 1.9 };

    /// A straight two-lane road along +x, 100 m, centerline in the ego lane (y = 0).
    fn road(objects: Vec<Object>) -> Scene {
        Scene {
            ego: CAR,
            ego_centre_ahead: 0.0,
            start_speed: 5.0,
            drivable: vec![vec![[-10.0, -1.75], [100.0, -1.75], [100.0, 5.25], [-10.0, 5.25]]],
            centerline: vec![[-10.0, 0.0], [100.0, 0.0]],
            objects,
        }
    }

    /// Constant speed straight ahead in lane y.
    fn cruise(speed: f64, y: f64) -> Vec<Pose> {
        (1..=8).map(|t| [speed * 0.5 * t as f64, y, 0.0]).collect()
    }

    #[test]
    fn a_clean_cruise_scores_full_marks() {
        let (s, progress) = score_with_progress(&road(vec![]), &cruise(5.0, 0.0), 20.0);
        assert_eq!((s.nc, s.dac, s.ttc, s.c), (1.0, 1.0, 1.0, 1.0));
        assert!((progress - 20.0).abs() < 1e-9 && (s.ep - 1.0).abs() < 1e-9 && (s.pdms - 1.0).abs() < 1e-9, "{s:?}");
    }

    #[test]
    fn a_collision_gives_nc_0_and_a_static_obstacle_one_half() {
        let stopped = |kind| Object { kind, footprint: CAR, poses: vec![[12.0, 0.0, 0.0]], present: Vec::new() };
        let s = score(&road(vec![stopped(ObjectKind::Vehicle)]), &cruise(5.0, 0.0), 20.0);
        assert_eq!((s.nc, s.ttc, s.pdms), (0.0, 0.0, 0.0));
        let s = score(&road(vec![stopped(ObjectKind::Static)]), &cruise(5.0, 0.0), 20.0);
        assert_eq!(s.nc, 0.5);
        // The same car in the next lane is passed without contact.
        let beside =
            Object { kind: ObjectKind::Vehicle, footprint: CAR, poses: vec![[12.0, 3.5, 0.0]], present: Vec::new() };
        assert_eq!(score(&road(vec![beside]), &cruise(5.0, 0.0), 20.0).nc, 1.0);
    }

    /// A car driving along +y (across the ego's road) at `speed` through x = `x`, at `y0` at
    /// t = 0, for the 41 states.
    fn crossing(kind: ObjectKind, x: f64, y0: f64, speed: f64) -> Object {
        let poses = (0..41).map(|i| [x, y0 + speed * DT * i as f64, std::f64::consts::FRAC_PI_2]).collect();
        Object { kind, footprint: CAR, poses, present: Vec::new() }
    }

    #[test]
    fn a_crossing_car_driving_into_the_egos_side_is_not_the_egos_collision_but_running_into_one_is() {
        // At 5 m/s its front reaches the ego's right side at t = 2 s, beside the ego's middle
        // (x = 10); the ego's front edge is past it by then.
        let side = |kind| crossing(kind, 10.0, -13.2, 5.0);
        assert_eq!(score(&road(vec![side(ObjectKind::Vehicle)]), &cruise(5.0, 0.0), 20.0).nc, 0.0);
        assert_eq!(score(&road(vec![side(ObjectKind::Crossing)]), &cruise(5.0, 0.0), 20.0).nc, 1.0);
        // A crossing car that the ego's front runs into, slowly crossing or standing, counts.
        let ahead = crossing(ObjectKind::Crossing, 15.0, -2.0, 1.0);
        assert_eq!(score(&road(vec![ahead]), &cruise(5.0, 0.0), 20.0).nc, 0.0);
        let standing = crossing(ObjectKind::Crossing, 10.0, -2.0, 0.0);
        assert_eq!(score(&road(vec![standing]), &cruise(5.0, 0.0), 20.0).nc, 0.0);
    }

    #[test]
    fn an_object_counts_only_at_the_states_where_it_is_present() {
        // The stopped car of the collision test, in the scene only from state 30 (3 s) on: the
        // ego's box still overlaps it then.
        let stopped = |present: Vec<bool>| Object {
            kind: ObjectKind::Vehicle,
            footprint: CAR,
            poses: vec![[12.0, 0.0, 0.0]],
            present,
        };
        let s = score(&road(vec![stopped(vec![false])]), &cruise(5.0, 0.0), 20.0);
        assert_eq!((s.nc, s.ttc), (1.0, 1.0), "{s:?}");
        let late: Vec<bool> = (0..41).map(|i| i >= 30).collect();
        assert_eq!(score(&road(vec![stopped(late)]), &cruise(5.0, 0.0), 20.0).nc, 0.0);
        let gone: Vec<bool> = (0..41).map(|i| i >= 34).collect();
        assert_eq!(score(&road(vec![stopped(gone)]), &cruise(5.0, 0.0), 20.0).nc, 1.0);
    }

    #[test]
    fn the_ego_box_sits_ahead_of_the_pose_by_the_scenes_offset() {
        // Standing still, a car whose rear is 0.5 m ahead of the ego's front with the box centred
        // on the rear axle; with the centre 1.5 m ahead of the axle, the boxes overlap.
        let car =
            Object { kind: ObjectKind::Vehicle, footprint: CAR, poses: vec![[5.0, 0.0, 0.0]], present: Vec::new() };
        let mut scene = road(vec![car]);
        scene.start_speed = 0.0;
        let still = [[0.0, 0.0, 0.0]; 8];
        assert_eq!(score(&scene, &still, 20.0).nc, 1.0);
        scene.ego_centre_ahead = 1.5;
        assert_eq!(score(&scene, &still, 20.0).nc, 0.0);
        // The box, not the axle, is what must stay on the road, here starting 1 m behind the axle.
        let mut scene = road(vec![]);
        scene.start_speed = 0.0;
        scene.drivable = vec![vec![[-1.0, -1.75], [100.0, -1.75], [100.0, 5.25], [-1.0, 5.25]]];
        assert_eq!(score(&scene, &still, 20.0).dac, 0.0);
        scene.ego_centre_ahead = 1.5;
        assert_eq!(score(&scene, &still, 20.0).dac, 1.0);
    }

    #[test]
    fn leaving_the_road_gives_dac_0() {
        let drift: Vec<Pose> = (1..=8).map(|t| [2.5 * t as f64, -0.4 * t as f64, -0.1]).collect();
        let s = score(&road(vec![]), &drift, 20.0);
        assert_eq!((s.dac, s.pdms), (0.0, 0.0));
    }

    #[test]
    fn standing_still_gives_ep_0() {
        let mut scene = road(vec![]);
        scene.start_speed = 0.0;
        let s = score(&scene, &[[0.0, 0.0, 0.0]; 8], 20.0);
        assert_eq!((s.ep, s.ttc, s.c, s.nc, s.dac), (0.0, 1.0, 1.0, 1.0, 1.0));
        assert!((s.pdms - 7.0 / 12.0).abs() < 1e-12);
    }

    #[test]
    fn a_jerky_plan_gives_c_0() {
        // Alternating fast and slow half-seconds: large longitudinal jerk.
        let mut x = 0.0;
        let jerky: Vec<Pose> = (1..=8)
            .map(|t| {
                x += if t % 2 == 0 { 5.0 } else { 0.5 };
                [x, 0.0, 0.0]
            })
            .collect();
        let s = score(&road(vec![]), &jerky, 20.0);
        assert_eq!((s.c, s.nc, s.dac), (0.0, 1.0, 1.0));
    }

    #[test]
    fn a_lead_car_braking_ahead_is_a_ttc_infraction_before_any_contact() {
        // The lead car 9 m ahead stops; the ego brakes hard enough not to touch it, but its
        // projection 0.9 s ahead reaches it.
        let lead =
            Object { kind: ObjectKind::Vehicle, footprint: CAR, poses: vec![[9.5, 0.0, 0.0]], present: Vec::new() };
        let mut x = 0.0;
        let mut v = 5.0;
        let braking: Vec<Pose> = (1..=8)
            .map(|_| {
                let next = (v - 1.5f64).max(0.0);
                x += 0.25 * (v + next);
                v = next;
                [x, 0.0, 0.0]
            })
            .collect();
        let s = score(&road(vec![lead]), &braking, 20.0);
        assert_eq!((s.nc, s.ttc), (1.0, 0.0), "{s:?}");
    }

    /// Straight ahead from 8 m/s, slowing by 2 m/s² (1 m/s per 0.5 s step).
    fn braking_from_8() -> Vec<Pose> {
        let (mut x, mut v) = (0.0, 8.0);
        (1..=8)
            .map(|_| {
                let next = v - 1.0;
                x += 0.25 * (v + next);
                v = next;
                [x, 0.0, 0.0]
            })
            .collect()
    }

    #[test]
    fn steady_braking_and_a_gentle_curve_are_comfortable() {
        // Constant deceleration of 2 m/s² from 8 m/s: the spline keeps the jerk at zero and the
        // tracker's feedforward keeps it so.
        let mut scene = road(vec![]);
        scene.start_speed = 8.0;
        assert_eq!(score(&scene, &braking_from_8(), 20.0).c, 1.0);
        // A constant-curvature arc at 6 m/s (yaw rate 0.1 rad/s).
        let arc: Vec<Pose> = (1..=8)
            .map(|t| {
                let a = 0.1 * 0.5 * t as f64;
                [60.0 * a.sin(), 60.0 * (1.0 - a.cos()), a]
            })
            .collect();
        let mut curved = road(vec![]);
        curved.start_speed = 6.0;
        curved.drivable = vec![vec![[-10.0, -5.0], [100.0, -5.0], [100.0, 20.0], [-10.0, 20.0]]];
        assert_eq!(score(&curved, &arc, 20.0).c, 1.0);
    }

    #[test]
    fn interpolation_gives_41_states_through_the_plan_poses() {
        let states = interpolate(&cruise(5.0, 0.0), 5.0);
        assert_eq!(states.len(), 41);
        assert_eq!(states[5], [2.5, 0.0, 0.0]);
        assert_eq!(states[40], [20.0, 0.0, 0.0]);
    }

    /// A constant-curvature arc at `speed` with yaw rate `yaw_rate`, 8 poses at 2 Hz.
    fn arc(speed: f64, yaw_rate: f64) -> Vec<Pose> {
        let radius = speed / yaw_rate;
        (1..=8)
            .map(|t| {
                let a = yaw_rate * 0.5 * t as f64;
                [radius * a.sin(), radius * (1.0 - a.cos()), a]
            })
            .collect()
    }

    fn distance(a: Pose, b: Pose) -> f64 {
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
    }

    #[test]
    fn tracking_a_straight_cruise_reproduces_it() {
        let plan = cruise(5.0, 0.0);
        let (tracked, reference) = (track(&plan, 5.0), interpolate(&plan, 5.0));
        assert_eq!(tracked.len(), 41);
        for (t, r) in tracked.iter().zip(&reference) {
            assert!(distance(*t, *r) < 0.05 && (t[2] - r[2]).abs() < 1e-6, "{t:?} vs {r:?}");
        }
    }

    #[test]
    fn tracking_a_constant_curvature_arc_ends_near_its_end() {
        // The gentle arc of the comfort test, and a tight one: 8 m/s on a 20 m radius.
        for (speed, yaw_rate) in [(6.0, 0.1), (8.0, 0.4)] {
            let plan = arc(speed, yaw_rate);
            let tracked = track(&plan, speed);
            let (end, goal) = (tracked[40], plan[7]);
            assert!(distance(end, goal) < 0.5 && wrap(end[2] - goal[2]).abs() < 0.05, "{end:?} vs {goal:?}");
        }
    }

    #[test]
    fn an_impossible_sideways_jump_is_not_followed() {
        // 20 m to the left within the first 0.5 s, then straight on at 5 m/s.
        let plan: Vec<Pose> = cruise(5.0, 20.0);
        let tracked = track(&plan, 5.0);
        assert!(tracked[5][1] < 1.0, "followed the jump: {:?}", tracked[5]);
        // Every step is one a bicycle can make: speed within the acceleration limits, yaw rate
        // within v/L·tan(MAX_STEER), and the implied wheel angle moving within the rate limit.
        let mut last_steer: Option<f64> = None;
        for (k, w) in tracked.windows(2).enumerate() {
            let v = distance(w[1], w[0]) / DT;
            assert!(v <= 5.0 + MAX_ACCEL * DT * k as f64 + 1e-9, "step {k}: {v} m/s");
            let yaw_rate = wrap(w[1][2] - w[0][2]) / DT;
            assert!(yaw_rate.abs() <= v / WHEELBASE * MAX_STEER.tan() + 1e-9, "step {k}: yaw rate {yaw_rate}");
            let steer = (WHEELBASE * yaw_rate / v).atan();
            if let Some(last) = last_steer {
                assert!((steer - last).abs() <= MAX_STEER_RATE * DT + 1e-9, "step {k}: steer {last} -> {steer}");
            }
            last_steer = Some(steer);
        }
        // It does head over: by 4 s it has turned towards the plan and closed part of the gap.
        assert!(tracked[40][1] > 2.0, "{:?}", tracked[40]);
    }

    #[test]
    fn braking_from_a_logged_speed_off_the_plan_stays_comfortable() {
        // The 2 m/s² braking plan from 8 m/s, with the log 0.3 m/s faster: the tracker closes the
        // gap within the jerk bounds instead of starting with a speed step.
        let braking = braking_from_8();
        for start_speed in [8.0, 8.3, 7.7] {
            let mut scene = road(vec![]);
            scene.start_speed = start_speed;
            let s = score(&scene, &braking, 20.0);
            assert_eq!((s.c, s.nc, s.dac), (1.0, 1.0, 1.0), "start {start_speed}: {s:?}");
            let end = track(&braking, start_speed)[40];
            assert!(distance(end, braking[7]) < 0.1, "start {start_speed}: {end:?}");
        }
    }
}
