//! The host side of the flash attention (`flash.rs`), kept free of any GPU type so that the CPU
//! tests reach it: the tile sizes and shared-memory strides a head dim gets, the shared memory
//! each kernel needs, the per-tile mask classes the kernels skip or read the mask by, and an
//! f64 reference of the attention and its three input gradients (what `bench kernels` checks
//! the kernels against).
//!
//! The attention is softmax(scale · q·kᵀ, masked) · v over q [b, h, sq, d] and k, v
//! [b, kv, sk, d], query head `i` reading key/value head `i / (h / kv)` (burn's `repeat_kv`
//! order), with a bool mask [b or 1, sq, sk] that is true where a query must not see a key.
//! A query row that sees no key at all gets output 0 and no gradient (the explicit form's −1e9
//! bias makes such a row a uniform average instead; no call site of the model has one).

/// How a (query tile, key tile) block of the mask reads: every key visible, every key blocked
/// (the kernels skip the block), or some of each (the kernels read the mask there).
pub const TILE_OPEN: u32 = 0;
pub const TILE_MIXED: u32 = 1;
pub const TILE_BLOCKED: u32 = 2;

/// Tile sizes and shared-memory strides of one head dim, for the plane/shared-memory kernels
/// (`cmma` false) or the matrix-unit ones (true). Strides are in elements.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct FlashPlan {
    /// Query rows per tile.
    pub br: usize,
    /// Keys per tile.
    pub bc: usize,
    /// Head dim.
    pub d: usize,
    /// Row stride of the q/k/v/dO tiles ([rows][d], input dtype).
    pub ld: usize,
    /// Row stride of the f32 accumulators ([rows][d]: O, dQ, dK, dV).
    pub la: usize,
    /// Row stride of the f32 score tiles ([br][bc]: S, dP).
    pub lss: usize,
    /// Row stride of the probability tiles ([br][bc], input dtype: P, dS).
    pub lps: usize,
    /// Units per cube: `br · rows_per_unit` with 4 units on each row in the softmax phase.
    pub threads: usize,
    /// Matrix-unit (cmma, 16×16×16) products instead of the units' own loops.
    pub cmma: bool,
    /// The softmax's row max and row sum over a row's 4 units by plane shuffles; `false` (a
    /// device without plane operations, as cubecl-wgpu declares every CPU adapter such as Mesa's
    /// lavapipe) exchanges them through `threads` f32 of shared memory instead, adding in the same
    /// order, so both forms give the same bits.
    pub shuffles: bool,
}

/// Units sharing one score row in the softmax phase (a power of two within a plane).
pub const UNITS_PER_ROW: usize = 4;

impl FlashPlan {
    /// The largest tiles (64, then 32, then 16) whose kernels all fit `max_shared_bytes`, for
    /// inputs of `elem_bytes` (2: bf16/f16, 4: f32). None when the head dim cannot be taken:
    /// 0, above 256, or (cmma) not a multiple of 16 or an f32 input. `shuffles`: the row
    /// reductions by plane shuffles or through shared memory ([`FlashPlan::shuffles`]).
    pub fn new(
        head_dim: usize,
        elem_bytes: usize,
        cmma: bool,
        shuffles: bool,
        max_shared_bytes: usize,
    ) -> Option<Self> {
        if head_dim == 0 || head_dim > 256 || (cmma && (head_dim % 16 != 0 || elem_bytes != 2)) {
            return None;
        }
        [64, 32, 16]
            .into_iter()
            .map(|tile| Self::with_tile(head_dim, elem_bytes, cmma, shuffles, tile))
            .find(|plan| plan.max_shared_bytes(elem_bytes) <= max_shared_bytes)
    }

