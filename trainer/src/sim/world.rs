//! Procedural driving world v2: a random road (straights, curves and junctions where the route
//! turns left or right onto a cross street or goes straight over one) with lanes in the ego's
//! direction and, optionally, oncoming lanes; an ego car driven by a kinematic bicycle model with
//! pure-pursuit lane keeping and lane changes; vehicles in both directions whose longitudinal
//! control, like the ego's car following, is the Intelligent Driver Model; parked or broken-down
//! vehicles on the shoulder or in a lane. Logged at a low rate into a [`Clip`] with
//! front-camera frames.
//!
//! It exists so the whole pipeline (tokenizer, model, scorer) can be trained and tested without
//! an external simulator; a real exporter writes the same raw-clip format instead.
//!
//! Simplifications, stated: the route road has priority at every junction and nobody drives on
//! the cross streets; agents never change lanes (they queue behind a stopped obstacle); only the
//! ego changes lanes, and only to pass a stopped vehicle.

use std::f64::consts::{FRAC_PI_2, PI};

use serde::{Deserialize, Serialize};

use super::camera::{Camera, render_front};
use super::clip::{
    AGENT_MOVING, AGENT_ONCOMING, AGENT_PARKED, COMMAND_LEFT, COMMAND_RIGHT, COMMAND_STRAIGHT, Clip, EgoBox, Junction,
    Road, Strip,
};
use crate::rng::Rng;
use crate::{Error, Result};

/// Distance between the ego's rear and front axle.
pub const WHEELBASE: f64 = 2.9;
/// Footprint of every vehicle (ego and agents).
pub const VEHICLE_LENGTH: f64 = 4.5;
pub const VEHICLE_WIDTH: f64 = 1.9;
/// Lane width of every generated road.
pub const LANE_WIDTH: f64 = 3.5;
/// Range of the ego's cruise target speed (m/s).
pub const EGO_SPEED_RANGE: (f64, f64) = (6.0, 14.0);
/// Ego longitudinal acceleration bound (m/s²).
pub const MAX_ACCEL: f64 = 2.0;
/// Ego braking bound (m/s²), inside NAVSIM's comfort bound of 4.05.
pub const MAX_BRAKE: f64 = 3.5;
/// Ego jerk bound (m/s³) outside emergencies: well inside NAVSIM's 4.13, because the scorer sees
/// the motion through a spline of its 2 Hz samples, which roughly doubles a jerk step.
pub const MAX_JERK: f64 = 1.5;
/// Ego jerk bound (m/s³) when IDM asks for a hard brake behind a leader.
pub const EMERGENCY_JERK: f64 = 8.0;
/// Heading change over the command horizon that counts as a turn (rad).
pub const TURN_THRESHOLD: f64 = 0.35;
/// How far ahead the command looks (s).
pub const COMMAND_HORIZON_S: f64 = 4.0;

/// Lateral accel the ego accepts in curves; sets the curve speed limit.
const MAX_LATERAL_ACCEL: f64 = 2.5;
/// Deceleration used when planning for curves, below SPEED_ACCEL so the P law can catch up.
const PLAN_DECEL: f64 = 1.0;
/// Gain (1/s) of the ego's P law on the speed, and its acceleration bound (m/s²).
const SPEED_GAIN: f64 = 0.6;
const SPEED_ACCEL: f64 = 1.5;
/// Time (s) the speed P law lags its target by (its time constant plus the jerk-limited ramp to
/// PLAN_DECEL); curve speed plans start braking this much earlier.
const SPEED_LAG: f64 = 1.0 / SPEED_GAIN + PLAN_DECEL / MAX_JERK;
/// Road behind the ego's start, so agents can spawn behind it.
const START_STATION: f64 = 40.0;
/// Integration step for the centerline (m); samples are taken every metre.
const ROAD_SUBSTEP: f64 = 0.05;
/// Length of the cross streets beyond the junction box (m).
const ARM_LENGTH: f64 = 60.0;
/// Length of the clothoid into and out of a junction turn (m).
const TURN_RAMP: f64 = 8.0;
/// How far before a junction's middle station the ego counts as at the junction (m).
const JUNCTION_REACHED: f64 = 15.0;
/// Least distance from the ego's start to the first junction (m).
const FIRST_JUNCTION_AHEAD: f64 = 80.0;
/// Length of the clothoid into and out of a curve (m).
const CURVE_RAMP: f64 = 12.0;
/// Radius of the inner road edge in a junction turn (m): the kerb radius.
const TURN_INNER_RADIUS: (f64, f64) = (8.0, 12.0);
/// Two vehicles whose lateral offsets differ by less than this can touch (width + margin).
const LATERAL_CLEARANCE: f64 = VEHICLE_WIDTH + 0.5;
/// Agents' braking bound (m/s²).
const AGENT_MAX_BRAKE: f64 = 6.0;
/// Where a parked car on the shoulder stands, beyond the right road edge (m, to its centre).
const SHOULDER_OFFSET: f64 = 0.5 * VEHICLE_WIDTH + 0.4;

/// Size, length and rates of synthesised clips, and how often each road element appears.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct WorldConfig {
    /// Camera image height in pixels.
    pub height: usize,
    /// Camera image width in pixels.
    pub width: usize,
    /// Clip length in seconds; the clip has `floor(seconds * hz) + 1` frames.
    pub seconds: f32,
    /// Log rate of frames, poses and commands.
    pub hz: f32,
    /// Simulation rate; a multiple of `hz`.
    pub sim_hz: f32,
    /// Upper bound on vehicles driving in the ego's direction.
    pub max_agents: usize,
    /// How often each road element and kind of traffic appears (`[data.world]` of a job).
    pub mix: WorldMix,
}

/// The world's mix of road elements and traffic.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct WorldMix {
    /// Upper bound on vehicles in the oncoming lanes.
    pub max_oncoming_agents: usize,
    /// Probability that each road piece after the first is a junction (else a straight or curve).
    pub junction_prob: f32,
    /// Probability that the route turns (left or right, equally) at a junction.
    pub turn_prob: f32,
    /// Probability that the road has oncoming lanes.
    pub oncoming_prob: f32,
    /// Oncoming lanes of a road that has them: 1 to this many.
    pub max_oncoming_lanes: u32,
    /// Probability of a parked or broken-down vehicle ahead of the ego.
    pub obstacle_prob: f32,
    /// Probability that such a vehicle stands in a lane rather than on the shoulder.
    pub obstacle_in_lane_prob: f32,
}

impl Default for WorldConfig {
    fn default() -> Self {
        WorldConfig {
            height: 32,
            width: 64,
            seconds: 12.0,
            hz: 2.0,
            sim_hz: 10.0,
            max_agents: 4,
            mix: WorldMix::default(),
        }
    }
}

impl Default for WorldMix {
    fn default() -> Self {
        WorldMix {
            max_oncoming_agents: 3,
            junction_prob: 0.45,
            turn_prob: 0.6,
            oncoming_prob: 0.6,
            max_oncoming_lanes: 2,
            obstacle_prob: 0.35,
            obstacle_in_lane_prob: 0.6,
        }
    }
}

impl WorldMix {
    /// Checks ranges; `prefix` is the dotted path of this table in the config file.
    pub fn validate(&self, prefix: &str) -> Result<()> {
        let field = |name: &str| format!("{prefix}.{name}");
        for (name, p) in [
            ("junction_prob", self.junction_prob),
            ("turn_prob", self.turn_prob),
            ("oncoming_prob", self.oncoming_prob),
            ("obstacle_prob", self.obstacle_prob),
            ("obstacle_in_lane_prob", self.obstacle_in_lane_prob),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(Error::config(field(name), format!("is a probability, got {p}")));
            }
        }
        if self.junction_prob > 0.9 {
            return Err(Error::config(field("junction_prob"), "at most 0.9, so roads also have curves and straights"));
        }
        if !(1..=4).contains(&self.max_oncoming_lanes) {
            return Err(Error::config(field("max_oncoming_lanes"), "must be in 1..=4"));
        }
        Ok(())
    }
}

