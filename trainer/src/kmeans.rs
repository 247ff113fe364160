//! k-means over flat `f32` points of a fixed dimension: k-means++ seeding, then Lloyd
//! iterations. Shared by the interim VQ codebook (12-value patch features) and the anchor
//! trajectories of the selection head (8 waypoints × 3). Deterministic given the RNG: each
//! point's nearest centre is independent of the others, so the thread split changes nothing.

use crate::rng::Rng;
use crate::{Error, Result};

/// The number of `dim`-value points in `points`, or an error (prefixed with `what`) if they are
/// not whole points or not all finite.
pub fn check(points: &[f32], dim: usize, what: &str) -> Result<usize> {
    if dim == 0 || !points.len().is_multiple_of(dim) {
        return Err(Error::Invalid(format!("{what}: {} values are not whole points of {dim}", points.len())));
    }
    if let Some(bad) = points.iter().find(|v| !v.is_finite()) {
        return Err(Error::Invalid(format!("{what}: the points contain {bad}")));
    }
    Ok(points.len() / dim)
}

fn sq_dist(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// Nearest centre and its squared distance; ties go to the lowest index.
pub fn nearest(centres: &[f32], dim: usize, x: &[f32]) -> (u32, f32) {
    let mut best = (0u32, f32::INFINITY);
    for (i, c) in centres.chunks_exact(dim).enumerate() {
        let d = sq_dist(c, x);
        if d < best.1 {
            best = (i as u32, d);
        }
    }
    best
}

/// Nearest centre of every point, split over threads.
pub fn assign(centres: &[f32], dim: usize, points: &[f32], labels: &mut [u32], dists: &mut [f32]) {
    let n = labels.len();
    let threads = std::thread::available_parallelism().map_or(1, |t| t.get()).min(16);
    // Below this, spawning costs more than it saves.
    let per = n.div_ceil(threads).max(4096);
    std::thread::scope(|scope| {
        for ((lab, dis), feat) in labels.chunks_mut(per).zip(dists.chunks_mut(per)).zip(points.chunks(per * dim)) {
            scope.spawn(move || {
                for ((l, d), x) in lab.iter_mut().zip(dis.iter_mut()).zip(feat.chunks_exact(dim)) {
                    (*l, *d) = nearest(centres, dim, x);
                }
            });
        }
    });
}

/// k centres of `points` (`n × dim` values, `k ≤ n`, all finite: the callers check and name
/// their own config fields): k-means++ seeding from `rng`, then Lloyd iterations until `iters` or
/// no assignment changes. A cluster that empties is re-seeded with the point currently farthest
/// from its centre, which can only lower the distortion. Returns the centres and the distortion
/// after seeding and after each iteration (non-increasing).
pub fn fit(points: &[f32], dim: usize, k: usize, iters: usize, rng: &mut Rng) -> (Vec<f32>, Vec<f64>) {
    let n = points.len() / dim;
    let point = |i: usize| &points[i * dim..(i + 1) * dim];
    let mut centres = Vec::with_capacity(k * dim);
    centres.extend_from_slice(point(rng.below(n as u64) as usize));
    let mut best: Vec<f32> = (0..n).map(|i| sq_dist(point(i), &centres[..dim])).collect();
    while centres.len() < k * dim {
        let total: f64 = best.iter().map(|&d| f64::from(d)).sum();
        let pick = if total > 0.0 {
            let target = rng.uniform() * total;
            let mut acc = 0f64;
            let mut chosen = None;
            for (i, &d) in best.iter().enumerate() {
                acc += f64::from(d);
                if acc > target && d > 0.0 {
                    chosen = Some(i);
                    break;
                }
            }
            // Rounding can leave `target` just past the end; take the last non-zero point.
            chosen.unwrap_or_else(|| best.iter().rposition(|&d| d > 0.0).unwrap_or(0))
        } else {
            // Every point already coincides with a centre: duplicates are all that is left.
            rng.below(n as u64) as usize
        };
        let start = centres.len();
        centres.extend_from_slice(point(pick));
        let new = &centres[start..];
        for (i, b) in best.iter_mut().enumerate() {
            *b = b.min(sq_dist(point(i), new));
        }
    }
    let trace = lloyd(points, dim, &mut centres, iters);
    (centres, trace)
}

/// Lloyd iterations from the given centres until `iters` or no assignment changes; returns the
/// distortion before the first and after every iteration.
pub fn lloyd(points: &[f32], dim: usize, centres: &mut [f32], iters: usize) -> Vec<f64> {
    let n = points.len() / dim;
    let k = centres.len() / dim;
    let point = |i: usize| &points[i * dim..(i + 1) * dim];
    let mut labels = vec![u32::MAX; n];
    let mut dists = vec![0f32; n];
    let mut next_labels = vec![0u32; n];
    let mut trace = Vec::with_capacity(iters + 1);
    assign(centres, dim, points, &mut next_labels, &mut dists);
    trace.push(mean(&dists));
    for _ in 0..iters {
        if next_labels == labels {
            break;
        }
        std::mem::swap(&mut labels, &mut next_labels);
        let mut sums = vec![0f64; k * dim];
        let mut counts = vec![0usize; k];
        for (i, &l) in labels.iter().enumerate() {
            let l = l as usize;
            counts[l] += 1;
            for (s, &v) in sums[l * dim..][..dim].iter_mut().zip(point(i)) {
                *s += f64::from(v);
            }
        }
        for c in 0..k {
            let centre = &mut centres[c * dim..][..dim];
            if counts[c] > 0 {
                let inv = 1.0 / counts[c] as f64;
                for (v, s) in centre.iter_mut().zip(&sums[c * dim..][..dim]) {
                    *v = (s * inv) as f32;
                }
            } else {
                // Take the worst-served point and stop it from being taken again.
                let far = dists.iter().enumerate().fold(0, |bi, (i, &d)| if d > dists[bi] { i } else { bi });
                centre.copy_from_slice(point(far));
                dists[far] = 0.0;
            }
        }
        assign(centres, dim, points, &mut next_labels, &mut dists);
        trace.push(mean(&dists));
    }
    trace
}

/// Mean of the values (0 for none).
pub fn mean(values: &[f32]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    values.iter().map(|&v| f64::from(v)).sum::<f64>() / values.len() as f64
}
