//! A logged clip at one frame, as the PDM scorer sees it: the road (the ego-direction and the
//! oncoming lanes: all of it is road, as in NAVSIM's drivable area) and the junctions' cross
//! streets as the drivable area, the road centreline (the route, through junction turns) as the
//! route, the other vehicles' boxes at 10 Hz over the horizon, all in
//! the ego frame of that frame. Used to score anchor trajectories for the selection head's
//! target and to evaluate plans.
//!
//! The ego box is the clip's (`Clip::ego`: by default the built-in world's car centred on the
//! logged pose, the rear axle; converted clips may put its centre ahead of the axle). An agent
//! is in the scene only at the states where the log has it (`agents_present`).
//!
//! Approximation, stated: the agents' 10 Hz poses are linear interpolations of the 2 Hz log;
//! a state between two log frames has a box only if the agent is present at both.

use super::clip::{AGENT_CROSSING, Clip};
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
    let last_frame = clip.num_frames() - 1;
    for a in 0..clip.num_agents {
        // Its box from the first frame of the horizon where it is in the scene.
        let Some(first) = (k..=frames_needed).find(|&f| clip.present(f, a)).map(|f| clip.frame_agents(f)[a]) else {
            continue;
        };
        if first[3] <= 0.0 {
            continue;
        }
        let mut present = Vec::with_capacity(states);
        let poses: Vec<Pose> = (0..states)
            .map(|i| {
                let t = i as f64 * pdms::DT / per_frame;
                let (f0, frac) = (k + t.floor() as usize, t.fract() as f32);
                let f1 = (f0 + 1).min(last_frame);
                // Between two log frames only if it is in both: no box across an absent frame.
                present.push(clip.present(f0, a) && (frac == 0.0 || clip.present(f1, a)));
                let (p, q) = (clip.frame_agents(f0)[a], clip.frame_agents(f1)[a]);
                let lerp = |u: f32, v: f32| u + frac * (v - u);
                let yaw = p[2] + frac * wrap32(q[2] - p[2]);
                let local = to_frame(origin, &[[lerp(p[0], q[0]), lerp(p[1], q[1]), yaw]])[0];
                [local[0] as f64, local[1] as f64, local[2] as f64]
            })
            .collect();
        objects.push(Object {
            kind: if clip.agent_kinds[a] == AGENT_CROSSING { ObjectKind::Crossing } else { ObjectKind::Vehicle },
            footprint: Footprint { length: first[3] as f64, width: first[4] as f64 },
            poses,
            // Always present is said by an empty list, as for objects of other sources.
            present: if present.contains(&false) { present } else { Vec::new() },
        });
    }
    Ok(Scene {
        ego: Footprint { length: clip.ego.length, width: clip.ego.width },
        ego_centre_ahead: clip.ego.rear_axle_to_centre,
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

    /// A world clip with at least one agent, and a frame of it with 8 steps ahead.
    fn clip_with_agents() -> (Clip, usize) {
        let clip =
            (0..50).map(|seed| synth_clip(&WorldConfig::default(), seed, "c")).find(|c| c.num_agents >= 2).unwrap();
        (clip, 4)
    }

    #[test]
    fn an_agent_absent_at_a_frame_has_no_box_there_nor_across_it() {
        let (mut clip, k) = clip_with_agents();
        let everywhere = scene_at(&clip, k, 8).unwrap();
        assert!(everywhere.objects.iter().all(|o| o.present.is_empty()));
        // Agent 0 is not in the log at frame k + 2 (1 s ahead, state 10).
        let a = clip.num_agents;
        clip.agents_present[(k + 2) * a] = false;
        let scene = scene_at(&clip, k, 8).unwrap();
        let present = &scene.objects[0].present;
        assert_eq!(present.len(), 41);
        // States 5 (frame k + 1 exactly) and 15 (k + 3) are logged; 6..=14 lie between a frame
        // and the absent one, or on it.
        let expected: Vec<bool> = (0..41).map(|i| !(6..=14).contains(&i)).collect();
        assert_eq!(present, &expected);
        // Its other states and the other agents are as before.
        assert_eq!(scene.objects[0].poses, everywhere.objects[0].poses);
        assert_eq!(scene.objects[1..], everywhere.objects[1..]);
        // Absent over the whole horizon: not in the scene at all; absent at frame k only: its
        // box comes from the first frame it is in.
        for f in k..clip.num_frames() {
            clip.agents_present[f * a] = false;
        }
        assert_eq!(scene_at(&clip, k, 8).unwrap().objects.len(), everywhere.objects.len() - 1);
        for f in k + 1..clip.num_frames() {
            clip.agents_present[f * a] = true;
        }
        let late = scene_at(&clip, k, 8).unwrap();
        assert_eq!(late.objects[0].footprint, everywhere.objects[0].footprint);
        assert_eq!(late.objects[0].present[..6], [false, false, false, false, false, true]);
    }

    #[test]
    fn crossing_agents_are_crossing_objects_and_the_ego_box_is_the_clips() {
        let (mut clip, k) = clip_with_agents();
        let scene = scene_at(&clip, k, 8).unwrap();
        assert!(scene.objects.iter().all(|o| o.kind == ObjectKind::Vehicle));
        assert_eq!(scene.ego, Footprint { length: 4.5, width: 1.9 });
        assert_eq!(scene.ego_centre_ahead, 0.0);
        clip.agent_kinds[1] = crate::sim::clip::AGENT_CROSSING;
        clip.ego = crate::sim::clip::EgoBox { length: 4.9, width: 2.1, rear_axle_to_centre: 1.4 };
        let scene = scene_at(&clip, k, 8).unwrap();
        assert_eq!(scene.objects[1].kind, ObjectKind::Crossing);
        assert_eq!(scene.objects[0].kind, ObjectKind::Vehicle);
        assert_eq!((scene.ego, scene.ego_centre_ahead), (Footprint { length: 4.9, width: 2.1 }, 1.4));
    }
}