impl WorldConfig {
    /// Checks ranges; `prefix` is the dotted path of this table in the config file.
    pub fn validate(&self, prefix: &str) -> Result<()> {
        let field = |name: &str| format!("{prefix}.{name}");
        if self.height == 0 || self.width == 0 {
            return Err(Error::config(field("height"), "must be non-zero"));
        }
        if !(self.seconds.is_finite() && self.seconds > 0.0 && self.seconds <= 600.0) {
            return Err(Error::config(field("seconds"), "must be in (0, 600]"));
        }
        if !(self.hz.is_finite() && self.hz > 0.0) {
            return Err(Error::config(field("hz"), "must be positive"));
        }
        let ratio = self.sim_hz / self.hz;
        if !(ratio.is_finite() && ratio >= 1.0 && (ratio - ratio.round()).abs() < 1e-3) {
            return Err(Error::config(field("sim_hz"), "must be a whole multiple of hz"));
        }
        self.mix.validate(prefix)
    }

    /// Number of logged frames in a clip.
    pub fn num_frames(&self) -> usize {
        (self.seconds as f64 * self.hz as f64 + 1e-6).floor() as usize + 1
    }

    fn steps_per_log(&self) -> usize {
        ((self.sim_hz / self.hz).round() as usize).max(1)
    }
}

/// The Intelligent Driver Model (Treiber, Hennecke & Helbing 2000): the acceleration of a
/// vehicle at `speed` v with desired speed v0 behind a leader `gap` s ahead (bumper to bumper)
/// closing at Δv = v − v_leader,
/// a = a_max [1 − (v/v0)^4 − (s*/s)²], s* = s0 + max(0, vT + vΔv / (2√(a_max b))).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Idm {
    /// a_max (m/s²).
    pub max_accel: f64,
    /// b, the comfortable deceleration (m/s²).
    pub comfort_decel: f64,
    /// s0, the gap kept at standstill (m).
    pub min_gap: f64,
    /// T, the time headway (s).
    pub headway: f64,
}

impl Idm {
    /// Agents: a little brisker than the ego.
    pub const AGENT: Idm = Idm { max_accel: 1.5, comfort_decel: 2.0, min_gap: 2.0, headway: 1.2 };
    /// The ego behind another vehicle.
    pub const EGO: Idm = Idm { max_accel: 1.5, comfort_decel: 1.5, min_gap: 2.5, headway: 1.4 };
    /// The ego behind a parked vehicle: it stops far enough back to pull out around it.
    pub const EGO_OBSTACLE: Idm = Idm { min_gap: 10.0, ..Idm::EGO };

    /// Acceleration at `speed` towards `desired_speed`, behind `leader` = (gap, leader speed).
    pub fn accel(&self, speed: f64, desired_speed: f64, leader: Option<(f64, f64)>) -> f64 {
        let free = 1.0 - (speed / desired_speed.max(0.1)).powi(4);
        let interaction = leader.map_or(0.0, |(gap, leader_speed)| {
            let dynamic = speed * self.headway
                + speed * (speed - leader_speed) / (2.0 * (self.max_accel * self.comfort_decel).sqrt());
            let desired_gap = self.min_gap + dynamic.max(0.0);
            (desired_gap / gap.max(0.1)).powi(2)
        });
        self.max_accel * (free - interaction)
    }
}

/// One piece of the generated road: curvature varies linearly from start to end (a clothoid;
/// constant for arcs and straights).
#[derive(Clone, Copy, Debug)]
struct Segment {
    length: f64,
    /// Signed curvature (1/m) at the start and end, positive turning left.
    curvature_start: f64,
    curvature_end: f64,
    /// Index into the road's junctions for the pieces of a junction.
    junction: Option<usize>,
}

impl Segment {
    fn straight(length: f64) -> Self {
        Segment { length, curvature_start: 0.0, curvature_end: 0.0, junction: None }
    }

    fn curvature(&self, u: f64) -> f64 {
        self.curvature_start + (self.curvature_end - self.curvature_start) * (u / self.length).clamp(0.0, 1.0)
    }
}

/// A junction as generated: the stations bracketing its turn (or its centre, twice, when straight).
#[derive(Clone, Copy, Debug)]
struct JunctionPlan {
    turn: u8,
    start: f64,
    end: f64,
    /// Lanes each way of the cross street of a straight-through junction.
    cross_lanes: u32,
}

/// The road at 1 m resolution with what the simulation needs beyond [`Road`].
struct RoadGeometry {
    points: Vec<[f64; 2]>,
    /// Continuous (unwrapped) heading at each point.
    headings: Vec<f64>,
    curvatures: Vec<f64>,
    segments: Vec<Segment>,
    road: Road,
    stations: Vec<f32>,
}

impl RoadGeometry {
    fn generate(cfg: &WorldConfig, rng: &mut Rng, min_length: f64) -> RoadGeometry {
        let num_lanes = 2 + rng.below(2) as u32;
        let oncoming_lanes = if rng.uniform() < cfg.mix.oncoming_prob as f64 {
            1 + rng.below(cfg.mix.max_oncoming_lanes.max(1) as u64) as u32
        } else {
            0
        };
        let half = 0.5 * LANE_WIDTH * num_lanes as f64;
        let left_extent = half + LANE_WIDTH * oncoming_lanes as f64;
        let start_heading = rng.range(-PI, PI);
        // The first piece is straight and covers the spawn area, so every clip starts calm.
        let mut segments = vec![Segment::straight(START_STATION + rng.range(10.0, 40.0))];
        let mut plans: Vec<JunctionPlan> = Vec::new();
        let mut total = segments[0].length;
        let mut net_turn = 0.0;
        while total < min_length {
            let mut pieces = Vec::new();
            if rng.uniform() < cfg.mix.junction_prob as f64 {
                // Room to slow down from the top speed before the first junction.
                let approach = rng.range(20.0, 40.0).max(START_STATION + FIRST_JUNCTION_AHEAD - total);
                pieces.push(Segment::straight(approach));
                let mut turn = COMMAND_STRAIGHT;
                if rng.uniform() < cfg.mix.turn_prob as f64 {
                    let mut sign: f64 = if rng.uniform() < 0.5 { 1.0 } else { -1.0 };
                    // Capping the accumulated turn keeps the road from spiralling back onto itself,
                    // which would confuse nearest-segment projection.
                    if (net_turn + sign * FRAC_PI_2).abs() > 2.1 {
                        sign = -sign;
                    }
                    net_turn += sign * FRAC_PI_2;
                    turn = if sign > 0.0 { COMMAND_LEFT } else { COMMAND_RIGHT };
                    // The inner edge is the right edge turning right, the far oncoming edge left.
                    let inner = if sign > 0.0 { left_extent } else { half };
                    let radius = inner + rng.range(TURN_INNER_RADIUS.0, TURN_INNER_RADIUS.1);
                    let kappa = sign / radius;
                    let arc = (FRAC_PI_2 - TURN_RAMP / radius) * radius;
                    let junction = Some(plans.len());
                    pieces.push(Segment { length: TURN_RAMP, curvature_start: 0.0, curvature_end: kappa, junction });
                    pieces.push(Segment { length: arc, curvature_start: kappa, curvature_end: kappa, junction });
                    pieces.push(Segment { length: TURN_RAMP, curvature_start: kappa, curvature_end: 0.0, junction });
                    plans.push(JunctionPlan {
                        turn,
                        start: total + pieces[0].length,
                        end: total + pieces[0].length + 2.0 * TURN_RAMP + arc,
                        cross_lanes: num_lanes,
                    });
                } else {
                    let cross_lanes = 1 + rng.below(2) as u32;
                    let length = 2.0 * LANE_WIDTH * cross_lanes as f64 + 20.0;
                    let centre = total + pieces[0].length + 0.5 * length;
                    plans.push(JunctionPlan { turn, start: centre, end: centre, cross_lanes });
                    pieces.push(Segment { junction: Some(plans.len() - 1), ..Segment::straight(length) });
                }
                pieces.push(Segment::straight(rng.range(25.0, 45.0)));
            } else if rng.uniform() < 0.4 {
                pieces.push(Segment::straight(rng.range(20.0, 60.0)));
            } else {
                let radius = rng.range(25.0, 80.0);
                let angle = rng.range(30.0, 90.0).to_radians();
                let mut sign = if rng.uniform() < 0.5 { 1.0 } else { -1.0 };
                if (net_turn + sign * angle).abs() > 2.1 {
                    sign = -sign;
                }
                net_turn += sign * angle;
                // Clothoids in and out (each turning half as much as an arc of their length)
                // keep the lateral jerk of driving it bounded.
                let kappa = sign / radius;
                let ramp = CURVE_RAMP.min(0.5 * radius * angle);
                let arc = radius * angle - ramp;
                pieces.push(Segment { length: ramp, curvature_start: 0.0, curvature_end: kappa, junction: None });
                pieces.push(Segment { length: arc, curvature_start: kappa, curvature_end: kappa, junction: None });
                pieces.push(Segment { length: ramp, curvature_start: kappa, curvature_end: 0.0, junction: None });
            }
            for piece in pieces {
                total += piece.length;
                segments.push(piece);
            }
        }

        let samples = total.floor() as usize + 1;
        let substeps_per_sample = (1.0 / ROAD_SUBSTEP).round() as usize;
        let (mut x, mut y, mut heading) = (0.0f64, 0.0f64, start_heading);
        let mut points = Vec::with_capacity(samples);
        let mut headings = Vec::with_capacity(samples);
        let mut curvatures = Vec::with_capacity(samples);
        let mut segment_index = 0;
        let mut segment_start = 0.0;
        let mut s = 0.0;
        let curvature_at = |at: f64, index: &mut usize, start: &mut f64| {
            while at > *start + segments[*index].length && *index + 1 < segments.len() {
                *start += segments[*index].length;
                *index += 1;
            }
            segments[*index].curvature(at - *start)
        };
        for sample in 0..samples {
            if sample > 0 {
                for _ in 0..substeps_per_sample {
                    let dh =
                        curvature_at(s + 0.5 * ROAD_SUBSTEP, &mut segment_index, &mut segment_start) * ROAD_SUBSTEP;
                    let mid_heading = heading + 0.5 * dh;
                    x += ROAD_SUBSTEP * mid_heading.cos();
                    y += ROAD_SUBSTEP * mid_heading.sin();
                    heading += dh;
                    s += ROAD_SUBSTEP;
                }
            }
            points.push([x, y]);
            headings.push(heading);
            curvatures.push(curvature_at(s, &mut segment_index, &mut segment_start));
        }
        let mut geometry = RoadGeometry {
            points,
            headings,
            curvatures,
            segments,
            road: Road {
                centerline: Vec::new(),
                lane_width: LANE_WIDTH as f32,
                num_lanes,
                oncoming_lanes,
                junctions: Vec::new(),
                strips: Vec::new(),
            },
            stations: Vec::new(),
        };
        geometry.road.centerline = geometry.points.iter().map(|p| [p[0] as f32, p[1] as f32]).collect();
        for plan in &plans {
            geometry.add_junction(plan, half, left_extent);
        }
        geometry.stations = geometry.road.stations();
        geometry
    }

