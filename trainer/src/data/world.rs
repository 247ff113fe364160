//! Procedural driving world v1: a random multi-lane road, an ego car driven by a kinematic
//! bicycle model with pure-pursuit lane keeping, and a few lane-following vehicles, logged at a
//! low rate into a [`Clip`] with front-camera frames.
//!
//! It exists so the whole pipeline (tokenizer, model, scorer) can be trained and tested without
//! an external simulator; a real exporter writes the same raw-clip format instead.

use std::f64::consts::PI;

use serde::{Deserialize, Serialize};

use super::camera::{Camera, render_front};
use super::clip::{COMMAND_LEFT, COMMAND_RIGHT, COMMAND_STRAIGHT, Clip, Road};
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
/// Heading change over the command horizon that counts as a turn (rad).
pub const TURN_THRESHOLD: f64 = 0.35;
/// How far ahead the command looks (s).
pub const COMMAND_HORIZON_S: f64 = 4.0;

/// Bumper-to-bumper distance a follower keeps behind its leader.
const MIN_GAP: f64 = 8.0;
/// Lateral acceleration the ego accepts in curves; sets the curve speed limit.
const MAX_LATERAL_ACCEL: f64 = 2.5;
/// Deceleration used when planning for curves and leaders, below MAX_ACCEL so plans are feasible.
const PLAN_DECEL: f64 = 1.5;
/// Road behind the ego's start, so agents can spawn behind it.
const START_STATION: f64 = 40.0;
/// Integration step for the centerline (m); samples are taken every metre.
const ROAD_SUBSTEP: f64 = 0.05;

/// Size, length and rates of synthesised clips.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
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
    /// Upper bound on other vehicles in a clip.
    pub max_agents: usize,
}

impl Default for WorldConfig {
    fn default() -> Self {
        WorldConfig { height: 32, width: 64, seconds: 12.0, hz: 2.0, sim_hz: 10.0, max_agents: 4 }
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
        Ok(())
    }

    /// Number of logged frames in a clip.
    pub fn num_frames(&self) -> usize {
        (self.seconds as f64 * self.hz as f64 + 1e-6).floor() as usize + 1
    }

    fn steps_per_log(&self) -> usize {
        ((self.sim_hz / self.hz).round() as usize).max(1)
    }
}

/// One piece of the generated road.
#[derive(Clone, Copy, Debug)]
struct Segment {
    length: f64,
    /// Signed curvature (1/m), positive turning left.
    curvature: f64,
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
    fn generate(rng: &mut Rng, min_length: f64) -> RoadGeometry {
        let num_lanes = 2 + rng.below(2) as u32;
        let start_heading = rng.range(-PI, PI);
        // The first piece is straight and covers the spawn area, so every clip starts calm.
        let mut segments = vec![Segment { length: START_STATION + rng.range(10.0, 40.0), curvature: 0.0 }];
        let mut total = segments[0].length;
        let mut net_turn = 0.0;
        while total < min_length {
            let segment = if rng.uniform() < 0.4 {
                Segment { length: rng.range(20.0, 60.0), curvature: 0.0 }
            } else {
                let radius = rng.range(25.0, 80.0);
                let angle = rng.range(30.0, 90.0).to_radians();
                let mut sign = if rng.uniform() < 0.5 { 1.0 } else { -1.0 };
                // Capping the accumulated turn keeps the road from spiralling back onto itself,
                // which would confuse nearest-segment projection.
                if (net_turn + sign * angle).abs() > 2.1 {
                    sign = -sign;
                }
                net_turn += sign * angle;
                Segment { length: radius * angle, curvature: sign / radius }
            };
            total += segment.length;
            segments.push(segment);
        }

        let samples = total.floor() as usize + 1;
        let substeps_per_sample = (1.0 / ROAD_SUBSTEP).round() as usize;
        let (mut x, mut y, mut heading) = (0.0f64, 0.0f64, start_heading);
        let mut points = Vec::with_capacity(samples);
        let mut headings = Vec::with_capacity(samples);
        let mut curvatures = Vec::with_capacity(samples);
        let mut segment_index = 0;
        let mut segment_end = segments[0].length;
        let mut s = 0.0;
        for sample in 0..samples {
            if sample > 0 {
                for _ in 0..substeps_per_sample {
                    let mid = s + 0.5 * ROAD_SUBSTEP;
                    while mid > segment_end && segment_index + 1 < segments.len() {
                        segment_index += 1;
                        segment_end += segments[segment_index].length;
                    }
                    let dh = segments[segment_index].curvature * ROAD_SUBSTEP;
                    let mid_heading = heading + 0.5 * dh;
                    x += ROAD_SUBSTEP * mid_heading.cos();
                    y += ROAD_SUBSTEP * mid_heading.sin();
                    heading += dh;
                    s += ROAD_SUBSTEP;
                }
            }
            points.push([x, y]);
            headings.push(heading);
            curvatures.push(segments[segment_index].curvature);
        }
        let road = Road {
            centerline: points.iter().map(|p| [p[0] as f32, p[1] as f32]).collect(),
            lane_width: LANE_WIDTH as f32,
            num_lanes,
        };
        let stations = road.stations();
        RoadGeometry { points, headings, curvatures, segments, road, stations }
    }

