//! Data-parallel gradient exchange over the flat parameter space: every parameter's gradient
//! in walk order, concatenated (the same layout on every rank), cut into buckets of at most
//! `cluster.bucket_mib`. Every rank's loss is normalised by the global batch's denominators, so
//! the sum over ranks is the gradient of the whole global batch.
//!
//! - **Replicated** (`cluster.zero_stage = 0`): each bucket is all-reduced and written back into
//!   per-parameter gradients. The host path streams: it copies one bucket at a time out of the
//!   gradients (one parameter's host copy at a time), so the exchange holds a bucket and one
//!   parameter, never a full-model f32 vector.
//! - **Sharded** (stages 1 and 2): rank r owns part r of every bucket ([`FlatLayout::owned`]) —
//!   balanced to one element per bucket, and the very parts the all-reduce sums, so the owned
//!   sums are bit-identical to the replicated path's. Stage 1 flattens the whole gradient and
//!   reduce-scatters it bucket by bucket; stage 2 streams as the replicated path does and keeps
//!   only the owned part of each bucket ([`Collective::reduce_scatter_sum_into`]). After the
//!   owned slice is updated, [`all_gather_parameters`] fills every replica's parameters.
//!
//! The gradient norm of clipping is one function of the summed gradient for every stage (the
//! host path's): each rank's squared norm of its parts in f64, in flat order, rounded to f32,
//! the ranks' values added in rank order in f64 ([`ReducedGradients::squared_norm`]).
//!
//! **On the device** (a cuda rank whose collective reduces device buffers, `nccl`), both sharded
//! stages keep everything in tensors ([`Slice::Tensor`]): each bucket is cut out of the gradients
//! on the device and reduce-scattered there, the owned parts are the optimizer's f32 gradient,
//! and the updated slice is all-gathered bucket by bucket into the parameters — nothing crosses
//! to the host but one f32 per rank for the norm (each rank's Σ g² of its slice, summed on the
//! device in f32). The same code runs on any backend with the buckets staged through host
//! memory ([`exchange_in_tensors`]), which is how the CPU tests check it against the host path.

use std::ops::Range;

use burn::tensor::backend::Backend;
use burn::tensor::{DType, ElementConversion, Tensor, TensorData};

use super::{Collective, Parts};
use crate::Result;
use crate::model::params::{float_dtype, float_tensor, tensor_to_vec};

/// Where every parameter lies in the flat space, and its buckets and their owners.
#[derive(Clone, Debug, PartialEq)]
pub struct FlatLayout {
    /// Elements of each parameter, walk order.
    sizes: Vec<usize>,
    /// Flat offset of each parameter.
    starts: Vec<usize>,
    bucket: usize,
    world: usize,
}

/// The part of parameter `param` at `within` (its own element range), which is `flat` in the
/// flat space.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Piece {
    pub param: usize,
    pub within: Range<usize>,
    pub flat: Range<usize>,
}

impl FlatLayout {
    /// Parameters of `sizes` elements (walk order), buckets of at most `bucket_elems`, owned
    /// among `world` ranks.
    pub fn new(sizes: &[usize], bucket_elems: usize, world: usize) -> Self {
        let mut starts = Vec::with_capacity(sizes.len());
        let mut at = 0;
        for &n in sizes {
            starts.push(at);
            at += n;
        }
        FlatLayout { sizes: sizes.to_vec(), starts, bucket: bucket_elems.max(1), world: world.max(1) }
    }