    /// The junction's centre and its strips: for a turn, the road the route leaves (straight on
    /// past the junction) and the one it turns onto (extended back across the junction as the
    /// cross street's other arm); for a straight junction, the cross street.
    fn add_junction(&mut self, plan: &JunctionPlan, half: f64, left_extent: f64) {
        let f = |p: [f64; 2]| [p[0] as f32, p[1] as f32];
        let along = |p: [f64; 2], h: f64, d: f64| [p[0] + d * h.cos(), p[1] + d * h.sin()];
        let left_of = |p: [f64; 2], h: f64, d: f64| [p[0] - d * h.sin(), p[1] + d * h.cos()];
        let (lanes, oncoming) = (self.road.num_lanes, self.road.oncoming_lanes);
        if plan.turn == COMMAND_STRAIGHT {
            let (centre, h) = self.at(plan.start, 0.0);
            let cross = h + FRAC_PI_2;
            let from = along(centre, cross, -(half + ARM_LENGTH));
            let to = along(centre, cross, left_extent + ARM_LENGTH);
            let lanes = plan.cross_lanes;
            self.road.junctions.push(Junction { centre: f(centre), station: plan.start as f32, turn: plan.turn });
            self.road.strips.push(Strip { from: f(from), to: f(to), lanes_right: lanes, lanes_left: lanes });
            return;
        }
        let ((pa, ha), (pb, hb)) = (self.at(plan.start, 0.0), self.at(plan.end, 0.0));
        // pa + t·u_a = pb − r·u_b, solved for t by Cramer's rule.
        let (ua, ub) = ([ha.cos(), ha.sin()], [hb.cos(), hb.sin()]);
        let det = ua[0] * ub[1] - ua[1] * ub[0];
        let (dx, dy) = (pb[0] - pa[0], pb[1] - pa[1]);
        let t = (dx * ub[1] - dy * ub[0]) / det;
        let corner = along(pa, ha, t);
        let exit = (pb[0] - corner[0]) * ub[0] + (pb[1] - corner[1]) * ub[1];
        // How far the other road's asphalt reaches past the corner: turning right the far side
        // is the oncoming half, turning left the ego-direction half.
        let beyond = if plan.turn == COMMAND_RIGHT { left_extent } else { half };
        let ahead_from = left_of(pa, ha, half);
        let ahead_to = left_of(along(corner, ha, beyond + ARM_LENGTH), ha, half);
        let cross_from = left_of(along(corner, hb, -(beyond + ARM_LENGTH)), hb, half);
        let cross_to = left_of(along(corner, hb, exit), hb, half);
        let station = 0.5 * (plan.start + plan.end);
        self.road.junctions.push(Junction { centre: f(corner), station: station as f32, turn: plan.turn });
        for (from, to) in [(ahead_from, ahead_to), (cross_from, cross_to)] {
            self.road.strips.push(Strip { from: f(from), to: f(to), lanes_right: lanes, lanes_left: oncoming });
        }
    }

    fn length(&self) -> f64 {
        (self.points.len() - 1) as f64
    }

    /// Point and heading at arc length `s`, offset `lateral` to the left; beyond either end the
    /// road continues straight.
    fn at(&self, s: f64, lateral: f64) -> ([f64; 2], f64) {
        let clamped = s.clamp(0.0, self.length());
        let i = (clamped.floor() as usize).min(self.points.len() - 2);
        let f = clamped - i as f64;
        let (a, b) = (self.points[i], self.points[i + 1]);
        let heading = self.headings[i] + f * (self.headings[i + 1] - self.headings[i]);
        let extra = s - clamped;
        let x = a[0] + f * (b[0] - a[0]) + extra * heading.cos() - lateral * heading.sin();
        let y = a[1] + f * (b[1] - a[1]) + extra * heading.sin() + lateral * heading.cos();
        ([x, y], heading)
    }

    fn curvature_at(&self, s: f64) -> f64 {
        if s < 0.0 || s > self.length() {
            return 0.0;
        }
        let i = (s.round() as usize).min(self.points.len() - 1);
        self.curvatures[i]
    }

    /// Curvature of the path at offset `lateral` (tighter on the inside of a bend).
    fn lane_curvature_at(&self, s: f64, lateral: f64) -> f64 {
        let kappa = self.curvature_at(s);
        kappa / (1.0 - kappa * lateral).max(0.2)
    }

    /// Station and lateral offset of the centerline point nearest to `p`, searching near the
    /// previous station.
    fn project_near(&self, p: [f64; 2], hint: f64) -> (f64, f64) {
        let hint_segment = hint.max(0.0) as usize;
        let window = hint_segment.saturating_sub(8)..hint_segment + 40;
        self.road
            .project(&self.stations, [p[0] as f32, p[1] as f32], window)
            .map_or((hint, 0.0), |proj| (proj.station as f64, proj.lateral as f64))
    }

    /// Speed that lets a vehicle at `lateral` and `speed` reach every bend within `reach` metres
    /// (in direction `dir`) slowly enough for MAX_LATERAL_ACCEL, braking at PLAN_DECEL after a
    /// reaction time of SPEED_LAG.
    fn curve_speed(&self, station: f64, dir: f64, lateral: f64, speed: f64, reach: f64, step: f64) -> f64 {
        let mut limit = f64::INFINITY;
        let mut ahead = 0.0;
        while ahead <= reach {
            // The path's curvature at this offset, whichever way the vehicle drives it.
            let kappa = self.lane_curvature_at(station + dir * ahead, lateral).abs();
            if kappa > 1e-6 {
                let curve_speed = (MAX_LATERAL_ACCEL / kappa).sqrt();
                let braking = (ahead - SPEED_LAG * speed).max(0.0);
                limit = limit.min((curve_speed * curve_speed + 2.0 * PLAN_DECEL * braking).sqrt());
            }
            ahead += step;
        }
        limit
    }
}