    fn length(&self) -> f64 {
        (self.points.len() - 1) as f64
    }

    /// Point, heading and curvature at arc length `s` (clamped to the road), offset `lateral`
    /// to the left.
    fn at(&self, s: f64, lateral: f64) -> ([f64; 2], f64) {
        let s = s.clamp(0.0, self.length());
        let i = (s.floor() as usize).min(self.points.len() - 2);
        let f = s - i as f64;
        let (a, b) = (self.points[i], self.points[i + 1]);
        let heading = self.headings[i] + f * (self.headings[i + 1] - self.headings[i]);
        let x = a[0] + f * (b[0] - a[0]) - lateral * heading.sin();
        let y = a[1] + f * (b[1] - a[1]) + lateral * heading.cos();
        ([x, y], heading)
    }

    fn curvature_at(&self, s: f64) -> f64 {
        let i = (s.clamp(0.0, self.length()).round() as usize).min(self.points.len() - 1);
        self.curvatures[i]
    }

    /// Arc length of the centerline point nearest to `p`, searching near the previous answer.
    fn station_near(&self, p: [f64; 2], hint: f64) -> f64 {
        let hint_segment = hint.max(0.0) as usize;
        let window = hint_segment.saturating_sub(8)..hint_segment + 40;
        self.road.project(&self.stations, [p[0] as f32, p[1] as f32], window).map_or(hint, |proj| proj.station as f64)
    }
}

/// A vehicle that follows its lane exactly, parametrised by station along the road.
#[derive(Clone, Debug)]
struct Agent {
    lane: u32,
    station: f64,
    speed: f64,
    cruise_speed: f64,
}

/// The ego car: rear-axle pose, speed and the bookkeeping of its controllers.
#[derive(Clone, Debug)]
struct Ego {
    x: f64,
    y: f64,
    /// Continuous (unwrapped) heading, so heading changes can be differenced directly.
    yaw: f64,
    speed: f64,
    lane: u32,
    station: f64,
    cruise_speed: f64,
    next_cruise_change: f64,
}

impl Ego {
    /// Station of the footprint centre, comparable with agent stations.
    fn centre_station(&self) -> f64 {
        self.station + 0.5 * WHEELBASE
    }
}

/// Speed a follower may have at `gap` behind a leader moving at `leader_speed` and still stop
/// closing in at `MIN_GAP` with `PLAN_DECEL` braking.
fn following_speed(gap: f64, leader_speed: f64) -> f64 {
    let slack = gap - MIN_GAP;
    (leader_speed + slack.signum() * (2.0 * PLAN_DECEL * slack.abs()).sqrt()).max(0.0)
}