    fn with_tile(d: usize, elem_bytes: usize, cmma: bool, shuffles: bool, tile: usize) -> Self {
        let (ld, la, lss, lps) = if cmma {
            // wmma: 16-bit operand strides a multiple of 8 elements, f32 ones of 4; the padding
            // staggers the rows over the shared-memory banks.
            (d + 8, d + 4, tile + 4, tile + 8)
        } else {
            // The units' loops read k/v rows across units: an odd word stride keeps each unit
            // of a plane on its own bank.
            let odd = if elem_bytes == 2 { 2 } else { 1 };
            (d + odd, d, tile + 1, tile + odd)
        };
        FlashPlan { br: tile, bc: tile, d, ld, la, lss, lps, threads: tile * UNITS_PER_ROW, cmma, shuffles }
    }

    /// Shared memory of the forward kernel: q, k, v tiles, S (f32), P, O (f32), and without
    /// shuffles one f32 per unit for the row reductions.
    pub fn forward_shared_bytes(&self, elem_bytes: usize) -> usize {
        let operands = (self.br + 2 * self.bc) * self.ld * elem_bytes;
        let rows = if self.shuffles { 0 } else { self.threads * 4 };
        operands + self.br * self.lss * 4 + self.br * self.lps * elem_bytes + self.br * self.la * 4 + rows
    }

    /// Shared memory of the dQ kernel: q, dO, k, v tiles, S and dP (f32), dS, dQ (f32).
    pub fn dq_shared_bytes(&self, elem_bytes: usize) -> usize {
        let operands = (2 * self.br + 2 * self.bc) * self.ld * elem_bytes;
        operands + 2 * self.br * self.lss * 4 + self.br * self.lps * elem_bytes + self.br * self.la * 4
    }

    /// Shared memory of the dK/dV kernel: k, v, q, dO tiles, S and dP (f32), P and dS, dK and
    /// dV (f32).
    pub fn dkv_shared_bytes(&self, elem_bytes: usize) -> usize {
        let operands = (2 * self.br + 2 * self.bc) * self.ld * elem_bytes;
        operands + 2 * self.br * self.lss * 4 + 2 * self.br * self.lps * elem_bytes + 2 * self.bc * self.la * 4
    }

    pub fn max_shared_bytes(&self, elem_bytes: usize) -> usize {
        self.forward_shared_bytes(elem_bytes)
            .max(self.dq_shared_bytes(elem_bytes))
            .max(self.dkv_shared_bytes(elem_bytes))
    }

    /// Query tiles and key tiles covering `sq` queries and `sk` keys (the last ones partial).
    pub fn tiles(&self, sq: usize, sk: usize) -> (usize, usize) {
        (sq.div_ceil(self.br), sk.div_ceil(self.bc))
    }
}

/// Query rows per cube of the CUDA C kernels (`flash.cu`, through NVRTC) at one head dim: the
/// forward's and dQ's, 16 per warp slice over 4 warps. Two slices a warp (128 rows) make every
/// K and V fragment read from shared memory feed two products, but measured slower everywhere
/// (round 25 of docs/perf.md, H100, bench shape: forward + backward 2.72 ms at 64 rows, 2.80
/// with the forward at 128, 3.10 with dQ at 128; at d 128 2.73 against 2.81): the 128-row
/// forward holds 244 registers a unit and stalls on instruction fetch, and at d 128 ptxas
/// spills. So both default to 64; the dK/dV kernel always takes 64 keys. flash.cu takes these
/// as -D options ([`NvrtcRows::defines`]); the host sizes grids and shared memory by them, and
/// tests/flash_emulated.rs runs the same. `HYWORLD_FLASH_ROWS` overrides them, so a GPU round
/// can compare the choices.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct NvrtcRows {
    pub forward: usize,
    pub dq: usize,
}

/// Head dims the CUDA C kernels are built for.
pub const NVRTC_HEAD_DIMS: [usize; 2] = [64, 128];