/// Another vehicle: it keeps a fixed lateral offset (its lane centre, or the shoulder) and is
/// parametrised by the station of its footprint centre along the route.
#[derive(Clone, Debug)]
struct Agent {
    /// `AGENT_*`.
    kind: u8,
    lateral: f64,
    station: f64,
    speed: f64,
    cruise_speed: f64,
}

impl Agent {
    /// +1 along the route, −1 oncoming, 0 parked.
    fn direction(&self) -> f64 {
        match self.kind {
            AGENT_MOVING => 1.0,
            AGENT_ONCOMING => -1.0,
            _ => 0.0,
        }
    }
}

/// A lane change in progress: the lateral target moves from `from` to `to` along a smoothstep
/// over `length` metres of (rear-axle) station from `start`.
#[derive(Clone, Copy, Debug)]
struct LaneChange {
    from: f64,
    to: f64,
    start: f64,
    length: f64,
}

/// The ego car: rear-axle pose, speed and the bookkeeping of its controllers.
#[derive(Clone, Debug)]
struct Ego {
    x: f64,
    y: f64,
    /// Continuous (unwrapped) heading, so heading changes can be differenced directly.
    yaw: f64,
    speed: f64,
    accel: f64,
    lane: u32,
    station: f64,
    lateral: f64,
    change: Option<LaneChange>,
    cruise_speed: f64,
    next_cruise_change: f64,
    /// What happened, for the description.
    changed_lanes: bool,
    min_speed: f64,
}

impl Ego {
    /// Station of the footprint centre, comparable with agent stations.
    fn centre_station(&self) -> f64 {
        self.station + 0.5 * WHEELBASE
    }

    /// The lateral offset the ego's (rear-axle) path has at `station`.
    fn planned_lateral(&self, road: &Road, station: f64) -> f64 {
        match self.change {
            Some(c) => {
                let u = ((station - c.start) / c.length).clamp(0.0, 1.0);
                c.from + (c.to - c.from) * u * u * (3.0 - 2.0 * u)
            }
            None => road.lane_offset(self.lane) as f64,
        }
    }
}

/// The nearest vehicle ahead of the ego that its planned path would touch: (index, gap, speed).
fn ego_leader(ego: &Ego, agents: &[Agent], road: &Road) -> Option<(usize, f64, f64)> {
    let centre = ego.centre_station();
    agents
        .iter()
        .enumerate()
        .filter(|(_, a)| a.kind != AGENT_ONCOMING && a.station > centre)
        .filter(|(_, a)| {
            // Where the ego's front would meet the agent's rear, in rear-axle station.
            let meet = a.station - VEHICLE_LENGTH - 0.5 * WHEELBASE;
            (a.lateral - ego.planned_lateral(road, meet)).abs() < LATERAL_CLEARANCE
        })
        .map(|(i, a)| (i, a.station - centre - VEHICLE_LENGTH, a.speed))
        .min_by(|a, b| a.1.total_cmp(&b.1))
}

/// The nearest vehicle ahead of agent `i` in its direction at its lateral offset, the ego
/// included: (gap, speed).
fn agent_leader(i: usize, agents: &[Agent], ego: &Ego) -> Option<(f64, f64)> {
    let me = &agents[i];
    let dir = me.direction();
    let ego_vehicle = (ego.lateral, ego.centre_station(), ego.speed, 1.0);
    agents
        .iter()
        .enumerate()
        .filter(|(j, _)| *j != i)
        .map(|(_, a)| (a.lateral, a.station, a.speed, a.direction()))
        .chain(std::iter::once(ego_vehicle))
        .filter(|&(lateral, station, _, _)| {
            (lateral - me.lateral).abs() < LATERAL_CLEARANCE && dir * (station - me.station) > 0.0
        })
        .map(|(_, station, speed, other_dir)| (dir * (station - me.station) - VEHICLE_LENGTH, speed * other_dir * dir))
        .min_by(|a, b| a.0.total_cmp(&b.0))
}

fn wrap_angle(a: f64) -> f64 {
    let wrapped = (a + PI).rem_euclid(2.0 * PI) - PI;
    if wrapped <= -PI { wrapped + 2.0 * PI } else { wrapped }
}

/// Synthesises one clip. Same `cfg` and `seed` give a bit-identical clip; `cfg` should have
/// passed [`WorldConfig::validate`] (out-of-range rates are clamped, not rejected, here).
pub fn synth_clip(cfg: &WorldConfig, seed: u64, id: &str) -> Clip {
    let mut road_rng = Rng::derive(seed, "road", 0);
    let mut ego_rng = Rng::derive(seed, "ego", 0);
    let mut agent_rng = Rng::derive(seed, "agents", 0);
    let mut oncoming_rng = Rng::derive(seed, "oncoming", 0);
    let mut obstacle_rng = Rng::derive(seed, "obstacles", 0);

    let num_frames = cfg.num_frames();
    let steps_per_log = cfg.steps_per_log();
    let dt = 1.0 / (cfg.hz as f64 * steps_per_log as f64);
    // Simulating past the last frame lets the last frames' commands see a full horizon.
    let extra_logs = (COMMAND_HORIZON_S * cfg.hz as f64).ceil() as usize;
    let total_logs = num_frames + extra_logs;
    let drive_seconds = total_logs as f64 / cfg.hz as f64;
    let ahead_spawn_max = 70.0;
    let min_length = START_STATION + ahead_spawn_max + EGO_SPEED_RANGE.1 * drive_seconds + 60.0;
    let geometry = RoadGeometry::generate(cfg, &mut road_rng, min_length);
    let road = &geometry.road;

    let lane = ego_rng.below(road.num_lanes as u64) as u32;
    let lane_offset = road.lane_offset(lane) as f64;
    let lateral = lane_offset + ego_rng.range(-0.3, 0.3);
    let ([x, y], heading) = geometry.at(START_STATION, lateral);
    let cruise_speed = ego_rng.range(EGO_SPEED_RANGE.0, EGO_SPEED_RANGE.1);
    let speed = (cruise_speed + ego_rng.range(-1.0, 1.0)).clamp(EGO_SPEED_RANGE.0, EGO_SPEED_RANGE.1);
    let mut ego = Ego {
        x,
        y,
        yaw: heading + ego_rng.range(-0.04, 0.04),
        speed,
        accel: 0.0,
        lane,
        station: START_STATION,
        lateral,
        change: None,
        cruise_speed,
        next_cruise_change: ego_rng.range(3.0, 6.0),
        changed_lanes: false,
        min_speed: speed,
    };

    let mut agents = spawn_obstacle(cfg, &mut obstacle_rng, &geometry, &ego);
    agents.extend(spawn_agents(&mut agent_rng, cfg.max_agents, road, &ego, &agents));
    agents.extend(spawn_oncoming(&mut oncoming_rng, cfg.mix.max_oncoming_agents, road, &ego));
    // Report order: same direction, oncoming, parked.
    agents.sort_by_key(|a| a.kind);
    let camera = Camera::default();

    let mut frames = Vec::with_capacity(num_frames * cfg.height * cfg.width * 3);
    let mut poses = Vec::with_capacity(num_frames);
    let mut speeds = Vec::with_capacity(num_frames);
    let mut agent_boxes = Vec::with_capacity(num_frames * agents.len());
    let mut yaws = Vec::with_capacity(total_logs);
    let mut time = 0.0;
    for log in 0..total_logs {
        yaws.push(ego.yaw);
        if log < num_frames {
            let frame_agents: Vec<[f32; 5]> = agents
                .iter()
                .map(|a| {
                    let (p, h) = geometry.at(a.station, a.lateral);
                    let h = if a.kind == AGENT_ONCOMING { h + PI } else { h };
                    [p[0] as f32, p[1] as f32, wrap_angle(h) as f32, VEHICLE_LENGTH as f32, VEHICLE_WIDTH as f32]
                })
                .collect();
            let pose = [ego.x as f32, ego.y as f32, wrap_angle(ego.yaw) as f32];
            frames.extend(render_front(&camera, road, &frame_agents, pose, cfg.height, cfg.width));
            poses.push(pose);
            speeds.push(ego.speed as f32);
            agent_boxes.extend(frame_agents);
        }
        for _ in 0..steps_per_log {
            step_ego(&mut ego, &agents, &geometry, &mut ego_rng, time, dt);
            step_agents(&mut agents, &ego, &geometry, dt);
            time += dt;
        }
    }

    let commands = (0..num_frames)
        .map(|i| {
            let change = yaws[(i + extra_logs).min(total_logs - 1)] - yaws[i];
            if change > TURN_THRESHOLD {
                COMMAND_LEFT
            } else if change < -TURN_THRESHOLD {
                COMMAND_RIGHT
            } else {
                COMMAND_STRAIGHT
            }
        })
        .collect();

    let description = describe(&geometry, START_STATION, ego.station, &agents, &ego);
    Clip {
        id: id.to_string(),
        seed,
        hz: cfg.hz,
        height: cfg.height,
        width: cfg.width,
        frames,
        poses,
        speeds,
        commands,
        num_agents: agents.len(),
        agent_kinds: agents.iter().map(|a| a.kind).collect(),
        // The world's agents drive the whole clip, and its ego is the default car.
        agents_present: vec![true; agent_boxes.len()],
        ego: EgoBox::default(),
        agents: agent_boxes,
        road: geometry.road.clone(),
        description,
    }
}