    /// Elements of the flat space.
    pub fn len(&self) -> usize {
        self.starts.last().map_or(0, |s| s + self.sizes[self.sizes.len() - 1])
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn world(&self) -> usize {
        self.world
    }

    pub fn bucket_elems(&self) -> usize {
        self.bucket
    }

    /// Elements of parameter `p`.
    pub fn size(&self, p: usize) -> usize {
        self.sizes[p]
    }

    /// The buckets' flat ranges, in order (the cut of the replicated all-reduce).
    pub fn buckets(&self) -> Vec<Range<usize>> {
        let n = self.len();
        (0..n).step_by(self.bucket).map(|s| s..(s + self.bucket).min(n)).collect()
    }

    /// How a bucket splits among the ranks: the all-reduce's segments.
    pub fn parts(&self, bucket: &Range<usize>) -> Parts {
        Parts::even(bucket.len(), self.world)
    }

    /// The pieces of the parameters that `flat` covers, in order.
    pub fn pieces(&self, flat: Range<usize>) -> Vec<Piece> {
        let first = self.starts.partition_point(|&s| s <= flat.start).saturating_sub(1);
        let mut out = Vec::new();
        for p in first..self.sizes.len() {
            let (start, end) = (self.starts[p], self.starts[p] + self.sizes[p]);
            if start >= flat.end {
                break;
            }
            let (a, b) = (start.max(flat.start), end.min(flat.end));
            if a < b {
                out.push(Piece { param: p, within: a - start..b - start, flat: a..b });
            }
        }
        out
    }

    /// The flat ranges `rank` owns under a sharded optimizer: its part of every bucket.
    pub fn owned(&self, rank: usize) -> Vec<Range<usize>> {
        self.buckets()
            .into_iter()
            .map(|b| {
                let part = self.parts(&b).part(rank);
                b.start + part.start..b.start + part.end
            })
            .filter(|r| !r.is_empty())
            .collect()
    }

    /// [`FlatLayout::owned`] cut at parameter boundaries.
    pub fn owned_pieces(&self, rank: usize) -> Vec<Piece> {
        self.owned(rank).into_iter().flat_map(|r| self.pieces(r)).collect()
    }

    /// Elements `rank` owns.
    pub fn owned_len(&self, rank: usize) -> usize {
        self.owned(rank).iter().map(|r| r.len()).sum()
    }
}

/// The summed gradient a step's exchange hands to the update.
pub struct ReducedGradients<B: Backend> {
    /// Every parameter's summed gradient (replicated), or this rank's owned slice only: the
    /// owned parts of the buckets, concatenated in flat order (sharded).
    pub values: Reduced<B>,
    /// Each rank's squared norm of its parts (f64 sums in flat order, rounded to f32), when the
    /// sum passed through host buffers; `None` leaves the norm to the caller.
    pub rank_squares: Option<Vec<f32>>,
}

/// See [`ReducedGradients::values`].
pub enum Reduced<B: Backend> {
    Full(Vec<Tensor<B, 1>>),
    Shard(Slice<B>),
}

/// This rank's owned parts of the flat space, concatenated in flat order: a sharded gradient or
/// an updated parameter slice. On the host, or as one f32 tensor on the backend's device (the
/// device path of the module doc).
pub enum Slice<B: Backend> {
    Host(Vec<f32>),
    Tensor(Tensor<B, 1>),
}

impl<B: Backend> Slice<B> {
    /// Elements `at..at + n` as an f32 tensor on `device` (`n` > 0).
    pub fn range(&self, at: usize, n: usize, device: &B::Device) -> Tensor<B, 1> {
        match self {
            Slice::Host(v) => f32_tensor(v[at..at + n].to_vec(), device),
            Slice::Tensor(t) => t.clone().narrow(0, at, n),
        }
    }

    /// The values on the host (a copy off the device for [`Slice::Tensor`]).
    pub fn into_vec(self) -> Vec<f32> {
        match self {
            Slice::Host(v) => v,
            Slice::Tensor(t) => tensor_to_vec(t),
        }
    }
}

/// `values` as an f32 tensor (whatever the backend's default float type).
fn f32_tensor<B: Backend>(values: Vec<f32>, device: &B::Device) -> Tensor<B, 1> {
    let n = values.len();
    Tensor::from_data(TensorData::new(values, [n]), (device, DType::F32))
}

impl<B: Backend> ReducedGradients<B> {
    /// Σ g² over the whole summed gradient, the same value on every rank and for every stage
    /// (see the module doc); `None` when the exchange left it to the caller.
    pub fn squared_norm(&self) -> Option<f64> {
        self.rank_squares.as_ref().map(|s| s.iter().map(|&x| x as f64).sum())
    }
}

/// Σ x² in f64, in order.
fn squares(values: &[f32]) -> f64 {
    values.iter().map(|&x| (x as f64) * (x as f64)).sum()
}

/// Host copies of the gradients, one parameter at a time, consumed in flat order: what a
/// bucket copies out of the gradients without a full-model host vector. The cursor owns the
/// gradients and frees each one as soon as its host copy is made, so while the summed
/// parameters are assembled the gradients they replace shrink away, and the exchange's peak
/// above the gradients is a bucket, one parameter's host copy and one half-assembled
/// parameter, whatever the model's size (`hyworld bench memory` measures it).
struct HostCursor<B: Backend> {
    grads: Vec<Option<Tensor<B, 1>>>,
    current: Option<(usize, Vec<f32>)>,
}

impl<B: Backend> HostCursor<B> {
    fn new(grads: Vec<Tensor<B, 1>>) -> Self {
        HostCursor { grads: grads.into_iter().map(Some).collect(), current: None }
    }