impl NvrtcRows {
    /// The rows at head dim `d`: the defaults below, or what `HYWORLD_FLASH_ROWS` sets (read
    /// once per process; for tuning on a GPU without a rebuild, see [`NvrtcRows::parse`]).
    pub fn for_head_dim(d: usize) -> Self {
        static CHOSEN: std::sync::OnceLock<[NvrtcRows; 2]> = std::sync::OnceLock::new();
        let chosen = CHOSEN.get_or_init(|| {
            Self::parse(&std::env::var("HYWORLD_FLASH_ROWS").unwrap_or_default())
                .unwrap_or_else(|e| panic!("{e} (trainer/src/model/kernels/flash_plan.rs)"))
        });
        if d == 64 { chosen[0] } else { chosen[1] }
    }

    /// The rows at head dims 64 and 128 from `HYWORLD_FLASH_ROWS`'s value: comma-separated
    /// `forward64=R`, `dq64=R`, `forward128=R`, `dq128=R` with R 64 or 128 (one or two 16-row
    /// slices a warp); what it leaves out keeps its default (64). The error names the entry it
    /// cannot take.
    pub fn parse(value: &str) -> Result<[NvrtcRows; 2], String> {
        let mut rows = [NvrtcRows { forward: 64, dq: 64 }; 2];
        for entry in value.split(',').map(str::trim).filter(|e| !e.is_empty()) {
            let bad =
                || format!("HYWORLD_FLASH_ROWS: {entry:?} (expected forward64, dq64, forward128 or dq128 = 64 or 128)");
            let (key, n) = entry.split_once('=').ok_or_else(bad)?;
            let n: usize = n.trim().parse().map_err(|_| bad())?;
            if n != 64 && n != 128 {
                return Err(bad());
            }
            match key.trim() {
                "forward64" => rows[0].forward = n,
                "dq64" => rows[0].dq = n,
                "forward128" => rows[1].forward = n,
                "dq128" => rows[1].dq = n,
                _ => return Err(bad()),
            }
        }
        Ok(rows)
    }

    /// The `-D` options flash.cu is compiled with.
    pub fn defines() -> Vec<String> {
        Self::defines_of(NVRTC_HEAD_DIMS.map(Self::for_head_dim))
    }

    /// The `-D` options for the rows `rows` at head dims 64 and 128.
    pub fn defines_of(rows: [NvrtcRows; 2]) -> Vec<String> {
        NVRTC_HEAD_DIMS
            .iter()
            .zip(rows)
            .flat_map(|(d, rows)| {
                [format!("-DFORWARD_ROWS_{d}={}", rows.forward), format!("-DDQ_ROWS_{d}={}", rows.dq)]
            })
            .collect()
    }

    /// Dynamic shared memory of each kernel with these rows at head dim `d` (bf16 rows padded
    /// by 8 elements), as flash.cu lays it out (the only statement of its size: the launches and
    /// the host emulation's block take it from here): the forward's Q rows and two K and two V
    /// tiles; dQ's Q and dO rows and the same; dK/dV's K and V tiles and two buffers of a query
    /// tile's Q and dO rows and their lse and D (f32).
    pub fn shared_bytes(&self, d: usize) -> NvrtcShared {
        let (row_bytes, tile) = ((d + 8) * 2, 64);
        NvrtcShared {
            forward: (self.forward + 4 * tile) * row_bytes,
            dq: (2 * self.dq + 4 * tile) * row_bytes,
            dkv: (2 * tile + 4 * tile) * row_bytes + 4 * tile * 4,
        }
    }
}

/// Bytes of dynamic shared memory per cube of the CUDA C kernels ([`NvrtcRows::shared_bytes`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct NvrtcShared {
    pub forward: usize,
    pub dq: usize,
    pub dkv: usize,
}

impl NvrtcShared {
    /// The most any of the three kernels takes.
    pub fn max(&self) -> usize {
        self.forward.max(self.dq).max(self.dkv)
    }
}

