//! The raw driving clip: what a simulator (or a converter from a real driving log) hands to the
//! tokenizer, and its on-disk safetensors form ("hyworld-raw-clip-v2", see docs/data-format.md;
//! "hyworld-raw-clip-v1" files, without oncoming lanes, junctions and agent kinds, still read;
//! the per-frame presence of agents and the ego box are optional in both and default to what
//! clips meant before they existed: every agent in every frame, the built-in car on the rear axle).
//!
//! The reader is strict on purpose: clips are written by other programs, and a shape or dtype
//! mistake should fail loudly here, naming the file and tensor, rather than surface later as a
//! silently garbled training example.

use std::collections::{BTreeMap, HashMap};
use std::ops::Range;

use safetensors::tensor::{Dtype, SafeTensors};

use crate::tensorfile::{NamedTensor, write_tensors};
use crate::{Error, Result};

/// Driver intent: turn left at the next opportunity / keep following the road.
pub const COMMAND_LEFT: u8 = 0;
/// Driver intent: keep following the road.
pub const COMMAND_STRAIGHT: u8 = 1;
/// Driver intent: turn right.
pub const COMMAND_RIGHT: u8 = 2;
/// No intent recorded (valid in files; never produced by the v1 world).
pub const COMMAND_UNKNOWN: u8 = 3;
/// Text prompt for each command, indexed by the command value.
pub const COMMAND_TEXTS: [&str; 4] = ["go left", "go straight", "go right", "unknown"];

/// The `format` metadata value every raw clip file written now carries.
pub const RAW_CLIP_FORMAT: &str = "hyworld-raw-clip-v2";
/// The previous format, still read: no oncoming lanes, junctions or agent kinds.
pub const RAW_CLIP_FORMAT_V1: &str = "hyworld-raw-clip-v1";

/// Agent kinds (`agent_kinds` tensor): a vehicle driving in the ego's direction.
pub const AGENT_MOVING: u8 = 0;
/// A vehicle driving the other way, in an oncoming lane.
pub const AGENT_ONCOMING: u8 = 1;
/// A parked or broken-down vehicle (zero speed all clip), on the shoulder or in a lane.
pub const AGENT_PARKED: u8 = 2;
/// A vehicle driving across the ego's route (on a cross street, through a junction): the
/// scorer counts a collision with it only where the ego runs into it (`sim::pdms`).
pub const AGENT_CROSSING: u8 = 3;

/// The ego's scored box. Poses are the rear axle's; the box's centre lies
/// `rear_axle_to_centre` metres ahead of it along the heading. The defaults (the built-in
/// world's car, centred on the rear axle) are what clips without the metadata keys get.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EgoBox {
    pub length: f64,
    pub width: f64,
    pub rear_axle_to_centre: f64,
}

impl Default for EgoBox {
    fn default() -> Self {
        EgoBox { length: super::world::VEHICLE_LENGTH, width: super::world::VEHICLE_WIDTH, rear_axle_to_centre: 0.0 }
    }
}

/// Road geometry of a clip, enough to rasterise and to score driving: the ego's route (a road
/// with `num_lanes` lanes in its direction and `oncoming_lanes` the other way, left of them)
/// and, at junctions, the cross streets as straight strips.
#[derive(Clone, Debug, PartialEq)]
pub struct Road {
    /// Dense polyline of the centre of the ego-direction lanes, ~1 m spacing, world frame, in
    /// driving direction; it follows the route through junction turns.
    pub centerline: Vec<[f32; 2]>,
    /// Width of one lane in metres.
    pub lane_width: f32,
    /// Lanes in the ego's direction, counted from the right edge.
    pub num_lanes: u32,
    /// Lanes in the opposite direction, left of the ego's lanes behind a double centre line
    /// (0 in v1 files: a one-way road).
    pub oncoming_lanes: u32,
    /// Junctions along the route, in route order.
    pub junctions: Vec<Junction>,
    /// Straight pieces of road beyond the route at junctions (cross streets, the road the
    /// route turns off); drivable and rendered like the route.
    pub strips: Vec<Strip>,
}

/// A junction on the route.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Junction {
    /// Where the route's and the cross street's axes meet (world frame).
    pub centre: [f32; 2],
    /// Arc length along the centerline nearest to `centre`.
    pub station: f32,
    /// What the route does there: `COMMAND_LEFT`, `COMMAND_STRAIGHT` or `COMMAND_RIGHT`.
    pub turn: u8,
}

/// A straight two-way road piece along the axis `from` → `to` (the line between its two
/// directions), `lanes_right` lanes right of the axis (driving from → to) and `lanes_left`
/// left of it, each `Road::lane_width` wide.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Strip {
    pub from: [f32; 2],
    pub to: [f32; 2],
    pub lanes_right: u32,
    pub lanes_left: u32,
}

impl Strip {
    /// (distance along the axis from `from`, signed distance left of it) of `p`; the first is
    /// not clamped, so a point beyond the ends gives a value outside `[0, length]`.
    pub fn local(&self, p: [f32; 2]) -> (f32, f32) {
        let (dx, dy) = (self.to[0] - self.from[0], self.to[1] - self.from[1]);
        let len = (dx * dx + dy * dy).sqrt().max(1e-6);
        let (ux, uy) = (dx / len, dy / len);
        let (px, py) = (p[0] - self.from[0], p[1] - self.from[1]);
        (px * ux + py * uy, -px * uy + py * ux)
    }

    pub fn length(&self) -> f32 {
        ((self.to[0] - self.from[0]).powi(2) + (self.to[1] - self.from[1]).powi(2)).sqrt()
    }