/// At most one parked or broken-down vehicle ahead of the ego, on a straight stretch away from
/// junctions: in a lane (blocking it) or on the right shoulder.
fn spawn_obstacle(cfg: &WorldConfig, rng: &mut Rng, geometry: &RoadGeometry, ego: &Ego) -> Vec<Agent> {
    if rng.uniform() >= cfg.mix.obstacle_prob as f64 {
        return Vec::new();
    }
    let road = &geometry.road;
    let in_lane = rng.uniform() < cfg.mix.obstacle_in_lane_prob as f64;
    let lateral = if in_lane {
        road.lane_offset(rng.below(road.num_lanes as u64) as u32) as f64
    } else {
        -(road.half_width() as f64) - SHOULDER_OFFSET
    };
    for _attempt in 0..30 {
        let station = ego.centre_station() + rng.range(45.0, 110.0);
        let straight = (-30..=15).all(|d| geometry.curvature_at(station + d as f64).abs() < 1e-9);
        let clear_of_junctions = road.junctions.iter().all(|j| (j.station as f64 - station).abs() > 30.0);
        if straight && clear_of_junctions {
            return vec![Agent { kind: AGENT_PARKED, lateral, station, speed: 0.0, cruise_speed: 0.0 }];
        }
    }
    Vec::new()
}

fn spawn_agents(rng: &mut Rng, max_agents: usize, road: &Road, ego: &Ego, parked: &[Agent]) -> Vec<Agent> {
    let wanted = rng.below(max_agents as u64 + 1) as usize;
    let mut agents: Vec<Agent> = Vec::with_capacity(wanted);
    let ego_station = ego.centre_station();
    for _ in 0..wanted {
        // Most agents start ahead so the front camera sees them; a few start behind and may
        // overtake in another lane.
        for _attempt in 0..8 {
            let ahead = rng.uniform() < 0.75;
            let offset = if ahead { rng.range(18.0, 70.0) } else { rng.range(-35.0, -15.0) };
            let station = ego_station + offset;
            let lateral = road.lane_offset(rng.below(road.num_lanes as u64) as u32) as f64;
            let cruise_speed = rng.range(5.0, 13.0);
            let clear = |l: f64, s: f64| (l - lateral).abs() >= LATERAL_CLEARANCE || (s - station).abs() >= 18.0;
            if clear(ego.lateral, ego_station) && agents.iter().chain(parked).all(|a| clear(a.lateral, a.station)) {
                agents.push(Agent { kind: AGENT_MOVING, lateral, station, speed: cruise_speed, cruise_speed });
                break;
            }
        }
    }
    agents
}

/// Vehicles in the oncoming lanes, mostly ahead so they meet and pass the ego.
fn spawn_oncoming(rng: &mut Rng, max_agents: usize, road: &Road, ego: &Ego) -> Vec<Agent> {
    if road.oncoming_lanes == 0 {
        return Vec::new();
    }
    let wanted = rng.below(max_agents as u64 + 1) as usize;
    let mut agents: Vec<Agent> = Vec::with_capacity(wanted);
    for _ in 0..wanted {
        for _attempt in 0..8 {
            let station = ego.centre_station() + rng.range(15.0, 160.0);
            let lateral = road.oncoming_lane_offset(rng.below(road.oncoming_lanes as u64) as u32) as f64;
            let cruise_speed = rng.range(6.0, 13.0);
            if agents.iter().all(|a| (a.lateral - lateral).abs() > 0.1 || (a.station - station).abs() >= 20.0) {
                agents.push(Agent { kind: AGENT_ONCOMING, lateral, station, speed: cruise_speed, cruise_speed });
                break;
            }
        }
    }
    agents
}

/// Start a lane change when the ego's leader is stopped (a parked car, or a queue behind one)
/// within reach, the route is straight for the whole manoeuvre, and an adjacent lane is free.
fn maybe_change_lane(ego: &mut Ego, agents: &[Agent], geometry: &RoadGeometry) {
    let road = &geometry.road;
    let Some((i, gap, _)) = ego_leader(ego, agents, road) else { return };
    let stopped = agents[i].kind == AGENT_PARKED || agents[i].speed < 1.0;
    let length = (3.5 * ego.speed).clamp(12.0, 50.0);
    // The path must be a full lane over by the time it reaches the stopped car (smoothstep ≥ 0.7).
    if !stopped || gap > 80.0 || gap < 0.75 * length {
        return;
    }
    let straight =
        (0..=(length + 15.0) as i64).step_by(3).all(|d| geometry.curvature_at(ego.station + d as f64) == 0.0);
    if !straight {
        return;
    }
    let centre = ego.centre_station();
    let mut targets = Vec::new();
    if ego.lane + 1 < road.num_lanes {
        targets.push(ego.lane + 1);
    }
    if ego.lane > 0 {
        targets.push(ego.lane - 1);
    }
    for target in targets {
        let offset = road.lane_offset(target) as f64;
        let free = agents.iter().filter(|a| a.kind != AGENT_ONCOMING).all(|a| {
            (a.lateral - offset).abs() >= LATERAL_CLEARANCE || !(-30.0..=length + 40.0).contains(&(a.station - centre))
        });
        if free {
            ego.change = Some(LaneChange {
                from: ego.planned_lateral(road, ego.station),
                to: offset,
                start: ego.station,
                length,
            });
            ego.lane = target;
            ego.changed_lanes = true;
            return;
        }
    }
}