/// The class ([`TILE_OPEN`], [`TILE_MIXED`], [`TILE_BLOCKED`]) of every (query tile, key tile)
/// block of a row-major bool mask [mb, sq, sk], as [mb, sq/br, sk/bc] (rounded up): what the
/// device kernel `flash_tile_classes` computes, here for the tests.
pub fn tile_classes(mask: &[bool], mb: usize, sq: usize, sk: usize, br: usize, bc: usize) -> Vec<u32> {
    assert_eq!(mask.len(), mb * sq * sk, "mask [mb, sq, sk]");
    let (nqt, nkt) = (sq.div_ceil(br), sk.div_ceil(bc));
    let mut classes = Vec::with_capacity(mb * nqt * nkt);
    for m in 0..mb {
        for qt in 0..nqt {
            for kt in 0..nkt {
                let (rows, cols) = (qt * br..(qt * br + br).min(sq), kt * bc..(kt * bc + bc).min(sk));
                let total = rows.len() * cols.len();
                let blocked = rows
                    .flat_map(|i| cols.clone().map(move |j| (i, j)))
                    .filter(|&(i, j)| mask[(m * sq + i) * sk + j])
                    .count();
                classes.push(match blocked {
                    0 => TILE_OPEN,
                    n if n == total => TILE_BLOCKED,
                    _ => TILE_MIXED,
                });
            }
        }
    }
    classes
}

/// Sizes of one attention: q [b, h, sq, d], k/v [b, kv, sk, d], mask [mb, sq, sk] (mb 1 or b).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AttentionDims {
    pub b: usize,
    pub h: usize,
    pub kv: usize,
    pub sq: usize,
    pub sk: usize,
    pub d: usize,
    pub mb: usize,
}

/// The attention's output, per-row log-sum-exp of the scaled scores, and its input gradients
/// for the output gradient `grad`, all in f64 on row-major host buffers.
pub struct AttentionReference {
    pub o: Vec<f64>,
    pub lse: Vec<f64>,
    pub dq: Vec<f64>,
    pub dk: Vec<f64>,
    pub dv: Vec<f64>,
}

/// softmax(q·kᵀ/√d over the visible keys) · v and its gradients, in f64. A row that sees no
/// key has output 0, log-sum-exp −∞ and no gradient.
pub fn reference(
    dims: AttentionDims,
    q: &[f64],
    k: &[f64],
    v: &[f64],
    mask: &[bool],
    grad: &[f64],
) -> AttentionReference {
    let AttentionDims { b, h, kv, sq, sk, d, mb } = dims;
    assert!(kv > 0 && h % kv == 0 && (mb == 1 || mb == b), "{dims:?}");
    assert_eq!(q.len(), b * h * sq * d);
    assert_eq!(k.len(), b * kv * sk * d);
    assert_eq!(v.len(), k.len());
    assert_eq!(mask.len(), mb * sq * sk);
    assert_eq!(grad.len(), q.len());
    let groups = h / kv;
    let scale = 1.0 / (d as f64).sqrt();
    let mut out = AttentionReference {
        o: vec![0.0; q.len()],
        lse: vec![f64::NEG_INFINITY; b * h * sq],
        dq: vec![0.0; q.len()],
        dk: vec![0.0; k.len()],
        dv: vec![0.0; v.len()],
    };
    let dot = |x: &[f64], y: &[f64]| x.iter().zip(y).map(|(a, b)| a * b).sum::<f64>();
    let mut p = vec![0.0; sk];
    for bi in 0..b {
        let m = if mb == 1 { 0 } else { bi };
        for hi in 0..h {
            let kvi = hi / groups;
            let kv_row = |j: usize| ((bi * kv + kvi) * sk + j) * d;
            for i in 0..sq {
                let qi = ((bi * h + hi) * sq + i) * d;
                let visible: Vec<usize> = (0..sk).filter(|&j| !mask[(m * sq + i) * sk + j]).collect();
                if visible.is_empty() {
                    continue;
                }
                let scores: Vec<f64> =
                    visible.iter().map(|&j| scale * dot(&q[qi..qi + d], &k[kv_row(j)..kv_row(j) + d])).collect();
                let max = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let lse = max + scores.iter().map(|s| (s - max).exp()).sum::<f64>().ln();
                out.lse[(bi * h + hi) * sq + i] = lse;
                for (&j, s) in visible.iter().zip(&scores) {
                    p[j] = (s - lse).exp();
                    for c in 0..d {
                        out.o[qi + c] += p[j] * v[kv_row(j) + c];
                    }
                }
                // dS = P ⊙ (dP − rowsum(dO ⊙ O)), dP = dO · vᵀ.
                let g = &grad[qi..qi + d];
                let delta = dot(g, &out.o[qi..qi + d]);
                for &j in &visible {
                    let kj = kv_row(j);
                    let ds = p[j] * (dot(g, &v[kj..kj + d]) - delta);
                    for c in 0..d {
                        out.dq[qi + c] += scale * ds * k[kj + c];
                        out.dk[kj + c] += scale * ds * q[qi + c];
                        out.dv[kj + c] += p[j] * g[c];
                    }
                }
            }
        }
    }
    out
}