    /// The four corners (from-right, to-right, to-left, from-left) of its asphalt.
    pub fn corners(&self, lane_width: f32) -> [[f32; 2]; 4] {
        let (dx, dy) = (self.to[0] - self.from[0], self.to[1] - self.from[1]);
        let len = (dx * dx + dy * dy).sqrt().max(1e-6);
        let normal = [-dy / len, dx / len];
        let (right, left) = (-(self.lanes_right as f32) * lane_width, self.lanes_left as f32 * lane_width);
        let at = |p: [f32; 2], lateral: f32| [p[0] + lateral * normal[0], p[1] + lateral * normal[1]];
        [at(self.from, right), at(self.to, right), at(self.to, left), at(self.from, left)]
    }
}

/// Where a point lies relative to a road's centerline.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RoadProjection {
    /// Index of the nearest centerline segment (from point `segment` to `segment + 1`).
    pub segment: usize,
    /// Arc length along the centerline from its first point to the foot of the projection.
    pub station: f32,
    /// Signed distance from the centerline, positive to the left of the driving direction.
    pub lateral: f32,
}

impl Road {
    /// Distance from the centerline to either edge of the ego-direction lanes (the right road
    /// edge; the double centre line when there are oncoming lanes).
    pub fn half_width(&self) -> f32 {
        0.5 * self.lane_width * self.num_lanes as f32
    }

    /// Distance from the centerline to the left road edge, beyond the oncoming lanes.
    pub fn left_extent(&self) -> f32 {
        self.half_width() + self.lane_width * self.oncoming_lanes as f32
    }

    /// Signed lateral offset of the centre of oncoming lane `lane` (0 = next to the centre line).
    pub fn oncoming_lane_offset(&self, lane: u32) -> f32 {
        self.half_width() + (lane as f32 + 0.5) * self.lane_width
    }

    /// Signed lateral offset of the centre of `lane` (0 = rightmost) from the centerline.
    pub fn lane_offset(&self, lane: u32) -> f32 {
        -self.half_width() + (lane as f32 + 0.5) * self.lane_width
    }

    /// Cumulative arc length at every centerline point (`stations[0] == 0`).
    pub fn stations(&self) -> Vec<f32> {
        let mut stations = Vec::with_capacity(self.centerline.len());
        let mut total = 0.0f32;
        for (i, p) in self.centerline.iter().enumerate() {
            if i > 0 {
                let q = self.centerline[i - 1];
                total += ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt();
            }
            stations.push(total);
        }
        stations
    }

    /// Nearest point on the centerline among `segments` (clamped to the polyline), using
    /// `stations` from [`Road::stations`]. Callers that project many nearby points pass a window
    /// so that the search stays cheap; `None` only for a polyline with fewer than two points.
    pub fn project(&self, stations: &[f32], point: [f32; 2], segments: Range<usize>) -> Option<RoadProjection> {
        let last = self.centerline.len().checked_sub(1)?;
        let end = segments.end.min(last);
        let start = segments.start.min(end);
        let mut best: Option<(f32, usize, f32, f32)> = None; // (dist², segment, t, cross)
        for i in start..end {
            let a = self.centerline[i];
            let b = self.centerline[i + 1];
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            let (px, py) = (point[0] - a[0], point[1] - a[1]);
            let len2 = dx * dx + dy * dy;
            let t = if len2 > 0.0 { ((px * dx + py * dy) / len2).clamp(0.0, 1.0) } else { 0.0 };
            let (ex, ey) = (px - t * dx, py - t * dy);
            let d2 = ex * ex + ey * ey;
            if best.is_none_or(|(bd2, ..)| d2 < bd2) {
                best = Some((d2, i, t, dx * py - dy * px));
            }
        }
        let (d2, segment, t, cross) = best?;
        let seg_len = stations[segment + 1] - stations[segment];
        let sign = if cross >= 0.0 { 1.0 } else { -1.0 };
        Some(RoadProjection { segment, station: stations[segment] + t * seg_len, lateral: sign * d2.sqrt() })
    }
}

/// One logged driving clip at `hz` (2 Hz): frames, ego poses, speeds, commands, other agents.
#[derive(Clone, Debug, PartialEq)]
pub struct Clip {
    pub id: String,
    pub seed: u64,
    pub hz: f32,
    pub height: usize,
    pub width: usize,
    /// `[num_frames, height, width, 3]` RGB, row-major, row 0 at the top of the image.
    pub frames: Vec<u8>,
    /// `[num_frames]` world (x, y, yaw) of the ego's rear axle.
    pub poses: Vec<[f32; 3]>,
    /// `[num_frames]` ego speed in m/s.
    pub speeds: Vec<f32>,
    /// `[num_frames]` `COMMAND_*`.
    pub commands: Vec<u8>,
    /// `[num_frames * num_agents]` (x, y, yaw, length, width), world frame, footprint centre.
    pub agents: Vec<[f32; 5]>,
    pub num_agents: usize,
    /// `[num_agents]` `AGENT_*` (all `AGENT_MOVING` in v1 files).
    pub agent_kinds: Vec<u8>,
    /// `[num_frames * num_agents]` whether agent `a` is in the scene at frame `f` (at
    /// `f * num_agents + a`); its box at a frame where it is not is meaningless. All true for
    /// files without an `agents_present` tensor.
    pub agents_present: Vec<bool>,
    /// The ego's box relative to its poses.
    pub ego: EgoBox,
    pub road: Road,
    /// One short sentence describing the scene.
    pub description: String,
}