fn step_ego(ego: &mut Ego, agents: &[Agent], geometry: &RoadGeometry, rng: &mut Rng, time: f64, dt: f64) {
    let road = &geometry.road;
    if time >= ego.next_cruise_change {
        ego.cruise_speed = rng.range(EGO_SPEED_RANGE.0, EGO_SPEED_RANGE.1);
        ego.next_cruise_change = time + rng.range(3.0, 6.0);
    }
    if let Some(change) = ego.change
        && ego.station > change.start + change.length
    {
        ego.change = None;
    }
    if ego.change.is_none() {
        maybe_change_lane(ego, agents, geometry);
    }
    // Slow for curves early enough that PLAN_DECEL suffices (a P law on the speed), and follow
    // the leader by IDM; the lower acceleration wins.
    let lateral = ego.planned_lateral(road, ego.station);
    let curve_target = ego.cruise_speed.min(geometry.curve_speed(ego.station, 1.0, lateral, ego.speed, 100.0, 2.0));
    let following = match ego_leader(ego, agents, road) {
        Some((i, gap, leader_speed)) => {
            let idm = if agents[i].kind == AGENT_PARKED { Idm::EGO_OBSTACLE } else { Idm::EGO };
            idm.accel(ego.speed, ego.cruise_speed, Some((gap, leader_speed)))
        }
        // On a free road the P law alone sets the pace (IDM's free term would only add a lag).
        None => f64::INFINITY,
    };
    // The P law brakes at most as hard as it accelerates: harder braking is IDM's, for leaders.
    let wanted = following.min((SPEED_GAIN * (curve_target - ego.speed)).clamp(-SPEED_ACCEL, SPEED_ACCEL));
    // Jerk-limited, except that a hard IDM brake behind a leader is granted at once.
    let emergency = following < ego.accel - 2.0 && following < -Idm::EGO.comfort_decel;
    let jerk = if emergency { EMERGENCY_JERK } else { MAX_JERK };
    let accel = wanted.clamp(ego.accel - jerk * dt, ego.accel + jerk * dt).clamp(-MAX_BRAKE, MAX_ACCEL);
    let new_speed = (ego.speed + accel * dt).max(0.0);
    ego.accel = (new_speed - ego.speed) / dt;
    ego.speed = new_speed;

    // Pure pursuit on the planned path; a short lookahead keeps corner cutting well inside the lane.
    let lookahead = (0.4 * ego.speed).clamp(3.0, 6.0);
    let target_station = ego.station + lookahead;
    let (target_point, _) = geometry.at(target_station, ego.planned_lateral(road, target_station));
    let (dx, dy) = (target_point[0] - ego.x, target_point[1] - ego.y);
    let alpha = dy.atan2(dx) - ego.yaw;
    let distance = (dx * dx + dy * dy).sqrt().max(1.0);
    let steer = (2.0 * WHEELBASE * alpha.sin() / distance).atan().clamp(-0.6, 0.6);

    ego.x += ego.speed * ego.yaw.cos() * dt;
    ego.y += ego.speed * ego.yaw.sin() * dt;
    ego.yaw += ego.speed / WHEELBASE * steer.tan() * dt;
    (ego.station, ego.lateral) = geometry.project_near([ego.x, ego.y], ego.station);
    ego.min_speed = ego.min_speed.min(ego.speed);
}

fn step_agents(agents: &mut [Agent], ego: &Ego, geometry: &RoadGeometry, dt: f64) {
    for i in 0..agents.len() {
        let Agent { kind, lateral, station, speed, cruise_speed } = agents[i].clone();
        if kind == AGENT_PARKED {
            continue;
        }
        let dir = agents[i].direction();
        let curve_target = cruise_speed.min(geometry.curve_speed(station, dir, lateral, 0.0, 50.0, 4.0));
        let lead = agent_leader(i, agents, ego);
        let accel = Idm::AGENT.accel(speed, cruise_speed, lead).min(curve_target - speed);
        let new_speed = (speed + accel.clamp(-AGENT_MAX_BRAKE, Idm::AGENT.max_accel) * dt).max(0.0);
        let mut moved = new_speed * dt;
        // A leader that brakes harder than IDM assumed (or a lane-changing ego) must still never
        // be rear-ended.
        if let Some((gap, _)) = lead {
            moved = moved.min((gap - 1.0).max(0.0));
        }
        agents[i].speed = moved / dt;
        agents[i].station = station + dir * moved;
    }
}

fn count_word(n: u32) -> String {
    match n {
        1 => "one".into(),
        2 => "two".into(),
        3 => "three".into(),
        n => n.to_string(),
    }
}