/// A row-major bool mask [mb, sq, sk] of the model's kinds: causal (with queries aligned to the
/// last `sq` keys when sq < sk), key padding at each batch row's `lengths` (keys at or beyond
/// it blocked), and the action expert's block (keys in `[lengths[b], hole_end)` blocked, every
/// key from `hole_end` on visible).
pub fn build_mask(
    mb: usize,
    sq: usize,
    sk: usize,
    causal: bool,
    lengths: Option<&[usize]>,
    hole_end: Option<usize>,
) -> Vec<bool> {
    let mut mask = Vec::with_capacity(mb * sq * sk);
    for m in 0..mb {
        let len = lengths.map_or(sk, |l| l[m]);
        for i in 0..sq {
            for j in 0..sk {
                let future = causal && j > i + (sk - sq.min(sk));
                let padded = match hole_end {
                    Some(end) => j >= len && j < end,
                    None => j >= len,
                };
                mask.push(future || padded);
            }
        }
    }
    mask
}

#[cfg(test)]
mod tests {
    use burn::backend::{Autodiff, NdArray};
    use burn::tensor::{Bool, Tensor, TensorData};

    use super::*;
    use crate::model::layers::{attend, repeat_kv};

    #[test]
    fn the_cuda_c_kernels_fit_two_cubes_an_sm_and_are_built_with_their_rows() {
        // H100: 227 KiB a cube, 228 an SM; each kernel must leave room for two cubes at d 128.
        for d in NVRTC_HEAD_DIMS {
            let s = NvrtcRows::for_head_dim(d).shared_bytes(d);
            for bytes in [s.forward, s.dq, s.dkv] {
                assert!(2 * (bytes + 1024) <= 228 * 1024, "d {d}: {s:?}");
            }
            let rows = NvrtcRows::for_head_dim(d);
            // Whole 16-row slices over 4 warps, and whole 64-row tile classes.
            assert!(rows.forward.is_multiple_of(64) && rows.dq.is_multiple_of(64), "{rows:?}");
        }
        assert_eq!(NvrtcRows::for_head_dim(64).shared_bytes(64).forward, (64 + 256) * 72 * 2);
        let [d64, d128] = NvrtcRows::parse("forward64=64, dq128=128").unwrap();
        assert_eq!((d64, d128), (NvrtcRows { forward: 64, dq: 64 }, NvrtcRows { forward: 64, dq: 128 }));
        for bad in ["forward64=96", "dq64", "dkv64=64", "forward64=x"] {
            let err = NvrtcRows::parse(bad).unwrap_err();
            assert!(err.contains(bad), "{bad}: {err}");
        }
        assert_eq!(
            NvrtcRows::defines(),
            ["-DFORWARD_ROWS_64=64", "-DDQ_ROWS_64=64", "-DFORWARD_ROWS_128=64", "-DDQ_ROWS_128=64"]
        );
    }