    /// Append the bucket's values to `out` (cleared first).
    fn fill(&mut self, pieces: &[Piece], out: &mut Vec<f32>) {
        out.clear();
        for piece in pieces {
            if self.current.as_ref().is_none_or(|(p, _)| *p != piece.param) {
                // Drop the previous copy before making the next: one parameter at a time.
                self.current = None;
                let values = self.grads[piece.param].take().map(tensor_to_vec).unwrap_or_default();
                self.current = Some((piece.param, values));
            }
            if let Some((_, values)) = &self.current {
                out.extend_from_slice(&values[piece.within.clone()]);
            }
        }
    }
}

/// Per-parameter host buffers filled piece by piece; a parameter becomes a tensor (and its
/// buffer is freed) as soon as its last piece arrives.
struct Assembly<'d, B: Backend> {
    layout: &'d FlatLayout,
    device: &'d B::Device,
    partial: Vec<Option<(Vec<f32>, usize)>>,
    done: Vec<Option<Tensor<B, 1>>>,
}

impl<'d, B: Backend> Assembly<'d, B> {
    fn new(layout: &'d FlatLayout, device: &'d B::Device) -> Self {
        let n = layout.sizes.len();
        Assembly { layout, device, partial: (0..n).map(|_| None).collect(), done: (0..n).map(|_| None).collect() }
    }

    /// The bucket's values (`values[i]` is flat element `pieces[0].flat.start + i`) into their
    /// parameters.
    fn put(&mut self, pieces: &[Piece], values: &[f32]) {
        let base = pieces.first().map_or(0, |p| p.flat.start);
        for piece in pieces {
            let size = self.layout.sizes[piece.param];
            let src = &values[piece.flat.start - base..piece.flat.end - base];
            if piece.within.len() == size {
                self.done[piece.param] = Some(float_tensor(src.to_vec(), [size], self.device));
                continue;
            }
            let (buffer, filled) = self.partial[piece.param].get_or_insert_with(|| (vec![0.0; size], 0));
            buffer[piece.within.clone()].copy_from_slice(src);
            *filled += piece.within.len();
            if *filled == size {
                let (buffer, _) = self.partial[piece.param].take().unwrap_or_default();
                self.done[piece.param] = Some(float_tensor(buffer, [size], self.device));
            }
        }
    }

    fn finish(self) -> Vec<Tensor<B, 1>> {
        let device = self.device;
        self.done
            .into_iter()
            .zip(&self.layout.sizes)
            .map(|(t, &n)| t.unwrap_or_else(|| float_tensor(vec![0.0; n], [n], device)))
            .collect()
    }
}

/// Sum `grads` (walk order, this rank's) over the group as `zero_stage` says.
pub fn exchange_gradients<B: Backend>(
    collective: &mut dyn Collective,
    layout: &FlatLayout,
    zero_stage: u8,
    grads: Vec<Tensor<B, 1>>,
    device: &B::Device,
) -> Result<ReducedGradients<B>> {
    match zero_stage {
        0 => all_reduce_gradients(collective, layout, grads, device),
        _ if collective.device_reduce().is_some() => exchange_in_tensors(collective, layout, grads),
        1 => reduce_scatter_flat(collective, layout, grads),
        _ => reduce_scatter_streamed(collective, layout, grads),
    }
}