/// One sentence: the road, its bends and junctions between `start` and `end` (the stations the
/// ego drives), the parked car and what the ego did about it, the traffic.
fn describe(geometry: &RoadGeometry, start: f64, end: f64, agents: &[Agent], ego: &Ego) -> String {
    let road = &geometry.road;
    let lanes = match road.num_lanes {
        1 => "single-lane".to_string(),
        n => format!("{}-lane", count_word(n)),
    };
    let oncoming = match road.oncoming_lanes {
        0 => String::new(),
        1 => " with one oncoming lane".to_string(),
        n => format!(" with {} oncoming lanes", count_word(n)),
    };
    let mut turns: Vec<&str> = Vec::new();
    let mut segment_start = 0.0;
    for segment in &geometry.segments {
        let segment_end = segment_start + segment.length;
        if segment_end > start && segment_start < end && segment.junction.is_none() && segment.curvature_start != 0.0 {
            let turn = if segment.curvature_start > 0.0 { "left" } else { "right" };
            if turns.last() != Some(&turn) {
                turns.push(turn);
            }
        }
        segment_start = segment_end;
    }
    let road_kind =
        if road.oncoming_lanes == 0 { format!("one-way {lanes} road") } else { format!("{lanes} road{oncoming}") };
    let mut parts = vec![match turns.as_slice() {
        [] => format!("straight {road_kind}"),
        [one] => format!("{road_kind} curving {one}"),
        [first, second, ..] => format!("{road_kind} curving {first} then {second}"),
    }];
    // A junction counts once the ego is into its turn (or at the crossroads' near edge).
    let reached = |j: &&Junction| (start..end + JUNCTION_REACHED).contains(&(j.station as f64));
    // Consecutive crossroads are counted ("going straight over two crossroads").
    let mut crossings = 0;
    for junction in road.junctions.iter().filter(reached) {
        match junction.turn {
            COMMAND_LEFT => parts.push("turning left at a junction".to_string()),
            COMMAND_RIGHT => parts.push("turning right at a junction".to_string()),
            _ => {
                crossings += 1;
                if crossings > 1 {
                    parts.pop(); // the previous crossroads phrase
                }
                parts.push(match crossings {
                    1 => "going straight over a crossroads".to_string(),
                    n => format!("going straight over {} crossroads", count_word(n)),
                });
                continue;
            }
        }
        crossings = 0;
    }
    if let Some(parked) = agents.iter().find(|a| a.kind == AGENT_PARKED) {
        let on_shoulder = parked.lateral < -(road.half_width() as f64);
        parts.push(if on_shoulder {
            "a car parked on the shoulder".to_string()
        } else if ego.changed_lanes {
            "changing lanes around a broken-down car".to_string()
        } else if ego.min_speed < 0.5 {
            "stopping behind a broken-down car".to_string()
        } else {
            "a broken-down car in another lane".to_string()
        });
    }
    let moving = agents.iter().filter(|a| a.kind == AGENT_MOVING).count();
    let traffic = match moving {
        0 => "no other traffic",
        1 | 2 => "light traffic",
        _ => "moderate traffic",
    };
    let oncoming_traffic = agents.iter().any(|a| a.kind == AGENT_ONCOMING);
    parts.push(match (moving, oncoming_traffic) {
        (0, true) => "only oncoming traffic".to_string(),
        (_, true) => format!("{traffic} and oncoming traffic"),
        _ => traffic.to_string(),
    });
    parts.join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::clip::{AGENT_ONCOMING, AGENT_PARKED};

    fn cfg() -> WorldConfig {
        WorldConfig::default()
    }

    #[test]
    fn same_seed_gives_identical_clip_and_different_seed_differs() {
        let a = synth_clip(&cfg(), 11, "a");
        let b = synth_clip(&cfg(), 11, "a");
        assert_eq!(a, b);
        let c = synth_clip(&cfg(), 12, "a");
        assert_ne!(a, c);
        assert_ne!(a.frames, c.frames);
    }

    #[test]
    fn clip_has_expected_shapes_and_validates() {
        let clip = synth_clip(&cfg(), 3, "x");
        assert_eq!(clip.num_frames(), 25);
        assert_eq!(clip.frame(0).len(), 32 * 64 * 3);
        clip.validate("synth").unwrap();
        assert!(!clip.description.is_empty());
        let back = Clip::from_safetensors(&clip.to_safetensors().unwrap(), "mem").unwrap();
        assert_eq!(back, clip);
    }

    #[test]
    fn ego_stays_in_its_lane_with_bounded_speed_and_accel() {
        for seed in 0..20 {
            let clip = synth_clip(&cfg(), seed, "x");
            let road = &clip.road;
            let stations = road.stations();
            for (i, pose) in clip.poses.iter().enumerate() {
                let proj = road.project(&stations, [pose[0], pose[1]], 0..usize::MAX).unwrap();
                assert!(
                    proj.lateral.abs() < road.half_width() - 0.5 * VEHICLE_WIDTH as f32,
                    "seed {seed} frame {i}: lateral {} off a road of half-width {}",
                    proj.lateral,
                    road.half_width()
                );
                if !clip.description.contains("changing lanes") {
                    let lane_error = (0..road.num_lanes)
                        .map(|l| (proj.lateral - road.lane_offset(l)).abs())
                        .fold(f32::MAX, f32::min);
                    assert!(lane_error < 0.8, "seed {seed} frame {i}: {lane_error} m off lane centre");
                }
            }
            let accels: Vec<f32> = clip.speeds.windows(2).map(|pair| (pair[1] - pair[0]) * clip.hz).collect();
            for (pair, accel) in clip.speeds.windows(2).zip(&accels) {
                assert!((0.0..=14.0 + 1e-4).contains(&pair[1]), "seed {seed}: speed {}", pair[1]);
                assert!(
                    (-MAX_BRAKE as f32 - 1e-3..=MAX_ACCEL as f32 + 1e-3).contains(accel),
                    "seed {seed}: accel {accel}"
                );
            }
            // Jerk between the 2 Hz means; the 10 Hz bound is MAX_JERK outside emergencies.
            for pair in accels.windows(2) {
                let jerk = (pair[1] - pair[0]) * clip.hz;
                assert!(jerk.abs() <= EMERGENCY_JERK as f32 + 1e-3, "seed {seed}: jerk {jerk}");
            }
        }
    }

    #[test]
    fn logged_poses_move_consistently_with_speeds() {
        for seed in 0..20 {
            let clip = synth_clip(&cfg(), seed, "x");
            let dt = 1.0 / clip.hz;
            for i in 1..clip.num_frames() {
                let (a, b) = (clip.poses[i - 1], clip.poses[i]);
                let moved = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
                // Arc length from the speeds, as the chord of an arc turning by the logged yaw
                // change (junction turns are tight enough for the difference to matter).
                let arc = 0.5 * (clip.speeds[i - 1] + clip.speeds[i]) * dt;
                let half_turn = 0.5 * wrap_angle((b[2] - a[2]) as f64) as f32;
                let expected = if half_turn.abs() > 1e-6 { arc * half_turn.sin() / half_turn } else { arc };
                assert!((moved - expected).abs() < 0.1, "seed {seed} frame {i}: moved {moved}, expected {expected}");
            }
        }
    }

    #[test]
    fn commands_follow_the_heading_change_ahead() {
        let mut seen = [0usize; 3];
        for seed in 0..30 {
            let clip = synth_clip(&cfg(), seed, "x");
            let horizon = (COMMAND_HORIZON_S as f32 * clip.hz) as usize;
            for i in 0..clip.num_frames() - horizon {
                // Logged yaws are wrapped, so sum wrapped per-frame differences.
                let change: f64 =
                    (i..i + horizon).map(|j| wrap_angle((clip.poses[j + 1][2] - clip.poses[j][2]) as f64)).sum();
                let expected = if change > TURN_THRESHOLD + 0.01 {
                    Some(COMMAND_LEFT)
                } else if change < -TURN_THRESHOLD - 0.01 {
                    Some(COMMAND_RIGHT)
                } else if change.abs() < TURN_THRESHOLD - 0.01 {
                    Some(COMMAND_STRAIGHT)
                } else {
                    None
                };
                if let Some(expected) = expected {
                    assert_eq!(clip.commands[i], expected, "seed {seed} frame {i}: change {change}");
                }
                seen[clip.commands[i] as usize] += 1;
            }
        }
        assert!(seen.iter().all(|&n| n > 0), "every command should occur: {seen:?}");
    }

    #[test]
    fn left_curve_ahead_gives_left_commands_before_it() {
        // Find a clip whose road bends left while the ego drives it, and check LEFT appears
        // before the ego is through the bend.
        let clip = (0..100)
            .map(|seed| synth_clip(&cfg(), seed, "x"))
            .find(|c| {
                let d = &c.description;
                d.contains("curving left")
                    && !d.contains("then")
                    && !d.contains("junction")
                    && !d.contains("crossroads")
            })
            .expect("some seed curves left");
        let first_left = clip.commands.iter().position(|&c| c == COMMAND_LEFT);
        assert!(first_left.is_some(), "{}: {:?}", clip.description, clip.commands);
        assert!(!clip.commands.contains(&COMMAND_RIGHT), "{:?}", clip.commands);
    }

    #[test]
    fn agents_are_sometimes_in_front_of_the_camera() {
        let mut visible = 0;
        for seed in 0..20 {
            let clip = synth_clip(&cfg(), seed, "x");
            for i in 0..clip.num_frames() {
                let [x, y, yaw] = clip.poses[i];
                for agent in clip.frame_agents(i) {
                    let (dx, dy) = (agent[0] - x, agent[1] - y);
                    let forward = dx * yaw.cos() + dy * yaw.sin();
                    let left = -dx * yaw.sin() + dy * yaw.cos();
                    if forward > 3.0 && forward < 60.0 && left.abs() < forward {
                        visible += 1;
                    }
                }
            }
        }
        assert!(visible > 50, "only {visible} agent sightings");
    }

    #[test]
    fn agents_keep_their_distance() {
        for seed in 0..20 {
            let clip = synth_clip(&cfg(), seed, "x");
            for i in 0..clip.num_frames() {
                let boxes = clip.frame_agents(i);
                let [x, y, _] = clip.poses[i];
                for (k, a) in boxes.iter().enumerate() {
                    let ego_gap = ((a[0] - x).powi(2) + (a[1] - y).powi(2)).sqrt();
                    assert!(ego_gap > 2.0, "seed {seed} frame {i}: agent {k} inside ego");
                    for b in &boxes[k + 1..] {
                        let d = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
                        assert!(d > 2.0, "seed {seed} frame {i}: agents overlap");
                    }
                }
            }
        }
    }

    #[test]
    fn config_validation_names_the_field() {
        let bad = WorldConfig { sim_hz: 3.0, ..WorldConfig::default() };
        let err = bad.validate("data.world").unwrap_err().to_string();
        assert!(err.contains("data.world.sim_hz"), "{err}");
        WorldConfig::default().validate("data.world").unwrap();
        let mix = WorldMix::default;
        for (mix, name) in [
            (WorldMix { junction_prob: 1.5, ..mix() }, "junction_prob"),
            (WorldMix { turn_prob: -0.1, ..mix() }, "turn_prob"),
            (WorldMix { oncoming_prob: f32::NAN, ..mix() }, "oncoming_prob"),
            (WorldMix { obstacle_prob: 2.0, ..mix() }, "obstacle_prob"),
            (WorldMix { obstacle_in_lane_prob: 2.0, ..mix() }, "obstacle_in_lane_prob"),
            (WorldMix { max_oncoming_lanes: 0, ..mix() }, "max_oncoming_lanes"),
        ] {
            let bad = WorldConfig { mix, ..cfg() };
            let err = bad.validate("data.world").unwrap_err().to_string();
            assert!(err.contains(&format!("data.world.{name}")), "{err}");
        }
    }

    /// Simulates a follower at `speed` behind a leader `gap` ahead that stands still, by IDM at
    /// 10 Hz; returns (final speed, smallest gap, final gap).
    fn idm_approach(idm: Idm, speed: f64, gap: f64) -> (f64, f64, f64) {
        let (mut v, mut s, mut min_gap) = (speed, gap, gap);
        for _ in 0..600 {
            let a = idm.accel(v, 14.0, Some((s, 0.0)));
            let next = (v + a * 0.1).max(0.0);
            s -= 0.5 * (v + next) * 0.1;
            v = next;
            min_gap = min_gap.min(s);
        }
        (v, min_gap, s)
    }

    #[test]
    fn idm_accelerates_towards_the_desired_speed_on_a_free_road() {
        let idm = Idm::AGENT;
        assert!((idm.accel(0.0, 10.0, None) - idm.max_accel).abs() < 1e-12);
        assert!(idm.accel(9.0, 10.0, None) > 0.0 && idm.accel(9.0, 10.0, None) < idm.accel(5.0, 10.0, None));
        assert!(idm.accel(10.0, 10.0, None).abs() < 1e-12 && idm.accel(11.0, 10.0, None) < 0.0);
        let mut v = 0.0;
        for _ in 0..600 {
            v += idm.accel(v, 10.0, None) * 0.1;
        }
        assert!((v - 10.0).abs() < 0.05, "{v}");
        // A leader far ahead hardly matters.
        assert!((idm.accel(5.0, 10.0, Some((500.0, 5.0))) - idm.accel(5.0, 10.0, None)).abs() < 0.01);
    }

    #[test]
    fn idm_stops_behind_a_stopped_leader_without_touching_it() {
        for idm in [Idm::AGENT, Idm::EGO, Idm::EGO_OBSTACLE] {
            for (speed, gap) in [(14.0, 120.0), (10.0, 60.0), (5.0, 25.0), (0.0, 30.0)] {
                let (v, min_gap, end) = idm_approach(idm, speed, gap);
                assert!(v < 0.05, "{idm:?} from {speed} m/s at {gap} m: still {v} m/s");
                assert!(min_gap > 0.5 * idm.min_gap, "{idm:?} from {speed} m/s at {gap} m: gap {min_gap}");
                assert!(end < idm.min_gap + 0.5, "{idm:?} from {speed} m/s at {gap} m: stopped {end} m back");
            }
        }
    }

    fn footprint(p: [f32; 5]) -> ([f64; 3], crate::sim::pdms::Footprint) {
        (
            [p[0] as f64, p[1] as f64, p[2] as f64],
            crate::sim::pdms::Footprint { length: p[3] as f64, width: p[4] as f64 },
        )
    }

    #[test]
    fn the_ego_never_touches_another_vehicle() {
        for seed in 0..120 {
            let clip = synth_clip(&cfg(), seed, "x");
            for i in 0..clip.num_frames() {
                let [x, y, yaw] = clip.poses[i];
                // The footprint centre is half a wheelbase ahead of the rear axle.
                let half = 0.5 * WHEELBASE as f32;
                let ego = footprint([
                    x + half * yaw.cos(),
                    y + half * yaw.sin(),
                    yaw,
                    VEHICLE_LENGTH as f32,
                    VEHICLE_WIDTH as f32,
                ]);
                for (k, agent) in clip.frame_agents(i).iter().enumerate() {
                    let other = footprint(*agent);
                    assert!(
                        !crate::sim::pdms::boxes_overlap(ego.0, ego.1, other.0, other.1),
                        "seed {seed} frame {i}: ego touches agent {k} ({}): {}",
                        clip.agent_kinds[k],
                        clip.description
                    );
                }
            }
        }
    }

    #[test]
    fn the_default_mix_has_junction_turns_oncoming_traffic_and_obstacles() {
        let (mut turns, mut crossings, mut oncoming, mut obstacles, mut passes) = (0, 0, 0, 0, 0);
        let n = 40usize;
        for seed in 0..n as u64 {
            let clip = synth_clip(&cfg(), seed, "x");
            let d = &clip.description;
            turns += (d.contains("turning left") || d.contains("turning right")) as usize;
            crossings += d.contains("crossroads") as usize;
            oncoming += clip.agent_kinds.contains(&AGENT_ONCOMING) as usize;
            obstacles += clip.agent_kinds.contains(&AGENT_PARKED) as usize;
            passes += d.contains("changing lanes") as usize;
            assert_eq!(clip.road.oncoming_lanes > 0, d.contains("oncoming lane"), "{d}");
            let parts: Vec<&str> = d.split(", ").collect();
            assert!(parts.iter().enumerate().all(|(i, p)| !parts[..i].contains(p)), "repeats: {d}");
        }
        for (what, count) in
            [("turns", turns), ("crossings", crossings), ("oncoming", oncoming), ("obstacles", obstacles)]
        {
            assert!(count >= n / 8 && count < n, "{what}: {count} of {n} clips");
        }
        assert!(passes > 0, "no clip passes an obstacle");
    }

    #[test]
    fn a_right_turn_at_a_junction_gives_right_commands_before_it() {
        let mut checked = 0;
        for seed in 0..200 {
            let clip = synth_clip(&cfg(), seed, "x");
            let road = &clip.road;
            let stations = road.stations();
            let along =
                |i: usize| road.project(&stations, [clip.poses[i][0], clip.poses[i][1]], 0..usize::MAX).unwrap();
            for junction in road.junctions.iter().filter(|j| j.turn == COMMAND_RIGHT) {
                // The last frame before the ego reaches the turn's middle, which it reaches within
                // the clip, with no other junction turn near: half the turn (π/4) is still ahead
                // within the command horizon (commands see past the clip's end).
                let Some(before) = (0..clip.num_frames()).rev().find(|&i| along(i).station < junction.station) else {
                    continue;
                };
                let near_turn = |j: &&Junction| {
                    *j != junction && j.turn != COMMAND_STRAIGHT && (j.station - junction.station).abs() < 80.0
                };
                if before + 1 >= clip.num_frames() || before == 0 || road.junctions.iter().any(|j| near_turn(&j)) {
                    continue;
                }
                assert_eq!(clip.commands[before], COMMAND_RIGHT, "seed {seed}: {:?}", clip.commands);
                checked += 1;
            }
        }
        assert!(checked >= 3, "only {checked} right turns checked");
    }

    #[test]
    fn vehicles_behind_a_blocking_obstacle_stop_or_go_around_it() {
        let mut stopped_agents = 0;
        let mut ego_stops_or_passes = 0;
        for seed in 0..120 {
            let clip = synth_clip(&cfg(), seed, "x");
            let Some(parked) = clip.agent_kinds.iter().position(|&k| k == AGENT_PARKED) else { continue };
            let road = &clip.road;
            let stations = road.stations();
            let obstacle = clip.frame_agents(0)[parked];
            let at = road.project(&stations, [obstacle[0], obstacle[1]], 0..usize::MAX).unwrap();
            if at.lateral < -road.half_width() {
                continue; // on the shoulder
            }
            // Same-direction agents behind it in its lane end the clip (nearly) stopped behind it.
            for a in 0..clip.num_agents {
                if clip.agent_kinds[a] != AGENT_MOVING {
                    continue;
                }
                let first = clip.frame_agents(0)[a];
                let start = road.project(&stations, [first[0], first[1]], 0..usize::MAX).unwrap();
                if (start.lateral - at.lateral).abs() > 0.5 || start.station > at.station {
                    continue;
                }
                let last = clip.num_frames() - 1;
                let (p, q) = (clip.frame_agents(last - 1)[a], clip.frame_agents(last)[a]);
                let end = road.project(&stations, [q[0], q[1]], 0..usize::MAX).unwrap();
                assert!(end.station < at.station - 4.0, "seed {seed}: agent {a} went through the obstacle");
                let speed = ((q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2)).sqrt() * clip.hz;
                // The first in the queue stops about IDM's s0 = 2 m behind the obstacle.
                if end.station > at.station - VEHICLE_LENGTH as f32 - 3.5 {
                    assert!(speed < 2.0, "seed {seed}: agent {a} at {speed} m/s just behind the obstacle");
                    stopped_agents += 1;
                }
            }
            let d = &clip.description;
            ego_stops_or_passes += (d.contains("changing lanes") || d.contains("stopping behind")) as usize;
        }
        assert!(stopped_agents > 0 && ego_stops_or_passes > 0, "{stopped_agents} {ego_stops_or_passes}");
    }

    #[test]
    fn oncoming_vehicles_drive_the_other_way_in_their_lanes() {
        let mut seen = 0;
        for seed in 0..40 {
            let clip = synth_clip(&cfg(), seed, "x");
            let road = &clip.road;
            let stations = road.stations();
            for a in (0..clip.num_agents).filter(|&a| clip.agent_kinds[a] == AGENT_ONCOMING) {
                let (p, q) = (clip.frame_agents(0)[a], clip.frame_agents(1)[a]);
                let (s0, s1) = (
                    road.project(&stations, [p[0], p[1]], 0..usize::MAX).unwrap(),
                    road.project(&stations, [q[0], q[1]], 0..usize::MAX).unwrap(),
                );
                assert!(s0.lateral > road.half_width() && s0.lateral < road.left_extent(), "seed {seed}");
                assert!(s1.station <= s0.station, "seed {seed}: oncoming agent {a} drives with the ego");
                seen += 1;
            }
        }
        assert!(seen > 5, "{seen}");
    }
}