    #[test]
    fn plans_fit_the_shared_memory_and_the_matrix_units() {
        // H100: 227 KiB a cube. Bench head dim 64 in bf16 takes 64-row tiles either way.
        let h100 = 227 * 1024;
        let cmma = FlashPlan::new(64, 2, true, true, h100).unwrap();
        assert_eq!((cmma.br, cmma.bc, cmma.threads), (64, 64, 256));
        assert_eq!((cmma.ld % 8, cmma.lps % 8, cmma.la % 4, cmma.lss % 4), (0, 0, 0, 0));
        assert!(cmma.dkv_shared_bytes(2) <= h100 && cmma.dkv_shared_bytes(2) > cmma.forward_shared_bytes(2));
        let plain = FlashPlan::new(64, 2, false, true, h100).unwrap();
        assert_eq!((plain.br, plain.ld % 4), (64, 2), "odd word stride for bf16 rows");
        assert_eq!(FlashPlan::new(64, 4, false, true, h100).unwrap().ld % 2, 1, "odd word stride for f32 rows");
        // Matrix units take 16-multiples of 16-bit inputs only.
        assert!(FlashPlan::new(40, 2, true, true, h100).is_none());
        assert!(FlashPlan::new(64, 4, true, true, h100).is_none());
        assert_eq!(FlashPlan::new(40, 2, false, true, h100).unwrap().d, 40);
        // Smaller devices get smaller tiles; nothing fits 1 KiB.
        let small = FlashPlan::new(128, 4, false, true, 64 * 1024).unwrap();
        assert!(small.br < 64 && small.max_shared_bytes(4) <= 64 * 1024);
        assert!(FlashPlan::new(64, 2, false, true, 1024).is_none());
        assert!(
            FlashPlan::new(0, 2, false, true, h100).is_none() && FlashPlan::new(264, 2, false, true, h100).is_none()
        );
        // The softmax phase puts UNITS_PER_ROW units on each of the br rows.
        assert_eq!(plain.threads, plain.br * UNITS_PER_ROW);
        assert_eq!(plain.tiles(2048, 2048), (32, 32));
        assert_eq!(plain.tiles(100, 133), (2, 3));
    }

    #[test]
    fn tile_classes_of_causal_padded_and_block_masks() {
        // Causal 5×5 in 2×2 tiles: diagonal blocks mixed (the last, 1×1, open), above blocked,
        // below open.
        let causal = build_mask(1, 5, 5, true, None, None);
        assert_eq!(tile_classes(&causal, 1, 5, 5, 2, 2), vec![1, 2, 2, 0, 1, 2, 0, 0, 0]);
        // Key padding at length 3 of 6, tiles of 3: the second key tile is all blocked.
        let padded = build_mask(2, 4, 6, false, Some(&[3, 6]), None);
        assert_eq!(tile_classes(&padded, 2, 4, 6, 3, 3), vec![0, 2, 0, 2, 0, 0, 0, 0]);
        // The expert's block: 2 rows over 4 backbone + 2 expert keys, backbone length 1.
        let block = build_mask(1, 2, 6, false, Some(&[1]), Some(4));
        assert_eq!(block, [false, true, true, true, false, false].repeat(2));
        assert_eq!(tile_classes(&block, 1, 2, 6, 2, 2), vec![1, 2, 0]);
        // Causal with fewer queries than keys aligns the queries to the last keys.
        assert_eq!(build_mask(1, 1, 3, true, None, None), [false, false, false]);
    }

    // f32, as the other CPU tests: ndarray's default float dtype is one per process.
    type Cpu = Autodiff<NdArray<f32>>;

    fn rand(n: usize, seed: u64) -> Vec<f64> {
        let mut rng = crate::rng::Rng::new(seed);
        (0..n).map(|_| rng.range(-1.0, 1.0)).collect()
    }