/// Nearest vehicle ahead in `lane` from centre station `station`: (gap, speed).
fn leader(ego: &Ego, agents: &[Agent], lane: u32, station: f64, skip: Option<usize>) -> Option<(f64, f64)> {
    let ego_vehicle = (ego.lane, ego.centre_station(), ego.speed);
    let others = agents.iter().enumerate().filter(|(i, _)| Some(*i) != skip).map(|(_, a)| (a.lane, a.station, a.speed));
    let candidates = others.chain(skip.map(|_| ego_vehicle));
    candidates
        .filter(|&(l, s, _)| l == lane && s > station)
        .map(|(_, s, v)| (s - station - VEHICLE_LENGTH, v))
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

    let num_frames = cfg.num_frames();
    let steps_per_log = cfg.steps_per_log();
    let dt = 1.0 / (cfg.hz as f64 * steps_per_log as f64);
    // Simulating past the last frame lets the last frames' commands see a full horizon.
    let extra_logs = (COMMAND_HORIZON_S * cfg.hz as f64).ceil() as usize;
    let total_logs = num_frames + extra_logs;
    let drive_seconds = total_logs as f64 / cfg.hz as f64;
    let ahead_spawn_max = 70.0;
    let min_length = START_STATION + ahead_spawn_max + EGO_SPEED_RANGE.1 * drive_seconds + 60.0;
    let geometry = RoadGeometry::generate(&mut road_rng, min_length);
    let road = &geometry.road;

    let lane = ego_rng.below(road.num_lanes as u64) as u32;
    let lane_offset = road.lane_offset(lane) as f64;
    let ([x, y], heading) = geometry.at(START_STATION, lane_offset + ego_rng.range(-0.3, 0.3));
    let cruise_speed = ego_rng.range(EGO_SPEED_RANGE.0, EGO_SPEED_RANGE.1);
    let mut ego = Ego {
        x,
        y,
        yaw: heading + ego_rng.range(-0.04, 0.04),
        speed: (cruise_speed + ego_rng.range(-1.0, 1.0)).clamp(EGO_SPEED_RANGE.0, EGO_SPEED_RANGE.1),
        lane,
        station: START_STATION,
        cruise_speed,
        next_cruise_change: ego_rng.range(3.0, 6.0),
    };

    let mut agents = spawn_agents(&mut agent_rng, cfg.max_agents, road.num_lanes, &ego);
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
                    let (p, h) = geometry.at(a.station, road.lane_offset(a.lane) as f64);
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

    let end_station = geometry.station_near([ego.x, ego.y], ego.station);
    let description = describe(&geometry, START_STATION, end_station, agents.len());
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
        agents: agent_boxes,
        road: geometry.road.clone(),
        description,
    }
}

fn spawn_agents(rng: &mut Rng, max_agents: usize, num_lanes: u32, ego: &Ego) -> Vec<Agent> {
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
            let lane = rng.below(num_lanes as u64) as u32;
            let cruise_speed = rng.range(5.0, 13.0);
            let clear = |l: u32, s: f64| l != lane || (s - station).abs() >= 18.0;
            if clear(ego.lane, ego_station) && agents.iter().all(|a| clear(a.lane, a.station)) {
                agents.push(Agent { lane, station, speed: cruise_speed, cruise_speed });
                break;
            }
        }
    }
    agents
}

fn step_ego(ego: &mut Ego, agents: &[Agent], geometry: &RoadGeometry, rng: &mut Rng, time: f64, dt: f64) {
    if time >= ego.next_cruise_change {
        ego.cruise_speed = rng.range(EGO_SPEED_RANGE.0, EGO_SPEED_RANGE.1);
        ego.next_cruise_change = time + rng.range(3.0, 6.0);
    }
    // Slow for curves early enough that PLAN_DECEL suffices.
    let mut target = ego.cruise_speed;
    let mut ahead = 0.0;
    while ahead <= 80.0 {
        let kappa = geometry.curvature_at(ego.station + ahead).abs();
        if kappa > 1e-6 {
            let curve_speed = (MAX_LATERAL_ACCEL / kappa).sqrt();
            target = target.min((curve_speed * curve_speed + 2.0 * PLAN_DECEL * ahead).sqrt());
        }
        ahead += 2.0;
    }
    if let Some((gap, leader_speed)) = leader(ego, agents, ego.lane, ego.centre_station(), None) {
        target = target.min(following_speed(gap, leader_speed));
    }
    let accel = (target - ego.speed).clamp(-MAX_ACCEL, MAX_ACCEL);
    ego.speed = (ego.speed + accel * dt).max(0.0);

    // Pure pursuit on the lane centre; a short lookahead keeps corner cutting well inside the lane.
    let lookahead = (0.4 * ego.speed).clamp(3.0, 6.0);
    let lane_offset = geometry.road.lane_offset(ego.lane) as f64;
    let (target_point, _) = geometry.at(ego.station + lookahead, lane_offset);
    let (dx, dy) = (target_point[0] - ego.x, target_point[1] - ego.y);
    let alpha = dy.atan2(dx) - ego.yaw;
    let distance = (dx * dx + dy * dy).sqrt().max(1.0);
    let steer = (2.0 * WHEELBASE * alpha.sin() / distance).atan().clamp(-0.6, 0.6);

    ego.x += ego.speed * ego.yaw.cos() * dt;
    ego.y += ego.speed * ego.yaw.sin() * dt;
    ego.yaw += ego.speed / WHEELBASE * steer.tan() * dt;
    ego.station = geometry.station_near([ego.x, ego.y], ego.station);
}

