//! Front-camera rasteriser for the procedural world: a pinhole camera on the ego car, one ray per
//! pixel against the ground plane (road, lane markings, junction cross streets, grass) and the
//! agents' boxes.
//!
//! Frames only need to carry what a driving policy uses (road shape, lanes, other vehicles), at
//! tiny resolutions, so this favours speed and determinism over realism: no lighting model, no
//! textures beyond a position hash, and line anti-aliasing by an analytic pixel-footprint estimate.

use super::clip::{Road, Strip};

/// Pinhole camera rigidly mounted on the ego, looking forward.
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    /// Horizontal field of view in degrees; pixels are square.
    pub fov_deg: f32,
    /// Height of the optical centre above the ground (m).
    pub mount_height: f32,
    /// Distance of the optical centre ahead of the rear axle (m).
    pub forward_offset: f32,
    /// Downward tilt of the optical axis (degrees).
    pub pitch_deg: f32,
    /// Ground and vehicles beyond this distance (m) are drawn as sky.
    pub far: f32,
}

impl Default for Camera {
    fn default() -> Self {
        Camera { fov_deg: 90.0, mount_height: 1.6, forward_offset: 1.5, pitch_deg: 5.0, far: 80.0 }
    }
}

/// Height of every agent box (m).
pub const VEHICLE_HEIGHT: f32 = 1.5;

const SKY_TOP: [f32; 3] = [70.0, 120.0, 200.0];
const SKY_HORIZON: [f32; 3] = [185.0, 205.0, 230.0];
const ASPHALT: [f32; 3] = [92.0, 92.0, 96.0];
const PAINT: [f32; 3] = [235.0, 235.0, 230.0];
const GRASS: [f32; 3] = [62.0, 128.0, 52.0];
const LINE_WIDTH: f32 = 0.15;
const DASH_LENGTH: f32 = 3.0;
const DASH_PERIOD: f32 = 9.0;
/// Gap between the two lines of the double centre line (m).
const DOUBLE_LINE_GAP: f32 = 0.2;
/// Two surfaces whose directions differ by more than this (cos) meet at a junction, where
/// neither paints its lines.
const CROSSING_COS: f32 = 0.7;
/// Distinct, saturated body colours so agents separate from road and from each other.
const AGENT_COLOURS: [[f32; 3]; 8] = [
    [200.0, 40.0, 40.0],
    [40.0, 80.0, 210.0],
    [235.0, 200.0, 40.0],
    [225.0, 225.0, 230.0],
    [35.0, 35.0, 40.0],
    [235.0, 120.0, 30.0],
    [40.0, 170.0, 165.0],
    [150.0, 60.0, 165.0],
];

/// An agent box prepared for ray tests in its own frame.
struct BoxTarget {
    centre: [f32; 2],
    cos: f32,
    sin: f32,
    half_length: f32,
    half_width: f32,
    colour: [f32; 3],
}