/// The replicated exchange: every bucket all-reduced (on the GPU in one buffer, for a cuda rank
/// whose collective reduces device buffers), every rank ends with the whole sum.
pub fn all_reduce_gradients<B: Backend>(
    collective: &mut dyn Collective,
    layout: &FlatLayout,
    grads: Vec<Tensor<B, 1>>,
    device: &B::Device,
) -> Result<ReducedGradients<B>> {
    #[cfg(feature = "cuda")]
    let grads = match super::device::all_reduce_on_device(collective, grads)? {
        Ok(reduced) => return Ok(ReducedGradients { values: Reduced::Full(reduced), rank_squares: None }),
        Err(grads) => grads,
    };
    let world = layout.world;
    let mut cursor = HostCursor::new(grads);
    let mut assembly = Assembly::<B>::new(layout, device);
    let mut rank_squares = vec![0.0f64; world];
    let mut bucket = Vec::with_capacity(layout.bucket.min(layout.len()));
    for range in layout.buckets() {
        let pieces = layout.pieces(range.clone());
        cursor.fill(&pieces, &mut bucket);
        let parts = layout.parts(&range);
        collective.all_reduce_sum_parts(&mut bucket, &parts)?;
        for (r, sq) in rank_squares.iter_mut().enumerate() {
            *sq += squares(&bucket[parts.part(r)]);
        }
        assembly.put(&pieces, &bucket);
    }
    drop(cursor);
    Ok(ReducedGradients {
        values: Reduced::Full(assembly.finish()),
        rank_squares: Some(rank_squares.into_iter().map(|s| s as f32).collect()),
    })
}

/// Stage 1: the whole gradient flattened on the host, then reduce-scattered bucket by bucket.
fn reduce_scatter_flat<B: Backend>(
    collective: &mut dyn Collective,
    layout: &FlatLayout,
    grads: Vec<Tensor<B, 1>>,
) -> Result<ReducedGradients<B>> {
    let mut flat = Vec::with_capacity(layout.len());
    for g in grads {
        flat.extend(tensor_to_vec(g));
    }
    let rank = collective.rank();
    let mut shard = Vec::with_capacity(layout.owned_len(rank));
    for range in layout.buckets() {
        let parts = layout.parts(&range);
        let bucket = &mut flat[range];
        collective.reduce_scatter_sum_parts(bucket, &parts)?;
        shard.extend_from_slice(&bucket[parts.part(rank)]);
    }
    shard_result(collective, shard)
}

/// Stage 2: bucket by bucket, copied out of the gradients, reduce-scattered into the rank's
/// shard; the rest of each bucket is dropped at once.
fn reduce_scatter_streamed<B: Backend>(
    collective: &mut dyn Collective,
    layout: &FlatLayout,
    grads: Vec<Tensor<B, 1>>,
) -> Result<ReducedGradients<B>> {
    let rank = collective.rank();
    let mut shard = vec![0.0f32; layout.owned_len(rank)];
    let mut cursor = HostCursor::new(grads);
    let mut bucket = Vec::with_capacity(layout.bucket.min(layout.len()));
    let mut at = 0;
    for range in layout.buckets() {
        let pieces = layout.pieces(range.clone());
        cursor.fill(&pieces, &mut bucket);
        let parts = layout.parts(&range);
        let own = parts.part(rank).len();
        collective.reduce_scatter_sum_into(&mut bucket, &parts, &mut shard[at..at + own])?;
        at += own;
    }
    drop(cursor);
    shard_result(collective, shard)
}

/// The shard, and every rank's squared norm of its shard (an all-gather of one f32 each).
fn shard_result<B: Backend>(collective: &mut dyn Collective, shard: Vec<f32>) -> Result<ReducedGradients<B>> {
    let squares = squares(&shard) as f32;
    Ok(ReducedGradients {
        values: Reduced::Shard(Slice::Host(shard)),
        rank_squares: Some(gather_rank_squares(collective, squares)?),
    })
}

/// Every rank's `squares`, in rank order (an all-gather of one f32 each).
fn gather_rank_squares(collective: &mut dyn Collective, squares: f32) -> Result<Vec<f32>> {
    let (rank, world) = (collective.rank(), collective.world_size());
    let mut rank_squares = vec![0.0f32; world];
    rank_squares[rank] = squares;
    collective.all_gather_parts(&mut rank_squares, &Parts::from_lens(&vec![1; world]))?;
    Ok(rank_squares)
}

