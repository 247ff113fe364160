//! A logged clip at one frame, as the PDM scorer sees it: the road (the ego-direction and the
//! oncoming lanes: all of it is road, as in NAVSIM's drivable area) and the junctions' cross
//! streets as the drivable area, the road centreline (the route, through junction turns) as the
//! route, the other vehicles' boxes at 10 Hz over the horizon, all in
//! the ego frame of that frame. Used to score anchor trajectories for the selection head's
//! target and to evaluate plans.
//!
//! Approximations, stated: the ego box is centred on the logged pose (the rear axle), and the
//! agents' 10 Hz poses are linear interpolations of the 2 Hz log.

use super::clip::Clip;
use crate::sim::pdms::{self, Footprint, Object, ObjectKind, Pose, Scene};
use crate::tokenize::actions::to_frame;
use crate::{Error, Result};

/// Road kept behind / ahead of the ego, metres along the centreline.
const ROAD_BEHIND_M: f32 = 20.0;
const ROAD_AHEAD_M: f32 = 120.0;

/// The scene at frame `k` of `clip`, over `steps` future plan steps (0.5 s each).
pub fn scene_at(clip: &Clip, k: usize, steps: usize) -> Result<Scene> {
    let per_frame = 1.0 / clip.hz as f64;
    let frames_needed = k + (steps as f64 * pdms::PLAN_DT / per_frame).ceil() as usize;
    if frames_needed >= clip.num_frames() {
        return Err(Error::Invalid(format!(
            "clip {}: frame {k} + {steps} steps runs past its {} frames",
            clip.id,
            clip.num_frames()
        )));
    }
    let origin = clip.poses[k];
    let road = &clip.road;
    let stations = road.stations();
    let here = road
        .project(&stations, [origin[0], origin[1]], 0..road.centerline.len())
        .ok_or_else(|| Error::Invalid(format!("clip {}: road has no centreline", clip.id)))?;
    let near: Vec<[f32; 3]> = road
        .centerline
        .iter()
        .zip(&stations)
        .filter(|(_, s)| **s >= here.station - ROAD_BEHIND_M && **s <= here.station + ROAD_AHEAD_M)
        .map(|(p, _)| [p[0], p[1], 0.0])
        .collect();
    let centre: Vec<[f64; 2]> = to_frame(origin, &near).iter().map(|p| [p[0] as f64, p[1] as f64]).collect();
    let (half_right, half_left) = (road.half_width() as f64, road.left_extent() as f64);
    let (mut left, mut right) = (Vec::with_capacity(centre.len()), Vec::with_capacity(centre.len()));
    for i in 0..centre.len() {
        let (a, b) = (centre[i.saturating_sub(1)], centre[(i + 1).min(centre.len() - 1)]);
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let len = (dx * dx + dy * dy).sqrt().max(1e-9);
        let normal = [-dy / len, dx / len];
        left.push([centre[i][0] + half_left * normal[0], centre[i][1] + half_left * normal[1]]);
        right.push([centre[i][0] - half_right * normal[0], centre[i][1] - half_right * normal[1]]);
    }
    right.reverse();
    left.extend(right);
    let mut drivable = vec![left];
    // Cross streets within reach, as rectangles.
    for strip in &road.strips {
        let corners: Vec<[f32; 3]> = strip.corners(road.lane_width).iter().map(|c| [c[0], c[1], 0.0]).collect();
        let local: Vec<[f64; 2]> = to_frame(origin, &corners).iter().map(|p| [p[0] as f64, p[1] as f64]).collect();
        let middle = [(local[0][0] + local[2][0]) / 2.0, (local[0][1] + local[2][1]) / 2.0];
        let half_diagonal = (local[2][0] - local[0][0]).hypot(local[2][1] - local[0][1]) / 2.0;
        if middle[0].hypot(middle[1]) < ROAD_AHEAD_M as f64 + half_diagonal {
            drivable.push(local);
        }
    }

    // Agents at every 10 Hz state over the horizon.
    let states = steps * (pdms::PLAN_DT / pdms::DT).round() as usize + 1;
    let mut objects = Vec::with_capacity(clip.num_agents);
    for a in 0..clip.num_agents {
        let first = clip.frame_agents(k)[a];
        if first[3] <= 0.0 {
            continue;
        }
        let poses: Vec<Pose> = (0..states)
            .map(|i| {
                let t = i as f64 * pdms::DT / per_frame;
                let (f0, frac) = (k + t.floor() as usize, t.fract() as f32);
                let (p, q) = (clip.frame_agents(f0)[a], clip.frame_agents((f0 + 1).min(clip.num_frames() - 1))[a]);
                let lerp = |u: f32, v: f32| u + frac * (v - u);
                let yaw = p[2] + frac * wrap32(q[2] - p[2]);
                let local = to_frame(origin, &[[lerp(p[0], q[0]), lerp(p[1], q[1]), yaw]])[0];
                [local[0] as f64, local[1] as f64, local[2] as f64]
            })
            .collect();
        objects.push(Object {
            kind: ObjectKind::Vehicle,
            footprint: Footprint { length: first[3] as f64, width: first[4] as f64 },
            poses,
        });
    }
    Ok(Scene {
        ego: Footprint { length: super::world::VEHICLE_LENGTH, width: super::world::VEHICLE_WIDTH },
        start_speed: clip.speeds[k] as f64,
        drivable,
        centerline: centre,
        objects,
    })
}

fn wrap32(a: f32) -> f32 {
    let two_pi = 2.0 * std::f32::consts::PI;
    (a + std::f32::consts::PI).rem_euclid(two_pi) - std::f32::consts::PI
}

/// A plan of `(x, y, heading)` f32 poses as the scorer's f64 poses.
pub fn plan_poses(poses: &[f32]) -> Vec<Pose> {
    poses.chunks_exact(3).map(|p| [p[0] as f64, p[1] as f64, p[2] as f64]).collect()
}

/// Progress (metres along the route) of a plan in a scene, as the scorer measures it (on the
/// tracked states).
pub fn progress_of(scene: &Scene, plan: &[Pose]) -> f64 {
    pdms::score_with_progress(scene, plan, 0.0).1
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::world::{WorldConfig, synth_clip};
    use crate::tokenize::actions::{cumulate, relative_deltas};

    #[test]
    fn the_logged_future_scores_as_a_safe_plan_and_leaving_the_road_does_not() {
        let clip = synth_clip(&WorldConfig::default(), 5, "c");
        let k = 4;
        let scene = scene_at(&clip, k, 8).unwrap();
        let deltas = relative_deltas(&clip.poses);
        let logged: Vec<f32> = cumulate(&deltas[k..k + 8]).into_iter().flatten().collect();
        let plan = plan_poses(&logged);
        let reference = progress_of(&scene, &plan);
        let pdm = pdms::score(&scene, &plan, reference);
        assert_eq!((pdm.nc, pdm.dac), (1.0, 1.0), "{pdm:?}");
        assert!((pdm.ep - 1.0).abs() < 1e-9 && reference > 5.0, "{pdm:?} {reference}");
        // 30 m to the left within 4 s: off the road.
        let off: Vec<Pose> = (1..=8).map(|i| [2.0 * i as f64, 4.0 * i as f64, 1.1]).collect();
        assert_eq!(pdms::score(&scene, &off, reference).dac, 0.0);
        assert!(scene_at(&clip, clip.num_frames() - 3, 8).is_err());
    }
}