/// Renders the front camera of an ego at rear-axle pose `ego` = (x, y, yaw) as `[height, width, 3]`
/// RGB bytes, row 0 at the top. `agents` are (x, y, yaw, length, width) footprints.
pub fn render_front(
    camera: &Camera,
    road: &Road,
    agents: &[[f32; 5]],
    ego: [f32; 3],
    height: usize,
    width: usize,
) -> Vec<u8> {
    let mut image = vec![0u8; height * width * 3];
    if height == 0 || width == 0 {
        return image;
    }
    let (sin_yaw, cos_yaw) = ego[2].sin_cos();
    let (sin_pitch, cos_pitch) = camera.pitch_deg.to_radians().sin_cos();
    let origin =
        [ego[0] + camera.forward_offset * cos_yaw, ego[1] + camera.forward_offset * sin_yaw, camera.mount_height];
    let forward = [cos_yaw * cos_pitch, sin_yaw * cos_pitch, -sin_pitch];
    let right = [sin_yaw, -cos_yaw, 0.0];
    let up = [cos_yaw * sin_pitch, sin_yaw * sin_pitch, cos_pitch];
    let focal = 0.5 * width as f32 / (0.5 * camera.fov_deg.to_radians()).tan();
    // Ground footprint of one pixel is about distance / focal; used to fade thin lines.
    let pixel_angle = 1.0 / focal;

    let stations = road.stations();
    let window = road_window(road, &stations, [origin[0], origin[1]], camera.far);
    let reach = camera.far + 10.0;
    let strips: Vec<&Strip> = road
        .strips
        .iter()
        .filter(|strip| {
            let (t, l) = strip.local([origin[0], origin[1]]);
            t > -reach && t < strip.length() + reach && l.abs() < reach + 30.0
        })
        .collect();
    let boxes: Vec<BoxTarget> = agents
        .iter()
        .enumerate()
        .map(|(i, a)| {
            let (sin, cos) = a[2].sin_cos();
            BoxTarget {
                centre: [a[0], a[1]],
                cos,
                sin,
                half_length: 0.5 * a[3],
                half_width: 0.5 * a[4],
                colour: AGENT_COLOURS[i % AGENT_COLOURS.len()],
            }
        })
        .collect();

    for row in 0..height {
        let v = (0.5 * height as f32 - (row as f32 + 0.5)) / focal;
        for col in 0..width {
            let u = (col as f32 + 0.5 - 0.5 * width as f32) / focal;
            let dir = [
                forward[0] + u * right[0] + v * up[0],
                forward[1] + u * right[1] + v * up[1],
                forward[2] + u * right[2] + v * up[2],
            ];
            let norm = (dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]).sqrt();
            let dir = [dir[0] / norm, dir[1] / norm, dir[2] / norm];
            let sky = sky_colour(dir[2]);

            let mut nearest = camera.far;
            let mut colour = sky;
            if dir[2] < -1e-6 {
                let t = -origin[2] / dir[2];
                if t < nearest {
                    nearest = t;
                    let point = [origin[0] + t * dir[0], origin[1] + t * dir[1]];
                    let footprint = t * pixel_angle;
                    colour = ground_colour(road, &stations, window.clone(), &strips, point, footprint);
                    colour = fog(colour, sky, t / camera.far);
                }
            }
            for target in &boxes {
                if let Some((t, shade)) = hit_box(target, origin, dir)
                    && t < nearest
                {
                    nearest = t;
                    let body = target.colour.map(|c| c * shade);
                    colour = fog(body, sky, t / camera.far);
                }
            }
            let pixel = &mut image[(row * width + col) * 3..][..3];
            for (p, c) in pixel.iter_mut().zip(colour) {
                *p = c.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    image
}

/// Centerline segments that can be within `far` of the camera, found from the segment nearest
/// to it, so per-pixel projection scans ~100 segments instead of the whole road.
fn road_window(road: &Road, stations: &[f32], origin: [f32; 2], far: f32) -> std::ops::Range<usize> {
    let Some(here) = road.project(stations, origin, 0..road.centerline.len()) else {
        return 0..0;
    };
    let behind = here.station - 20.0;
    let ahead = here.station + far + 20.0;
    let first = stations.partition_point(|&s| s < behind).saturating_sub(1);
    let last = stations.partition_point(|&s| s <= ahead);
    first..last
}

fn sky_colour(dir_z: f32) -> [f32; 3] {
    let k = (dir_z.max(0.0) * 2.5).min(1.0);
    lerp(SKY_HORIZON, SKY_TOP, k)
}

fn fog(colour: [f32; 3], sky: [f32; 3], depth: f32) -> [f32; 3] {
    lerp(colour, sky, 0.6 * depth.clamp(0.0, 1.0).powi(2))
}

fn lerp(a: [f32; 3], b: [f32; 3], k: f32) -> [f32; 3] {
    [a[0] + k * (b[0] - a[0]), a[1] + k * (b[1] - a[1]), a[2] + k * (b[2] - a[2])]
}

/// Deterministic per-cell noise in [0, 1) so the ground has visible motion cues.
fn cell_noise(x: f32, y: f32, cell: f32) -> f32 {
    let (cx, cy) = ((x / cell).floor() as i32 as u32, (y / cell).floor() as i32 as u32);
    let mut h = cx.wrapping_mul(0x9E37_79B1) ^ cy.wrapping_mul(0x85EB_CA77).rotate_left(13);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2C1B_3C6D);
    h ^= h >> 12;
    (h & 0xFFFF) as f32 / 65536.0
}

/// Where a ground point lies on one road surface (the route or a strip): along-axis distance and
/// lateral offset (left positive) from its axis, the lateral offset of the line between its two
/// directions, its lanes right and left of that line, and its axis direction.
struct OnSurface {
    along: f32,
    lateral: f32,
    divider: f32,
    lanes_right: u32,
    lanes_left: u32,
    direction: [f32; 2],
}

impl OnSurface {
    fn right(&self, lane_width: f32) -> f32 {
        self.divider - self.lanes_right as f32 * lane_width
    }

    fn left(&self, lane_width: f32) -> f32 {
        self.divider + self.lanes_left as f32 * lane_width
    }

    fn covers(&self, lane_width: f32, margin: f32) -> bool {
        self.lateral >= self.right(lane_width) - margin && self.lateral <= self.left(lane_width) + margin
    }
}

fn ground_colour(
    road: &Road,
    stations: &[f32],
    window: std::ops::Range<usize>,
    strips: &[&Strip],
    point: [f32; 2],
    footprint: f32,
) -> [f32; 3] {
    let reach = 0.5 * LINE_WIDTH.max(footprint);
    let w = road.lane_width;
    let mut surfaces: Vec<OnSurface> = Vec::with_capacity(1 + strips.len());
    if let Some(proj) = road.project(stations, point, window) {
        let (a, b) = (road.centerline[proj.segment], road.centerline[proj.segment + 1]);
        let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt().max(1e-6);
        // The centerline is the centre of the ego-direction lanes; the centre line between the
        // directions is their left edge.
        let on = OnSurface {
            along: proj.station,
            lateral: proj.lateral,
            divider: road.half_width(),
            lanes_right: road.num_lanes,
            lanes_left: road.oncoming_lanes,
            direction: [(b[0] - a[0]) / len, (b[1] - a[1]) / len],
        };
        if on.covers(w, reach) {
            surfaces.push(on);
        }
    }
    for strip in strips {
        let (along, lateral) = strip.local(point);
        if along < 0.0 || along > strip.length() {
            continue;
        }
        let len = strip.length().max(1e-6);
        let on = OnSurface {
            along,
            lateral,
            divider: 0.0,
            lanes_right: strip.lanes_right,
            lanes_left: strip.lanes_left,
            direction: [(strip.to[0] - strip.from[0]) / len, (strip.to[1] - strip.from[1]) / len],
        };
        if on.covers(w, reach) {
            surfaces.push(on);
        }
    }
    if surfaces.is_empty() {
        let k = 0.8 + 0.4 * cell_noise(point[0], point[1], 1.0);
        return GRASS.map(|c| c * k);
    }
    let k = 0.95 + 0.1 * cell_noise(point[0], point[1], 0.7);
    let colour = ASPHALT.map(|c| c * k);
    // Inside a junction box (two surfaces crossing) nothing is painted.
    for (i, a) in surfaces.iter().enumerate() {
        for b in &surfaces[i + 1..] {
            let cos = (a.direction[0] * b.direction[0] + a.direction[1] * b.direction[1]).abs();
            if cos < CROSSING_COS && a.covers(w, -reach) && b.covers(w, -reach) {
                return colour;
            }
        }
    }
    let near = |offset: f32, lateral: f32| (lateral - offset).abs() < reach;
    let painted = surfaces.iter().any(|on| {
        let edge = near(on.right(w), on.lateral) || near(on.left(w), on.lateral);
        let double = on.lanes_right > 0
            && on.lanes_left > 0
            && (near(on.divider - DOUBLE_LINE_GAP, on.lateral) || near(on.divider + DOUBLE_LINE_GAP, on.lateral));
        let separator = (1..on.lanes_right).any(|k| near(on.divider - k as f32 * w, on.lateral))
            || (1..on.lanes_left).any(|k| near(on.divider + k as f32 * w, on.lateral));
        let dashed_on = on.along.rem_euclid(DASH_PERIOD) < DASH_LENGTH;
        edge || double || (separator && dashed_on)
    });
    if painted {
        // A line thinner than the pixel still shows, as a partial blend, instead of flickering.
        return lerp(colour, PAINT, (LINE_WIDTH / footprint).min(1.0));
    }
    colour
}

/// Ray against an agent box (z from 0 to VEHICLE_HEIGHT): distance and a shade factor for the
/// face hit, by slab test in the box's frame.
fn hit_box(target: &BoxTarget, origin: [f32; 3], dir: [f32; 3]) -> Option<(f32, f32)> {
    let (ox, oy) = (origin[0] - target.centre[0], origin[1] - target.centre[1]);
    let o = [target.cos * ox + target.sin * oy, -target.sin * ox + target.cos * oy, origin[2]];
    let d = [target.cos * dir[0] + target.sin * dir[1], -target.sin * dir[0] + target.cos * dir[1], dir[2]];
    let lo = [-target.half_length, -target.half_width, 0.0];
    let hi = [target.half_length, target.half_width, VEHICLE_HEIGHT];
    let (mut t_near, mut t_far) = (f32::NEG_INFINITY, f32::INFINITY);
    let mut axis = 0;
    for k in 0..3 {
        if d[k].abs() < 1e-9 {
            if o[k] < lo[k] || o[k] > hi[k] {
                return None;
            }
            continue;
        }
        let (a, b) = ((lo[k] - o[k]) / d[k], (hi[k] - o[k]) / d[k]);
        let (a, b) = if a < b { (a, b) } else { (b, a) };
        if a > t_near {
            t_near = a;
            axis = k;
        }
        t_far = t_far.min(b);
    }
    if t_near > t_far || t_far < 0.0 {
        return None;
    }
    // Front/back faces keep the body colour; sides and roof are darker so the box reads as 3-D.
    let shade = [1.0, 0.72, 0.55][axis];
    Some((t_near.max(0.0), shade))
}

#[cfg(test)]
mod tests {
    use super::*;

    const H: usize = 32;
    const W: usize = 64;

    fn straight_road() -> Road {
        Road {
            centerline: (0..200).map(|i| [i as f32, 0.0]).collect(),
            lane_width: 3.5,
            num_lanes: 2,
            oncoming_lanes: 0,
            junctions: Vec::new(),
            strips: Vec::new(),
        }
    }

    fn pixel(image: &[u8], row: usize, col: usize) -> [u8; 3] {
        let i = (row * W + col) * 3;
        [image[i], image[i + 1], image[i + 2]]
    }

    #[test]
    fn straight_road_shows_asphalt_below_and_sky_above() {
        let road = straight_road();
        let ego = [20.0, road.lane_offset(0), 0.0];
        let image = render_front(&Camera::default(), &road, &[], ego, H, W);
        let [r, g, b] = pixel(&image, H - 1, W / 2);
        let grey = (r as i32 - g as i32).abs() < 12 && (g as i32 - b as i32).abs() < 12;
        assert!(grey && (60..140).contains(&r), "bottom centre {:?} is not asphalt", [r, g, b]);
        for col in 0..W {
            let [r, g, b] = pixel(&image, 0, col);
            assert!(b > r && b > g, "top row pixel {col} {:?} is not sky", [r, g, b]);
        }
        // Off to the far right of a two-lane road driven in the right lane is grass.
        let [r, g, b] = pixel(&image, H - 1, W - 1);
        assert!(g > r + 20 && g > b + 20, "bottom right {:?} is not grass", [r, g, b]);
    }

    #[test]
    fn vehicle_ahead_in_ego_lane_changes_centre_pixels() {
        let road = straight_road();
        let ego = [20.0, road.lane_offset(0), 0.0];
        let empty = render_front(&Camera::default(), &road, &[], ego, H, W);
        let agent = [ego[0] + 15.0, ego[1], 0.0, 4.5, 1.9];
        let with_agent = render_front(&Camera::default(), &road, &[agent], ego, H, W);
        let changed = (12..20)
            .flat_map(|r| (28..36).map(move |c| (r, c)))
            .filter(|&(r, c)| pixel(&empty, r, c) != pixel(&with_agent, r, c))
            .count();
        assert!(changed >= 8, "only {changed} centre pixels changed");
        let far_corner_same = pixel(&empty, 0, 0) == pixel(&with_agent, 0, 0);
        assert!(far_corner_same);
    }

    #[test]
    fn vehicle_behind_is_invisible() {
        let road = straight_road();
        let ego = [50.0, road.lane_offset(0), 0.0];
        let agent = [ego[0] - 15.0, ego[1], 0.0, 4.5, 1.9];
        let empty = render_front(&Camera::default(), &road, &[], ego, H, W);
        assert_eq!(empty, render_front(&Camera::default(), &road, &[agent], ego, H, W));
    }

    #[test]
    fn render_is_deterministic() {
        let road = straight_road();
        let agent = [40.0, 1.75, 0.1, 4.5, 1.9];
        let ego = [20.0, -1.75, 0.05];
        let a = render_front(&Camera::default(), &road, &[agent], ego, H, W);
        let b = render_front(&Camera::default(), &road, &[agent], ego, H, W);
        assert_eq!(a.len(), H * W * 3);
        assert_eq!(a, b);
    }

    #[test]
    fn lane_markings_appear_on_the_road() {
        // Some pixels in the lower half must be brighter than plain asphalt (edge lines).
        let road = straight_road();
        let image = render_front(&Camera::default(), &road, &[], [20.0, road.lane_offset(0), 0.0], H, W);
        let bright = (H / 2..H)
            .flat_map(|r| (0..W).map(move |c| (r, c)))
            .filter(|&(r, c)| {
                let [r, g, b] = pixel(&image, r, c);
                r > 130 && g > 130 && b > 130
            })
            .count();
        assert!(bright > 0);
    }
}