fn step_agents(agents: &mut [Agent], ego: &Ego, geometry: &RoadGeometry, dt: f64) {
    for i in 0..agents.len() {
        let Agent { lane, station, speed, cruise_speed } = agents[i].clone();
        let mut target = cruise_speed;
        let lead = leader(ego, agents, lane, station, Some(i));
        if let Some((gap, leader_speed)) = lead {
            target = target.min(following_speed(gap, leader_speed));
        }
        let accel = (target - speed).clamp(-MAX_ACCEL, MAX_ACCEL);
        let new_speed = (speed + accel * dt).max(0.0);
        let mut new_station = station + new_speed * dt;
        // A leader that brakes harder than planning assumed must still never be rear-ended.
        if let Some((gap, _)) = lead {
            let limit = station + (gap - MIN_GAP).max(0.0);
            new_station = new_station.min(limit).max(station);
        }
        agents[i].speed = (new_station - station) / dt;
        agents[i].station = new_station.min(geometry.length());
    }
}

fn describe(geometry: &RoadGeometry, start: f64, end: f64, num_agents: usize) -> String {
    let lanes = match geometry.road.num_lanes {
        1 => "single-lane".to_string(),
        2 => "two-lane".to_string(),
        3 => "three-lane".to_string(),
        n => format!("{n}-lane"),
    };
    let mut turns: Vec<&str> = Vec::new();
    let mut segment_start = 0.0;
    for segment in &geometry.segments {
        let segment_end = segment_start + segment.length;
        if segment_end > start && segment_start < end && segment.curvature != 0.0 {
            let turn = if segment.curvature > 0.0 { "left" } else { "right" };
            if turns.last() != Some(&turn) {
                turns.push(turn);
            }
        }
        segment_start = segment_end;
    }
    let shape = match turns.as_slice() {
        [] => format!("straight {lanes} road"),
        [one] => format!("{lanes} road curving {one}"),
        [first, second, ..] => format!("{lanes} road curving {first} then {second}"),
    };
    let traffic = match num_agents {
        0 => "no other traffic",
        1 | 2 => "light traffic",
        _ => "moderate traffic",
    };
    format!("{shape}, {traffic}")
}

#[cfg(test)]
mod tests {
    use super::*;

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
                let lane_error =
                    (0..road.num_lanes).map(|l| (proj.lateral - road.lane_offset(l)).abs()).fold(f32::MAX, f32::min);
                assert!(lane_error < 0.8, "seed {seed} frame {i}: {lane_error} m off lane centre");
            }
            for pair in clip.speeds.windows(2) {
                assert!((0.0..=14.0 + 1e-4).contains(&pair[1]), "seed {seed}: speed {}", pair[1]);
                let accel = (pair[1] - pair[0]) * clip.hz;
                assert!(accel.abs() <= MAX_ACCEL as f32 + 1e-3, "seed {seed}: accel {accel}");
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
                let expected = 0.5 * (clip.speeds[i - 1] + clip.speeds[i]) * dt;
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
            .find(|c| c.description.contains("curving left") && !c.description.contains("then"))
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
    }
}