impl Clip {
    /// The text of the scene at frame `k`: its command words and the clip's description (the
    /// video VAE's text condition).
    pub fn scene_text(&self, k: usize) -> String {
        let command = COMMAND_TEXTS.get(self.commands[k] as usize).copied().unwrap_or("unknown");
        format!("{command} {}", self.description)
    }

    /// Number of logged frames (the length of `poses`).
    pub fn num_frames(&self) -> usize {
        self.poses.len()
    }

    /// One `[height, width, 3]` frame.
    pub fn frame(&self, i: usize) -> &[u8] {
        let size = self.height * self.width * 3;
        &self.frames[i * size..(i + 1) * size]
    }

    /// The `num_agents` agent boxes of frame `i`.
    pub fn frame_agents(&self, i: usize) -> &[[f32; 5]] {
        &self.agents[i * self.num_agents..(i + 1) * self.num_agents]
    }

    /// Whether agent `a` is in the scene at frame `i`.
    pub fn present(&self, i: usize, a: usize) -> bool {
        self.agents_present[i * self.num_agents + a]
    }

    /// Checks that every array agrees with `num_frames`, `height`, `width` and `num_agents`,
    /// that values are finite and commands known; errors name `location` and the tensor.
    pub fn validate(&self, location: &str) -> Result<()> {
        let bad = |tensor: &str, msg: String| Error::format(format!("{location}: {tensor}"), msg);
        let frames = self.num_frames();
        if frames == 0 {
            return Err(bad("poses", "clip has no frames".into()));
        }
        if !(self.hz.is_finite() && self.hz > 0.0) {
            return Err(bad("hz", format!("must be positive, got {}", self.hz)));
        }
        if self.height == 0 || self.width == 0 {
            return Err(bad("frames", format!("empty image {}x{}", self.height, self.width)));
        }
        let frame_bytes = frames * self.height * self.width * 3;
        if self.frames.len() != frame_bytes {
            return Err(bad(
                "frames",
                format!(
                    "{} bytes, expected {frames}x{}x{}x3 = {frame_bytes}",
                    self.frames.len(),
                    self.height,
                    self.width
                ),
            ));
        }
        if self.speeds.len() != frames {
            return Err(bad("speeds", format!("{} values for {frames} frames", self.speeds.len())));
        }
        if self.commands.len() != frames {
            return Err(bad("commands", format!("{} values for {frames} frames", self.commands.len())));
        }
        if let Some(c) = self.commands.iter().find(|&&c| c > COMMAND_UNKNOWN) {
            return Err(bad("commands", format!("unknown command {c} (must be 0..=3)")));
        }
        if self.agents.len() != frames * self.num_agents {
            return Err(bad(
                "agents",
                format!("{} boxes, expected {frames} frames x {} agents", self.agents.len(), self.num_agents),
            ));
        }
        if self.poses.iter().flatten().any(|v| !v.is_finite()) {
            return Err(bad("poses", "non-finite value".into()));
        }
        if self.speeds.iter().any(|v| !v.is_finite()) {
            return Err(bad("speeds", "non-finite value".into()));
        }
        if self.agents.iter().flatten().any(|v| !v.is_finite()) {
            return Err(bad("agents", "non-finite value".into()));
        }
        let road = &self.road;
        if road.centerline.len() < 2 {
            return Err(bad("road_centerline", "needs at least two points".into()));
        }
        if road.centerline.iter().flatten().any(|v| !v.is_finite()) {
            return Err(bad("road_centerline", "non-finite value".into()));
        }
        if !(road.lane_width.is_finite() && road.lane_width > 0.0) {
            return Err(bad("lane_width", format!("must be positive, got {}", road.lane_width)));
        }
        if road.num_lanes == 0 {
            return Err(bad("num_lanes", "must be at least 1".into()));
        }
        if self.agent_kinds.len() != self.num_agents {
            return Err(bad("agent_kinds", format!("{} kinds for {} agents", self.agent_kinds.len(), self.num_agents)));
        }
        if let Some(k) = self.agent_kinds.iter().find(|&&k| k > AGENT_CROSSING) {
            return Err(bad("agent_kinds", format!("unknown kind {k} (must be 0..=3)")));
        }
        if self.agents_present.len() != self.agents.len() {
            return Err(bad(
                "agents_present",
                format!("{} flags, expected {frames} frames x {} agents", self.agents_present.len(), self.num_agents),
            ));
        }
        let ego = &self.ego;
        for (key, v) in [("ego_length", ego.length), ("ego_width", ego.width)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(key, format!("must be positive, got {v}")));
            }
        }
        if !ego.rear_axle_to_centre.is_finite() {
            return Err(bad("ego_rear_axle_to_centre", format!("must be finite, got {}", ego.rear_axle_to_centre)));
        }
        for j in &road.junctions {
            if j.centre.iter().chain([&j.station]).any(|v| !v.is_finite()) {
                return Err(bad("junctions", "non-finite value".into()));
            }
            if j.turn > COMMAND_RIGHT {
                return Err(bad("junction_turns", format!("turn {} is not a left/straight/right command", j.turn)));
            }
        }
        for strip in &road.strips {
            if strip.from.iter().chain(&strip.to).any(|v| !v.is_finite()) {
                return Err(bad("road_strips", "non-finite value".into()));
            }
            if strip.lanes_left + strip.lanes_right == 0 {
                return Err(bad("road_strips", "a strip needs at least one lane".into()));
            }
        }
        Ok(())
    }

    /// The clip as a "hyworld-raw-clip-v2" safetensors file.
    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        self.validate(&format!("clip {}", self.id))?;
        let frames = self.num_frames();
        let f32s = |values: &mut dyn Iterator<Item = f32>| values.collect::<Vec<f32>>();
        let junctions = f32s(&mut self.road.junctions.iter().flat_map(|j| [j.centre[0], j.centre[1], j.station]));
        let strips = f32s(
            &mut self
                .road
                .strips
                .iter()
                .flat_map(|s| [s.from[0], s.from[1], s.to[0], s.to[1], s.lanes_right as f32, s.lanes_left as f32]),
        );
        let tensors = vec![
            NamedTensor::u8("frames", vec![frames, self.height, self.width, 3], self.frames.clone()),
            NamedTensor::f32("poses", vec![frames, 3], f32s(&mut self.poses.iter().flatten().copied())),
            NamedTensor::f32("speeds", vec![frames], self.speeds.clone()),
            NamedTensor::u8("commands", vec![frames], self.commands.clone()),
            NamedTensor::f32(
                "agents",
                vec![frames, self.num_agents, 5],
                f32s(&mut self.agents.iter().flatten().copied()),
            ),
            NamedTensor::f32(
                "road_centerline",
                vec![self.road.centerline.len(), 2],
                f32s(&mut self.road.centerline.iter().flatten().copied()),
            ),
            NamedTensor::u8("agent_kinds", vec![self.num_agents], self.agent_kinds.clone()),
            NamedTensor::f32("junctions", vec![self.road.junctions.len(), 3], junctions),
            NamedTensor::u8(
                "junction_turns",
                vec![self.road.junctions.len()],
                self.road.junctions.iter().map(|j| j.turn).collect(),
            ),
            NamedTensor::f32("road_strips", vec![self.road.strips.len(), 6], strips),
        ];
        // The optional parts are written only where they say something, so that a clip without
        // them is the same bytes as before they existed.
        let mut tensors = tensors;
        if self.agents_present.contains(&false) {
            tensors.push(NamedTensor::u8(
                "agents_present",
                vec![frames, self.num_agents],
                self.agents_present.iter().map(|&p| p as u8).collect(),
            ));
        }
        let default_ego = EgoBox::default();
        let ego_keys = [
            ("ego_length", self.ego.length, default_ego.length),
            ("ego_width", self.ego.width, default_ego.width),
            ("ego_rear_axle_to_centre", self.ego.rear_axle_to_centre, default_ego.rear_axle_to_centre),
        ];
        // Written by `write_tensors` (metadata in key order), so a clip's bytes — and the
        // checksums of everything built from it — are a function of its contents.
        let metadata: BTreeMap<String, String> = [
            ("format", RAW_CLIP_FORMAT.to_string()),
            ("id", self.id.clone()),
            ("seed", self.seed.to_string()),
            ("hz", self.hz.to_string()),
            ("lane_width", self.road.lane_width.to_string()),
            ("num_lanes", self.road.num_lanes.to_string()),
            ("oncoming_lanes", self.road.oncoming_lanes.to_string()),
            ("description", self.description.clone()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .chain(ego_keys.iter().filter(|(_, v, default)| v != default).map(|(k, v, _)| (k.to_string(), v.to_string())))
        .collect();
        write_tensors(&tensors, &metadata).map_err(|e| Error::format(format!("clip {}", self.id), e.to_string()))
    }

    /// Parses and validates a "hyworld-raw-clip-v2" (or v1) file; `location` (a path or URL) is
    /// named in every error together with the offending tensor or metadata key. A v1 file reads
    /// as a one-way road without junctions whose agents all drive in the ego's direction.
    pub fn from_safetensors(bytes: &[u8], location: &str) -> Result<Clip> {
        let not_safetensors =
            |e: safetensors::SafeTensorError| Error::format(location, format!("not a safetensors file: {e}"));
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(not_safetensors)?;
        let file = SafeTensors::deserialize(bytes).map_err(not_safetensors)?;
        let empty = HashMap::new();
        let metadata = header.metadata().as_ref().unwrap_or(&empty);
        let meta = |key: &str| -> Result<&str> {
            metadata
                .get(key)
                .map(String::as_str)
                .ok_or_else(|| Error::format(location, format!("metadata key `{key}` is missing")))
        };
        let format = meta("format")?;
        let v2 = match format {
            RAW_CLIP_FORMAT => true,
            RAW_CLIP_FORMAT_V1 => false,
            _ => {
                return Err(Error::format(
                    location,
                    format!(
                        "metadata `format` is {format:?}, expected {RAW_CLIP_FORMAT:?} (or {RAW_CLIP_FORMAT_V1:?})"
                    ),
                ));
            }
        };
        let parse_meta = |key: &str| -> Result<f64> {
            let text = meta(key)?;
            text.trim()
                .parse::<f64>()
                .map_err(|_| Error::format(location, format!("metadata `{key}` = {text:?} is not a number")))
        };
        let seed_text = meta("seed")?;
        let seed = seed_text
            .trim()
            .parse::<u64>()
            .map_err(|_| Error::format(location, format!("metadata `seed` = {seed_text:?} is not a u64")))?;
        let hz = parse_meta("hz")? as f32;
        let lane_width = parse_meta("lane_width")? as f32;
        let parse_u32 = |key: &str| -> Result<u32> {
            let text = meta(key)?;
            text.trim()
                .parse::<u32>()
                .map_err(|_| Error::format(location, format!("metadata `{key}` = {text:?} is not a u32")))
        };
        let num_lanes = parse_u32("num_lanes")?;
        let oncoming_lanes = if v2 { parse_u32("oncoming_lanes")? } else { 0 };
        let default_ego = EgoBox::default();
        let optional = |key: &str, default: f64| if metadata.contains_key(key) { parse_meta(key) } else { Ok(default) };
        let ego = EgoBox {
            length: optional("ego_length", default_ego.length)?,
            width: optional("ego_width", default_ego.width)?,
            rear_axle_to_centre: optional("ego_rear_axle_to_centre", default_ego.rear_axle_to_centre)?,
        };

        let frames_t = tensor(&file, location, "frames", Dtype::U8, 4)?;
        let (num_frames, height, width) = (frames_t.shape[0], frames_t.shape[1], frames_t.shape[2]);
        if frames_t.shape[3] != 3 {
            return Err(shape_error(location, "frames", &frames_t.shape, "[F, H, W, 3]"));
        }
        let poses_t = tensor(&file, location, "poses", Dtype::F32, 2)?;
        if poses_t.shape != [num_frames, 3] {
            return Err(shape_error(location, "poses", &poses_t.shape, "[F, 3]"));
        }
        let speeds_t = tensor(&file, location, "speeds", Dtype::F32, 1)?;
        if speeds_t.shape != [num_frames] {
            return Err(shape_error(location, "speeds", &speeds_t.shape, "[F]"));
        }
        let commands_t = tensor(&file, location, "commands", Dtype::U8, 1)?;
        if commands_t.shape != [num_frames] {
            return Err(shape_error(location, "commands", &commands_t.shape, "[F]"));
        }
        let agents_t = tensor(&file, location, "agents", Dtype::F32, 3)?;
        if agents_t.shape[0] != num_frames || agents_t.shape[2] != 5 {
            return Err(shape_error(location, "agents", &agents_t.shape, "[F, A, 5]"));
        }
        let num_agents = agents_t.shape[1];
        let road_t = tensor(&file, location, "road_centerline", Dtype::F32, 2)?;
        if road_t.shape[1] != 2 {
            return Err(shape_error(location, "road_centerline", &road_t.shape, "[P, 2]"));
        }

        let (agent_kinds, junctions, strips) = if v2 {
            let kinds_t = tensor(&file, location, "agent_kinds", Dtype::U8, 1)?;
            if kinds_t.shape != [num_agents] {
                return Err(shape_error(location, "agent_kinds", &kinds_t.shape, "[A] (A from `agents`)"));
            }
            let junctions_t = tensor(&file, location, "junctions", Dtype::F32, 2)?;
            if junctions_t.shape[1] != 3 {
                return Err(shape_error(location, "junctions", &junctions_t.shape, "[J, 3]"));
            }
            let turns_t = tensor(&file, location, "junction_turns", Dtype::U8, 1)?;
            if turns_t.shape != [junctions_t.shape[0]] {
                return Err(shape_error(location, "junction_turns", &turns_t.shape, "[J] (J from `junctions`)"));
            }
            let strips_t = tensor(&file, location, "road_strips", Dtype::F32, 2)?;
            if strips_t.shape[1] != 6 {
                return Err(shape_error(location, "road_strips", &strips_t.shape, "[S, 6]"));
            }
            let junctions: Vec<Junction> = f32_arrays::<3>(junctions_t.data)
                .into_iter()
                .zip(turns_t.data)
                .map(|([x, y, station], &turn)| Junction { centre: [x, y], station, turn })
                .collect();
            let mut strips = Vec::with_capacity(strips_t.shape[0]);
            for [x0, y0, x1, y1, right, left] in f32_arrays::<6>(strips_t.data) {
                let lanes = |v: f32| -> Result<u32> {
                    if v.is_finite() && v >= 0.0 && v.fract() == 0.0 && v <= 64.0 {
                        Ok(v as u32)
                    } else {
                        Err(Error::format(
                            format!("{location}: road_strips"),
                            format!("lane count {v} is not a whole number in 0..=64"),
                        ))
                    }
                };
                strips.push(Strip {
                    from: [x0, y0],
                    to: [x1, y1],
                    lanes_right: lanes(right)?,
                    lanes_left: lanes(left)?,
                });
            }
            (kinds_t.data.to_vec(), junctions, strips)
        } else {
            (vec![AGENT_MOVING; num_agents], Vec::new(), Vec::new())
        };
        let agents_present = if file.tensor("agents_present").is_ok() {
            let present_t = tensor(&file, location, "agents_present", Dtype::U8, 2)?;
            if present_t.shape != [num_frames, num_agents] {
                return Err(shape_error(location, "agents_present", &present_t.shape, "[F, A] (A from `agents`)"));
            }
            if let Some(v) = present_t.data.iter().find(|&&v| v > 1) {
                return Err(Error::format(
                    format!("{location}: agents_present"),
                    format!("flag {v} is neither 0 (absent) nor 1 (present)"),
                ));
            }
            present_t.data.iter().map(|&v| v == 1).collect()
        } else {
            vec![true; num_frames * num_agents]
        };

        let clip = Clip {
            id: meta("id")?.to_string(),
            seed,
            hz,
            height,
            width,
            frames: frames_t.data.to_vec(),
            poses: f32_arrays(poses_t.data),
            speeds: f32_arrays::<1>(speeds_t.data).into_iter().map(|[v]| v).collect(),
            commands: commands_t.data.to_vec(),
            agents: f32_arrays(agents_t.data),
            num_agents,
            agent_kinds,
            agents_present,
            ego,
            road: Road {
                centerline: f32_arrays(road_t.data),
                lane_width,
                num_lanes,
                oncoming_lanes,
                junctions,
                strips,
            },
            description: meta("description")?.to_string(),
        };
        clip.validate(location)?;
        Ok(clip)
    }
}