    /// The f64 reference against burn's explicit attention (`layers::attend` over repeated
    /// key/value heads) on ndarray f32: output and all three gradients of Σ grad ⊙ o, with GQA,
    /// causal and padded masks, and lengths that are not multiples of anything.
    #[test]
    fn reference_matches_burns_explicit_attention() {
        let device = Default::default();
        for (dims, causal, lengths) in [
            (AttentionDims { b: 2, h: 4, kv: 2, sq: 7, sk: 7, d: 5, mb: 1 }, true, None),
            (AttentionDims { b: 2, h: 4, kv: 1, sq: 9, sk: 9, d: 8, mb: 2 }, true, Some(vec![5, 9])),
            (AttentionDims { b: 2, h: 2, kv: 2, sq: 3, sk: 11, d: 4, mb: 2 }, false, Some(vec![6, 2])),
        ] {
            let AttentionDims { b, h, kv, sq, sk, d, mb } = dims;
            let (q, k, v, g) =
                (rand(b * h * sq * d, 1), rand(b * kv * sk * d, 2), rand(b * kv * sk * d, 3), rand(b * h * sq * d, 4));
            let mask = build_mask(mb, sq, sk, causal, lengths.as_deref(), None);
            let r = reference(dims, &q, &k, &v, &mask, &g);

            let t = |x: &[f64], shape: [usize; 4]| {
                let x: Vec<f32> = x.iter().map(|&v| v as f32).collect();
                Tensor::<Cpu, 4>::from_data(TensorData::new(x, shape), &device).require_grad()
            };
            let (qt, kt, vt) = (t(&q, [b, h, sq, d]), t(&k, [b, kv, sk, d]), t(&v, [b, kv, sk, d]));
            let g32: Vec<f32> = g.iter().map(|&v| v as f32).collect();
            let gt = Tensor::<Cpu, 4>::from_data(TensorData::new(g32, [b, h, sq, d]), &device);
            let mt = Tensor::<Cpu, 3, Bool>::from_data(TensorData::new(mask.clone(), [mb, sq, sk]), &device);
            let groups = h / kv;
            let o = attend(qt.clone(), repeat_kv(kt.clone(), groups), repeat_kv(vt.clone(), groups), &mt);
            let grads = (o.clone() * gt).sum().backward();
            let as_f64 = |v: Vec<f32>| v.into_iter().map(f64::from).collect::<Vec<_>>();
            let vec = |x: Tensor<Cpu, 4>| as_f64(x.into_data().to_vec::<f32>().unwrap());
            let inner = |x: Tensor<NdArray<f32>, 4>| as_f64(x.into_data().to_vec::<f32>().unwrap());
            let close = |a: &[f64], b: &[f64], what: &str| {
                let diff: f64 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
                let err = (diff / b.iter().map(|y| y * y).sum::<f64>()).sqrt();
                assert!(a.len() == b.len() && err < 1e-5, "{what} of {dims:?}: ‖Δ‖/‖ref‖ {err}");
            };
            close(&vec(o), &r.o, "output");
            close(&inner(qt.grad(&grads).unwrap()), &r.dq, "dq");
            close(&inner(kt.grad(&grads).unwrap()), &r.dk, "dk");
            close(&inner(vt.grad(&grads).unwrap()), &r.dv, "dv");
            assert!(r.lse.iter().all(|l| l.is_finite()), "every row of these masks sees a key");
        }
    }

    #[test]
    fn a_row_that_sees_nothing_has_zero_output_and_no_gradient() {
        let dims = AttentionDims { b: 1, h: 1, kv: 1, sq: 2, sk: 3, d: 2, mb: 1 };
        let mask = vec![true, true, true, false, true, false];
        let ones = vec![1.0; 6];
        let r = reference(dims, &[1.0, 2.0, 3.0, 4.0], &ones, &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], &mask, &[1.0; 4]);
        assert_eq!(&r.o[..2], &[0.0, 0.0]);
        assert_eq!(&r.dq[..2], &[0.0, 0.0]);
        assert_eq!(r.lse[0], f64::NEG_INFINITY);
        // Row 1 sees keys 0 and 2 with equal scores (all-ones keys): the mean of their values.
        assert!((r.o[2] - 3.0).abs() < 1e-12 && (r.o[3] - 4.0).abs() < 1e-12);
        assert_eq!(&r.dv[2..4], &[0.0, 0.0], "the blocked key gets no value gradient");
    }
}