/// Both sharded stages with the gradient kept in tensors (the module doc's device path): bucket
/// by bucket, the bucket's pieces are cut out of the gradients, reduce-scattered (on the device
/// where the collective can, else staged through host memory), and only the owned part is kept;
/// each gradient is dropped once its last piece is cut. The owned parts, concatenated, are the
/// shard; each rank's Σ g² of it is summed in f32 on its device.
pub fn exchange_in_tensors<B: Backend>(
    collective: &mut dyn Collective,
    layout: &FlatLayout,
    grads: Vec<Tensor<B, 1>>,
) -> Result<ReducedGradients<B>> {
    let device = match grads.first() {
        Some(g) => g.device(),
        None => return shard_result(collective, Vec::new()),
    };
    let mut grads: Vec<Option<Tensor<B, 1>>> = grads.into_iter().map(Some).collect();
    let mut owned = Vec::new();
    for range in layout.buckets() {
        let pieces = layout.pieces(range.clone());
        let mut cut = Vec::with_capacity(pieces.len());
        for piece in &pieces {
            let whole = grads[piece.param].as_ref().expect("a gradient is dropped after its last piece").clone();
            cut.push(if piece.within.len() == layout.size(piece.param) {
                whole
            } else {
                whole.narrow(0, piece.within.start, piece.within.len())
            });
            if piece.within.end == layout.size(piece.param) {
                grads[piece.param] = None;
            }
        }
        let parts = layout.parts(&range);
        if let Some(part) = reduce_scatter_tensors(collective, cut, &parts, &device)? {
            owned.push(part);
        }
    }
    drop(grads);
    let shard = if owned.is_empty() { f32_tensor(Vec::new(), &device) } else { Tensor::cat(owned, 0) };
    let squares = if shard.dims()[0] == 0 {
        0.0
    } else {
        (shard.clone() * shard.clone()).sum().into_scalar().elem::<f64>() as f32
    };
    Ok(ReducedGradients {
        values: Reduced::Shard(Slice::Tensor(shard)),
        rank_squares: Some(gather_rank_squares(collective, squares)?),
    })
}

/// This rank's part of the bucket `cut` (its pieces in order) summed over the group, f32;
/// `None` when the part is empty.
fn reduce_scatter_tensors<B: Backend>(
    collective: &mut dyn Collective,
    cut: Vec<Tensor<B, 1>>,
    parts: &Parts,
    device: &B::Device,
) -> Result<Option<Tensor<B, 1>>> {
    let own = parts.part(collective.rank()).len();
    #[cfg(feature = "cuda")]
    let cut = match super::device::reduce_scatter_on_device(collective, cut, parts)? {
        Ok(part) => return Ok((own > 0).then_some(part)),
        Err(cut) => cut,
    };
    let mut bucket: Vec<f32> = Vec::with_capacity(parts.len());
    for t in cut {
        bucket.extend(tensor_to_vec(t));
    }
    let mut out = vec![0.0f32; own];
    collective.reduce_scatter_sum_into(&mut bucket, parts, &mut out)?;
    Ok((own > 0).then(|| f32_tensor(out, device)))
}

/// The whole bucket from every rank's part (this rank's `mine`, `None` when empty), f32.
fn all_gather_tensors<B: Backend>(
    collective: &mut dyn Collective,
    mine: Option<Tensor<B, 1>>,
    parts: &Parts,
    device: &B::Device,
) -> Result<Tensor<B, 1>> {
    #[cfg(feature = "cuda")]
    let mine = {
        let t = mine.unwrap_or_else(|| f32_tensor(Vec::new(), device));
        match super::device::all_gather_on_device(collective, t, parts)? {
            Ok(bucket) => return Ok(bucket),
            Err(t) => Some(t),
        }
    };
    let mine = mine.map(tensor_to_vec).unwrap_or_default();
    let mut bucket = vec![0.0f32; parts.len()];
    collective.all_gather_from(&mine, parts, &mut bucket)?;
    Ok(f32_tensor(bucket, device))
}

