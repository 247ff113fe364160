//! The raw driving clip: what a simulator (or a converter from a real driving log) hands to the
//! tokenizer, and its on-disk safetensors form ("hyworld-raw-clip-v1", see docs/data-format.md).
//!
//! The reader is strict on purpose: clips are written by other programs, and a shape or dtype
//! mistake should fail loudly here, naming the file and tensor, rather than surface later as a
//! silently garbled training example.

use std::collections::HashMap;
use std::ops::Range;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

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

/// The `format` metadata value every raw clip file carries.
pub const RAW_CLIP_FORMAT: &str = "hyworld-raw-clip-v1";

/// Road geometry of a clip, enough to rasterise and (later) to score driving.
#[derive(Clone, Debug, PartialEq)]
pub struct Road {
    /// Dense polyline of the road's centre, ~1 m spacing, world frame, in driving direction.
    pub centerline: Vec<[f32; 2]>,
    /// Width of one lane in metres.
    pub lane_width: f32,
    /// Lanes, all in the ego's direction, counted from the right edge.
    pub num_lanes: u32,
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
    /// Distance from the centerline to either road edge.
    pub fn half_width(&self) -> f32 {
        0.5 * self.lane_width * self.num_lanes as f32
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
    pub road: Road,
    /// One short sentence describing the scene.
    pub description: String,
}

impl Clip {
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
        Ok(())
    }

    /// The clip as a "hyworld-raw-clip-v1" safetensors file.
    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        self.validate(&format!("clip {}", self.id))?;
        let frames = self.num_frames();
        let poses = f32_bytes(self.poses.iter().flatten());
        let speeds = f32_bytes(self.speeds.iter());
        let agents = f32_bytes(self.agents.iter().flatten());
        let centerline = f32_bytes(self.road.centerline.iter().flatten());
        let view = |name: &'static str, dtype, shape: Vec<usize>, data| {
            TensorView::new(dtype, shape, data)
                .map(|v| (name, v))
                .map_err(|e| Error::format(format!("clip {}: {name}", self.id), e.to_string()))
        };
        let tensors = vec![
            view("frames", Dtype::U8, vec![frames, self.height, self.width, 3], &self.frames)?,
            view("poses", Dtype::F32, vec![frames, 3], &poses)?,
            view("speeds", Dtype::F32, vec![frames], &speeds)?,
            view("commands", Dtype::U8, vec![frames], &self.commands)?,
            view("agents", Dtype::F32, vec![frames, self.num_agents, 5], &agents)?,
            view("road_centerline", Dtype::F32, vec![self.road.centerline.len(), 2], &centerline)?,
        ];
        let metadata: HashMap<String, String> = [
            ("format", RAW_CLIP_FORMAT.to_string()),
            ("id", self.id.clone()),
            ("seed", self.seed.to_string()),
            ("hz", self.hz.to_string()),
            ("lane_width", self.road.lane_width.to_string()),
            ("num_lanes", self.road.num_lanes.to_string()),
            ("description", self.description.clone()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        safetensors::serialize(tensors, Some(metadata))
            .map_err(|e| Error::format(format!("clip {}", self.id), e.to_string()))
    }

    /// Parses and validates a "hyworld-raw-clip-v1" file; `location` (a path or URL) is named in
    /// every error together with the offending tensor or metadata key.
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
        if format != RAW_CLIP_FORMAT {
            return Err(Error::format(
                location,
                format!("metadata `format` is {format:?}, expected {RAW_CLIP_FORMAT:?}"),
            ));
        }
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
        let lanes_text = meta("num_lanes")?;
        let num_lanes = lanes_text
            .trim()
            .parse::<u32>()
            .map_err(|_| Error::format(location, format!("metadata `num_lanes` = {lanes_text:?} is not a u32")))?;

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
            road: Road { centerline: f32_arrays(road_t.data), lane_width, num_lanes },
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

fn f32_bytes<'a>(values: impl Iterator<Item = &'a f32>) -> Vec<u8> {
    values.flat_map(|v| v.to_le_bytes()).collect()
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
            road: Road { centerline: (0..10).map(|i| [i as f32, 0.0]).collect(), lane_width: 3.5, num_lanes: 2 },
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
    fn clip_without_agents_round_trips_as_zero_size_tensor() {
        let mut clip = small_clip();
        clip.agents.clear();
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