/// A tensor read from a file, with its dtype and rank already checked.
struct CheckedTensor<'a> {
    shape: Vec<usize>,
    data: &'a [u8],
}

fn tensor<'a>(
    file: &SafeTensors<'a>,
    location: &str,
    name: &str,
    dtype: Dtype,
    rank: usize,
) -> Result<CheckedTensor<'a>> {
    let view = file.tensor(name).map_err(|_| Error::format(format!("{location}: {name}"), "tensor is missing"))?;
    if view.dtype() != dtype {
        return Err(Error::format(
            format!("{location}: {name}"),
            format!("dtype is {:?}, expected {dtype:?}", view.dtype()),
        ));
    }
    if view.shape().len() != rank {
        return Err(Error::format(
            format!("{location}: {name}"),
            format!("shape {:?} has rank {}, expected {rank}", view.shape(), view.shape().len()),
        ));
    }
    Ok(CheckedTensor { shape: view.shape().to_vec(), data: view.data() })
}

fn shape_error(location: &str, name: &str, shape: &[usize], expected: &str) -> Error {
    Error::format(format!("{location}: {name}"), format!("shape {shape:?}, expected {expected}"))
}

/// Little-endian f32 data regrouped into fixed-size rows; callers have checked the shape, so
/// the byte length is a multiple of `4 * N`.
fn f32_arrays<const N: usize>(data: &[u8]) -> Vec<[f32; N]> {
    data.chunks_exact(4 * N)
        .map(|row| {
            let mut out = [0.0f32; N];
            for (o, b) in out.iter_mut().zip(row.chunks_exact(4)) {
                *o = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            }
            out
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use safetensors::tensor::TensorView;

    fn small_clip() -> Clip {
        let (f, h, w, a) = (3, 2, 4, 2);
        Clip {
            id: "clip-7".into(),
            seed: 7,
            hz: 2.0,
            height: h,
            width: w,
            frames: (0..f * h * w * 3).map(|i| (i % 251) as u8).collect(),
            poses: (0..f).map(|i| [i as f32 * 3.0, 0.5, 0.1]).collect(),
            speeds: vec![6.0, 6.5, 7.0],
            commands: vec![COMMAND_LEFT, COMMAND_STRAIGHT, COMMAND_UNKNOWN],
            agents: (0..f * a).map(|i| [i as f32, 1.0, 0.0, 4.5, 1.9]).collect(),
            num_agents: a,
            agent_kinds: vec![AGENT_MOVING, AGENT_PARKED],
            agents_present: vec![true; f * a],
            ego: EgoBox::default(),
            road: Road {
                centerline: (0..10).map(|i| [i as f32, 0.0]).collect(),
                lane_width: 3.5,
                num_lanes: 2,
                oncoming_lanes: 1,
                junctions: vec![Junction { centre: [5.0, 0.0], station: 5.0, turn: COMMAND_STRAIGHT }],
                strips: vec![Strip { from: [5.0, -20.0], to: [5.0, 20.0], lanes_right: 1, lanes_left: 1 }],
            },
            description: "two-lane road going straight, light traffic".into(),
        }
    }

    /// Re-serialises `clip` with one tensor replaced (or dropped) and one metadata entry changed.
    fn rewrite(
        clip: &Clip,
        replace: Option<(&str, Dtype, Vec<usize>, Vec<u8>)>,
        drop: Option<&str>,
        meta: Option<(&str, &str)>,
    ) -> Vec<u8> {
        let bytes = clip.to_safetensors().unwrap();
        let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
        let file = SafeTensors::deserialize(&bytes).unwrap();
        let mut metadata = header.metadata().clone().unwrap();
        if let Some((k, v)) = meta {
            metadata.insert(k.into(), v.into());
        }
        let mut tensors: Vec<(String, TensorView)> = Vec::new();
        for (name, view) in file.tensors() {
            if Some(name.as_str()) == drop {
                continue;
            }
            match &replace {
                Some((n, dtype, shape, data)) if *n == name => {
                    tensors.push((name, TensorView::new(*dtype, shape.clone(), data).unwrap()))
                }
                _ => tensors.push((name, view)),
            }
        }
        safetensors::serialize(tensors, Some(metadata)).unwrap()
    }

    #[test]
    fn safetensors_round_trip_is_exact() {
        let clip = small_clip();
        let back = Clip::from_safetensors(&clip.to_safetensors().unwrap(), "mem").unwrap();
        assert_eq!(back, clip);
    }

    #[test]
    fn a_clip_is_always_written_to_the_same_bytes() {
        // Each write used to put its metadata in a fresh hash order (checksums of identical
        // datasets differed from run to run).
        let clip = small_clip();
        let first = clip.to_safetensors().unwrap();
        assert!((0..8).all(|_| clip.to_safetensors().unwrap() == first));
    }

    #[test]
    fn clip_without_agents_round_trips_as_zero_size_tensor() {
        let mut clip = small_clip();
        clip.agents.clear();
        clip.agent_kinds.clear();
        clip.agents_present.clear();
        clip.num_agents = 0;
        let back = Clip::from_safetensors(&clip.to_safetensors().unwrap(), "mem").unwrap();
        assert_eq!(back, clip);
    }

    #[test]
    fn missing_tensor_is_rejected_by_name() {
        let bytes = rewrite(&small_clip(), None, Some("speeds"), None);
        let err = Clip::from_safetensors(&bytes, "a.safetensors").unwrap_err().to_string();
        assert!(err.contains("a.safetensors") && err.contains("speeds") && err.contains("missing"), "{err}");
    }

    #[test]
    fn wrong_dtype_is_rejected_by_name() {
        let clip = small_clip();
        let as_f16 = vec![0u8; clip.poses.len() * 3 * 2];
        let bytes = rewrite(&clip, Some(("poses", Dtype::F16, vec![3, 3], as_f16)), None, None);
        let err = Clip::from_safetensors(&bytes, "b.safetensors").unwrap_err().to_string();
        assert!(err.contains("b.safetensors") && err.contains("poses") && err.contains("dtype"), "{err}");
    }

    #[test]
    fn wrong_shape_is_rejected_by_name() {
        let clip = small_clip();
        let bytes = rewrite(&clip, Some(("commands", Dtype::U8, vec![2], vec![1, 1])), None, None);
        let err = Clip::from_safetensors(&bytes, "c").unwrap_err().to_string();
        assert!(err.contains("commands") && err.contains("shape"), "{err}");
    }

    /// `clip` written as a v1 file: no v2 tensors or metadata, the v1 format tag.
    fn as_v1(clip: &Clip) -> Vec<u8> {
        let bytes = clip.to_safetensors().unwrap();
        let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
        let file = SafeTensors::deserialize(&bytes).unwrap();
        let mut metadata = header.metadata().clone().unwrap();
        metadata.insert("format".into(), RAW_CLIP_FORMAT_V1.into());
        metadata.remove("oncoming_lanes");
        let v2_only = ["agent_kinds", "junctions", "junction_turns", "road_strips"];
        let tensors: Vec<(String, TensorView)> =
            file.tensors().into_iter().filter(|(name, _)| !v2_only.contains(&name.as_str())).collect();
        safetensors::serialize(tensors, Some(metadata)).unwrap()
    }

    #[test]
    fn v1_files_still_read_as_a_one_way_road_without_junctions() {
        let clip = small_clip();
        let back = Clip::from_safetensors(&as_v1(&clip), "v1.safetensors").unwrap();
        assert_eq!(back.road.oncoming_lanes, 0);
        assert!(back.road.junctions.is_empty() && back.road.strips.is_empty());
        assert_eq!(back.agent_kinds, vec![AGENT_MOVING; clip.num_agents]);
        let expected = Clip {
            agent_kinds: vec![AGENT_MOVING; clip.num_agents],
            road: Road { oncoming_lanes: 0, junctions: Vec::new(), strips: Vec::new(), ..clip.road.clone() },
            ..clip
        };
        assert_eq!(back, expected);
    }

    #[test]
    fn v2_files_without_the_v2_parts_are_rejected_by_name() {
        for name in ["agent_kinds", "junctions", "junction_turns", "road_strips"] {
            let bytes = rewrite(&small_clip(), None, Some(name), None);
            let err = Clip::from_safetensors(&bytes, "g").unwrap_err().to_string();
            assert!(err.contains(name) && err.contains("missing"), "{err}");
        }
        let bytes = rewrite(&small_clip(), None, None, Some(("oncoming_lanes", "two")));
        let err = Clip::from_safetensors(&bytes, "h").unwrap_err().to_string();
        assert!(err.contains("oncoming_lanes"), "{err}");
        let bad_kinds = rewrite(&small_clip(), Some(("agent_kinds", Dtype::U8, vec![2], vec![0, 7])), None, None);
        let err = Clip::from_safetensors(&bad_kinds, "i").unwrap_err().to_string();
        assert!(err.contains("agent_kinds") && err.contains('7'), "{err}");
        let strip = [5.0f32, -20.0, 5.0, 20.0, 1.5, 1.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        let bad_strip = rewrite(&small_clip(), Some(("road_strips", Dtype::F32, vec![1, 6], strip)), None, None);
        let err = Clip::from_safetensors(&bad_strip, "j").unwrap_err().to_string();
        assert!(err.contains("road_strips") && err.contains("1.5"), "{err}");
        let bad_turns = rewrite(&small_clip(), Some(("junction_turns", Dtype::U8, vec![2], vec![0, 1])), None, None);
        let err = Clip::from_safetensors(&bad_turns, "k").unwrap_err().to_string();
        assert!(err.contains("junction_turns") && err.contains("shape"), "{err}");
    }

    fn tensor_names(bytes: &[u8]) -> Vec<String> {
        SafeTensors::deserialize(bytes).unwrap().names().into_iter().map(str::to_string).collect()
    }

    fn metadata_keys(bytes: &[u8]) -> Vec<String> {
        let (_, header) = SafeTensors::read_metadata(bytes).unwrap();
        header.metadata().clone().unwrap().into_keys().collect()
    }

    #[test]
    fn a_presence_mask_round_trips_and_a_file_without_one_is_present_everywhere() {
        let clip = small_clip();
        // Present everywhere and the default ego: written as before the mask and the ego keys
        // existed.
        let plain = clip.to_safetensors().unwrap();
        assert!(!tensor_names(&plain).contains(&"agents_present".to_string()));
        assert!(!metadata_keys(&plain).iter().any(|k| k.starts_with("ego_")));
        assert!(Clip::from_safetensors(&plain, "mem").unwrap().agents_present.iter().all(|&p| p));
        // Agent 1 leaves after frame 0.
        let mut leaving = clip.clone();
        leaving.agents_present = vec![true, true, true, false, true, false];
        let bytes = leaving.to_safetensors().unwrap();
        assert!(tensor_names(&bytes).contains(&"agents_present".to_string()));
        let back = Clip::from_safetensors(&bytes, "mem").unwrap();
        assert_eq!(back, leaving);
        assert!(back.present(0, 1) && !back.present(1, 1) && back.present(2, 0));
    }

    /// `small_clip` with one agent absent at one frame, its `agents_present` tensor then
    /// replaced by `shape` and `data`.
    fn with_mask(shape: Vec<usize>, data: Vec<u8>) -> Vec<u8> {
        let mut clip = small_clip();
        clip.agents_present[3] = false;
        let bytes = clip.to_safetensors().unwrap();
        let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
        let file = SafeTensors::deserialize(&bytes).unwrap();
        let tensors: Vec<(String, TensorView)> = file
            .tensors()
            .into_iter()
            .map(|(n, v)| {
                if n == "agents_present" {
                    (n, TensorView::new(Dtype::U8, shape.clone(), &data).unwrap())
                } else {
                    (n, v)
                }
            })
            .collect();
        safetensors::serialize(tensors, header.metadata().clone()).unwrap()
    }

    #[test]
    fn a_presence_mask_of_another_shape_or_with_other_flags_is_rejected_by_name() {
        assert!(Clip::from_safetensors(&with_mask(vec![3, 2], vec![1, 1, 1, 0, 1, 1]), "l").is_ok());
        let err = Clip::from_safetensors(&with_mask(vec![3, 2], vec![1, 1, 1, 2, 1, 1]), "m").unwrap_err().to_string();
        assert!(err.contains("agents_present") && err.contains("flag 2"), "{err}");
        let err = Clip::from_safetensors(&with_mask(vec![2, 3], vec![1, 1, 1, 0, 1, 1]), "n").unwrap_err().to_string();
        assert!(err.contains("agents_present") && err.contains("shape"), "{err}");
    }

    #[test]
    fn crossing_agents_are_a_kind_of_their_own() {
        let mut clip = small_clip();
        clip.agent_kinds = vec![AGENT_CROSSING, AGENT_MOVING];
        assert_eq!(Clip::from_safetensors(&clip.to_safetensors().unwrap(), "mem").unwrap(), clip);
        let bad = rewrite(&small_clip(), Some(("agent_kinds", Dtype::U8, vec![2], vec![0, 4])), None, None);
        let err = Clip::from_safetensors(&bad, "o").unwrap_err().to_string();
        assert!(err.contains("agent_kinds") && err.contains("unknown kind 4"), "{err}");
    }

    #[test]
    fn the_ego_box_comes_from_the_metadata_with_the_built_in_car_as_default() {
        let mut clip = small_clip();
        assert_eq!(clip.ego, EgoBox { length: 4.5, width: 1.9, rear_axle_to_centre: 0.0 });
        clip.ego = EgoBox { length: 4.9, width: 2.05, rear_axle_to_centre: 1.45 };
        let bytes = clip.to_safetensors().unwrap();
        assert_eq!(Clip::from_safetensors(&bytes, "mem").unwrap(), clip);
        // One key alone: the others keep their defaults.
        let only_offset = rewrite(&small_clip(), None, None, Some(("ego_rear_axle_to_centre", "1.5")));
        let ego = Clip::from_safetensors(&only_offset, "p").unwrap().ego;
        assert_eq!(ego, EgoBox { rear_axle_to_centre: 1.5, ..EgoBox::default() });
        for (key, value) in [("ego_length", "-4"), ("ego_width", "wide"), ("ego_rear_axle_to_centre", "inf")] {
            let bytes = rewrite(&small_clip(), None, None, Some((key, value)));
            let err = Clip::from_safetensors(&bytes, "q").unwrap_err().to_string();
            assert!(err.contains(key), "{key} = {value}: {err}");
        }
    }

    #[test]
    fn wrong_format_tag_is_rejected() {
        let bytes = rewrite(&small_clip(), None, None, Some(("format", "hyworld-raw-clip-v0")));
        let err = Clip::from_safetensors(&bytes, "d").unwrap_err().to_string();
        assert!(err.contains("format") && err.contains("hyworld-raw-clip-v0"), "{err}");
    }

    #[test]
    fn out_of_range_command_is_rejected() {
        let bytes = rewrite(&small_clip(), Some(("commands", Dtype::U8, vec![3], vec![0, 4, 1])), None, None);
        let err = Clip::from_safetensors(&bytes, "e").unwrap_err().to_string();
        assert!(err.contains("commands") && err.contains('4'), "{err}");
    }

    #[test]
    fn garbage_bytes_are_rejected_with_location() {
        let err = Clip::from_safetensors(b"not a file", "f.bin").unwrap_err().to_string();
        assert!(err.contains("f.bin"), "{err}");
    }

    #[test]
    fn projection_gives_signed_lateral_and_station() {
        let road = small_clip().road;
        let stations = road.stations();
        let left = road.project(&stations, [3.25, 1.5], 0..usize::MAX).unwrap();
        assert!((left.lateral - 1.5).abs() < 1e-6 && (left.station - 3.25).abs() < 1e-6);
        let right = road.project(&stations, [7.0, -2.0], 0..usize::MAX).unwrap();
        assert!((right.lateral + 2.0).abs() < 1e-6);
        assert!((road.lane_offset(0) + 1.75).abs() < 1e-6);
        assert!((road.lane_offset(1) - 1.75).abs() < 1e-6);
    }
}