/// Every parameter's new values, from every rank's updated slice (`mine`: this rank's owned
/// parts, concatenated in flat order), bucket by bucket: walk-order tensors for every replica,
/// in the backend's float type. A [`Slice::Tensor`] is gathered in tensors (on the device where
/// the collective can), a host slice through host buffers.
pub fn all_gather_parameters<B: Backend>(
    collective: &mut dyn Collective,
    layout: &FlatLayout,
    mine: Slice<B>,
    device: &B::Device,
) -> Result<Vec<Tensor<B, 1>>> {
    let mine = match mine {
        Slice::Host(mine) => return all_gather_on_host(collective, layout, &mine, device),
        Slice::Tensor(mine) => mine,
    };
    let rank = collective.rank();
    let mut pending: Vec<Vec<Tensor<B, 1>>> = (0..layout.sizes.len()).map(|_| Vec::new()).collect();
    let mut done: Vec<Option<Tensor<B, 1>>> = (0..layout.sizes.len()).map(|_| None).collect();
    let mut at = 0;
    for range in layout.buckets() {
        let parts = layout.parts(&range);
        let own = parts.part(rank).len();
        let part = (own > 0).then(|| mine.clone().narrow(0, at, own));
        at += own;
        let bucket = all_gather_tensors(collective, part, &parts, device)?;
        for piece in layout.pieces(range.clone()) {
            let size = layout.size(piece.param);
            let values = if piece.within.len() == range.len() {
                bucket.clone()
            } else {
                bucket.clone().narrow(0, piece.flat.start - range.start, piece.within.len())
            };
            pending[piece.param].push(values);
            if piece.within.end == size {
                let pieces = std::mem::take(&mut pending[piece.param]);
                let whole =
                    if pieces.len() == 1 { pieces.into_iter().next().expect("one") } else { Tensor::cat(pieces, 0) };
                done[piece.param] = Some(whole.cast(float_dtype::<B>()));
            }
        }
    }
    Ok(done
        .into_iter()
        .zip(&layout.sizes)
        .map(|(t, &n)| t.unwrap_or_else(|| float_tensor(vec![0.0; n], [n], device)))
        .collect())
}

/// [`all_gather_parameters`] of a host slice, through host buffers.
fn all_gather_on_host<B: Backend>(
    collective: &mut dyn Collective,
    layout: &FlatLayout,
    mine: &[f32],
    device: &B::Device,
) -> Result<Vec<Tensor<B, 1>>> {
    let rank = collective.rank();
    let mut assembly = Assembly::<B>::new(layout, device);
    let mut bucket = Vec::new();
    let mut at = 0;
    for range in layout.buckets() {
        let parts = layout.parts(&range);
        let own = parts.part(rank).len();
        bucket.clear();
        bucket.resize(range.len(), 0.0);
        collective.all_gather_from(&mine[at..at + own], &parts, &mut bucket)?;
        at += own;
        assembly.put(&layout.pieces(range), &bucket);
    }
    Ok(assembly.finish())
}

/// Bus bandwidth of an all-reduce of `bytes` over `world` ranks that took `seconds`:
/// algbw · 2(n − 1)/n, in GB/s (nccl-tests' convention).
pub fn all_reduce_busbw_gbps(bytes: usize, world: usize, seconds: f64) -> f64 {
    bytes as f64 * 2.0 * (world - 1) as f64 / world as f64 / seconds.max(1e-9) / 1e9
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_pieces_and_owners_cover_the_flat_space_once() {
        let layout = FlatLayout::new(&[5, 1, 7, 3], 4, 3);
        assert_eq!(layout.len(), 16);
        assert_eq!(layout.buckets(), vec![0..4, 4..8, 8..12, 12..16]);
        assert_eq!(
            layout.pieces(4..8),
            vec![
                Piece { param: 0, within: 4..5, flat: 4..5 },
                Piece { param: 1, within: 0..1, flat: 5..6 },
                Piece { param: 2, within: 0..2, flat: 6..8 },
            ]
        );
        let mut seen = vec![0; 16];
        for r in 0..3 {
            for range in layout.owned(r) {
                range.for_each(|i| seen[i] += 1);
            }
            let pieces: usize = layout.owned_pieces(r).iter().map(|p| p.within.len()).sum();
            assert_eq!(pieces, layout.owned_len(r));
        }
        assert!(seen.iter().all(|&c| c == 1), "{seen:?}");
        // Every bucket of 4 splits 1 / 1 / 2 among 3 ranks (the all-reduce's segments).
        assert_eq!(layout.owned(2), vec![2..4, 6..8, 10..12, 14..16]);
    }
}
