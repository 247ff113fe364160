// Flash attention as CUDA C, compiled by NVRTC at run time (flash_nvrtc.rs): the forward and
// the two backward kernels in the FlashAttention-2 layout, where the cube kernels (flash.rs)
// cannot go. cubecl's matrix-unit fragments hide which lane holds which element, so its kernels
// store every score tile to shared memory for the softmax and read it back for the next
// product. Here the products are PTX `mma.sync.m16n8k16` with the documented fragment layout:
// a warp's score rows stay in registers (S, P, dP, dS and the output accumulators), row
// reductions are quad shuffles, and an accumulator's registers become the next product's A
// fragment in place. The operands sit in shared memory, read as fragments by ldmatrix: a
// cube's own rows (Q, dO; K, V for dK/dV) loaded once, the streamed tiles through two buffers
// by cp.async, the next tile loading while the current one is used (round 23's profile: the
// kernels waited on their global loads most of the time).
//
// Same contracts as flash.rs's kernels: q [b, h, sq, D], k and v [b, kvh, sk, D], dO like q
// (bf16, the last stride 1, rows 16-byte aligned), a mask read only on tiles classed mixed,
// tile classes [mb, nqt, nkt] for 64 × 64 tiles; the forward writes o (bf16, any strides with
// the last 1) and lse [b, h, sq] (f32; lse 0 and o 0 on rows with no visible key); the backward
// takes lse and D = rowsum(dO ⊙ O) [b, h, sq] (f32) and writes dq, dk, dv (bf16). No headers:
// NVRTC's built-ins only.

typedef unsigned short bf16_t;
typedef unsigned int u32;

#define BR 64
#define BC 64
#define WARPS 4
// TILE_BLOCKED and TILE_MIXED come from flash_plan.rs, as -D options.
// −∞ for masked scores (no header: NVRTC's built-ins only).
#define NEG_INF (-__int_as_float(0x7f800000))

// The PTX helpers; tests/reference/flash_emulated.cpp gives host forms of the same
// contracts, which is how this file is checked without a GPU.
#ifndef FLASH_HOST_EMULATION
// Two floats as a bf16 pair, round to nearest even: `lo` in the low half (the lower column).
__device__ __forceinline__ u32 pack_bf16(float lo, float hi) {
  u32 r;
  asm("cvt.rn.bf16x2.f32 %0, %1, %2;" : "=r"(r) : "f"(hi), "f"(lo));
  return r;
}

// c += a · b for one 16 × 8 f32 tile: a 16 × 16 bf16 (row), b 16 × 8 bf16 (col).
__device__ __forceinline__ void mma_bf16(float* c, const u32* a, u32 b0, u32 b1) {
  asm volatile(
      "mma.sync.aligned.m16n8k16.row.col.f32.bf16.bf16.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, {%8,%9}, "
      "{%0,%1,%2,%3};"
      : "+f"(c[0]), "+f"(c[1]), "+f"(c[2]), "+f"(c[3])
      : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b0), "r"(b1));
}

__device__ __forceinline__ u32 shared_address(const void* p) {
  u32 a;
  asm("{ .reg .u64 t; cvta.to.shared.u64 t, %1; cvt.u32.u64 %0, t; }" : "=r"(a) : "l"(p));
  return a;
}

// Four 8 × 8 bf16 matrices, transposed: lane L gives the address of row L % 8 of matrix L / 8;
// register i then holds matrix i's elements (rows 2·(L % 4), +1; column L / 4).
__device__ __forceinline__ void ldmatrix_x4_trans(u32* r, const bf16_t* p) {
  asm volatile("ldmatrix.sync.aligned.m8n8.x4.trans.shared.b16 {%0,%1,%2,%3}, [%4];"
               : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
               : "r"(shared_address(p)));
}

// Four 8 × 8 bf16 matrices as they lie: lane L gives the address of row L % 8 of matrix L / 8;
// register i then holds matrix i's row L / 4, columns 2·(L % 4) and +1 (lower column low).
__device__ __forceinline__ void ldmatrix_x4(u32* r, const bf16_t* p) {
  asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0,%1,%2,%3}, [%4];"
               : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
               : "r"(shared_address(p)));
}

// 16 bytes from global to shared memory without passing through registers (sm_80's cp.async);
// `bytes` 0 writes zeros and reads nothing. The copy lands after cp_async_wait_all.
__device__ __forceinline__ void cp_async16(void* dst, const void* src, int bytes) {
  asm volatile("cp.async.cg.shared.global [%0], [%1], 16, %2;" ::"r"(shared_address(dst)), "l"(src), "r"(bytes));
}
// 4 bytes likewise (for f32 rows with no 16-byte alignment); `bytes` 0 writes a zero.
__device__ __forceinline__ void cp_async4(void* dst, const void* src, int bytes) {
  asm volatile("cp.async.ca.shared.global [%0], [%1], 4, %2;" ::"r"(shared_address(dst)), "l"(src), "r"(bytes));
}
__device__ __forceinline__ void cp_async_commit() { asm volatile("cp.async.commit_group;"); }
// Waits for every copy this unit issued (the cube's copies need a __syncthreads after).
__device__ __forceinline__ void cp_async_wait_all() { asm volatile("cp.async.wait_group 0;" ::: "memory"); }

// 2^x, the unit's approximation (what exp becomes under --use_fast_math; 2 ulp).
__device__ __forceinline__ float fast_exp2(float x) {
  float r;
  asm("ex2.approx.ftz.f32 %0, %1;" : "=f"(r) : "f"(x));
  return r;
}
#endif

__device__ __forceinline__ float quad_max(float x) {
  x = fmaxf(x, __shfl_xor_sync(0xffffffffu, x, 1));
  return fmaxf(x, __shfl_xor_sync(0xffffffffu, x, 2));
}

__device__ __forceinline__ float quad_sum(float x) {
  x += __shfl_xor_sync(0xffffffffu, x, 1);
  return x + __shfl_xor_sync(0xffffffffu, x, 2);
}

// Rows row0..row0 + ROWS of a [len, D] matrix at `src` (row stride rs, 16-byte aligned rows)
// into `dst` [ROWS][D + 8] by cp.async; rows at or past len become zeros. All units take part;
// the rows land after cp_async_wait_all and a __syncthreads.
template <int D, int ROWS>
__device__ __forceinline__ void load_tile_async(bf16_t* dst, const bf16_t* src, int row0, int len, long long rs) {
#pragma unroll
  for (int idx = threadIdx.x; idx < ROWS * (D / 8); idx += WARPS * 32) {
    const int r = idx / (D / 8), c = (idx % (D / 8)) * 8;
    const bool in = row0 + r < len;
    cp_async16(dst + r * (D + 8) + c, in ? src + (long long)(row0 + r) * rs + c : src, in ? 16 : 0);
  }
}

// The A fragment of rows base..base + 16, columns 16kk..16kk + 16 of a [rows][D + 8] tile in
// shared memory, by one ldmatrix: matrices (rows 0-7 | 8-15) × (columns 0-7 | 8-15), rows first.
template <int D>
__device__ __forceinline__ void a_fragment_ldm(u32* a, const bf16_t* tile, int base, int kk, int lane) {
  ldmatrix_x4(a, tile + (base + (lane & 7) + ((lane >> 3) & 1) * 8) * (D + 8) + kk * 16 + (lane >> 4) * 8);
}

// The B fragments of key tiles n0..n0 + 8 and n0 + 8..n0 + 16 against columns 16kk..16kk + 16
// of a [keys][D + 8] tile (B[k][n] = tile[n][k], the row-major K or V of S = Q Kᵀ): registers
// 0, 1 the first tile's, 2, 3 the second's.
template <int D>
__device__ __forceinline__ void b_fragments_ldm(u32* b, const bf16_t* tile, int n0, int kk, int lane) {
  ldmatrix_x4(b, tile + (n0 + (lane & 7) + (lane >> 4) * 8) * (D + 8) + kk * 16 + ((lane >> 3) & 1) * 8);
}

// The A fragment of 16 columns held as two 16 × 8 accumulator tiles `lo` and `hi` (columns
// 0..8 and 8..16): the accumulator's lane layout is the A fragment's, rounded to bf16.
__device__ __forceinline__ void a_from_accumulators(u32* a, const float* lo, const float* hi) {
  a[0] = pack_bf16(lo[0], lo[1]);
  a[1] = pack_bf16(lo[2], lo[3]);
  a[2] = pack_bf16(hi[0], hi[1]);
  a[3] = pack_bf16(hi[2], hi[3]);
}

// Rows r0 and r1 = r0 + 8 of a [len, D] bf16 output at `m` (row stride rs) from D / 8
// accumulator tiles, times f0 (row r0) and f1 (row r1); rows at or past len are not written.
template <int D>
__device__ __forceinline__ void store_rows(bf16_t* m, const float (*acc)[4], int r0, int r1, int len, long long rs,
                                           float f0, float f1, int t) {
  if (r0 < len) {
#pragma unroll
    for (int n = 0; n < D / 8; ++n) *(u32*)(m + r0 * rs + n * 8 + 2 * t) = pack_bf16(acc[n][0] * f0, acc[n][1] * f0);
  }
  if (r1 < len) {
#pragma unroll
    for (int n = 0; n < D / 8; ++n) *(u32*)(m + r1 * rs + n * 8 + 2 * t) = pack_bf16(acc[n][2] * f1, acc[n][3] * f1);
  }
}

// Whether query i sees key j: inside both lengths and, on a mixed tile, not blocked by the
// mask (as flash.rs's `visible`). `mb` is the batch row's mask, ms1 / ms2 its element strides.
__device__ __forceinline__ bool visible(const unsigned char* mb, int mask_bytes, long long ms1, long long ms2, int i,
                                        int j, int sq, int sk, u32 cls) {
  if (i >= sq || j >= sk) return false;
  if (cls != TILE_MIXED) return true;
  const long long at = i * ms1 + j * ms2;
  return (mask_bytes == 1 ? (u32)mb[at] : ((const u32*)mb)[at]) == 0u;
}

#ifndef FLASH_DYNAMIC_SHARED
#define FLASH_DYNAMIC_SHARED(name) extern __shared__ __align__(16) unsigned char name[]
#endif

// log2(e): the kernels take e^x as 2^(x·log2 e), folding the factor into the scale.
#define LOG2E 1.4426950408889634f

// Query rows a forward cube and a dQ cube take at head dim D (flash_plan.rs's NvrtcRows, as -D
// options): MT = rows / 64 slices of 16 per warp. Each kernel lays its tiles out in dynamic
// shared memory at its start; NvrtcRows::shared_bytes states their size for the launches.
#if !defined(FORWARD_ROWS_64) || !defined(FORWARD_ROWS_128) || !defined(DQ_ROWS_64) || !defined(DQ_ROWS_128)
#error "flash.cu takes FORWARD_ROWS_64, FORWARD_ROWS_128, DQ_ROWS_64 and DQ_ROWS_128 (flash_plan.rs: NvrtcRows::defines)"
#endif
#define FORWARD_ROWS(D) ((D) == 64 ? FORWARD_ROWS_64 : FORWARD_ROWS_128)
#define FORWARD_MT(D) (FORWARD_ROWS(D) / (16 * WARPS))
#define DQ_ROWS(D) ((D) == 64 ? DQ_ROWS_64 : DQ_ROWS_128)
#define DQ_MT(D) (DQ_ROWS(D) / (16 * WARPS))

// Whether any query tile of the class rows ct0..ct1 sees key tile kt (the cube's rows span
// them; a cube loads a key tile when one of its warps needs it).
__device__ __forceinline__ bool any_open(const u32* classes, int ct0, int ct1, int nkt, int kt) {
  bool open = false;
  for (int ct = ct0; ct < ct1; ++ct) open = open || classes[ct * nkt + kt] != TILE_BLOCKED;
  return open;
}

// Where a query-block cube (the forward's and dQ's grid, ROWS rows a cube) works: block qb
// (blockIdx.x, the last first: causal rows there see the most keys), head h (blockIdx.y), batch
// row b (blockIdx.z); warp w owns rows w0..w0 + 16·MT of the block, whose first row is q0; lane
// (g = lane / 4, t = lane % 4) holds rows g and g + 8 of each 16-row slice. ct0..ct1 are the
// 64-row class tiles the cube spans, ctw the warp's (past nqt: no rows, nothing to do).
struct QueryBlock {
  int qb, h, b, kvh, warp, lane, g, t, q0, w0, ct0, ct1, ctw;
};

template <int ROWS, int MT>
__device__ __forceinline__ QueryBlock query_block(int sq, int heads, int kv_heads, int nqt) {
  QueryBlock c;
  c.qb = (sq + ROWS - 1) / ROWS - 1 - (int)blockIdx.x;
  c.h = blockIdx.y;
  c.b = blockIdx.z;
  c.kvh = c.h / (heads / kv_heads);
  c.warp = threadIdx.x >> 5;
  c.lane = threadIdx.x & 31;
  c.g = c.lane >> 2;
  c.t = c.lane & 3;
  c.q0 = c.qb * ROWS;
  c.w0 = c.warp * 16 * MT;
  c.ct0 = c.q0 / 64;
  c.ct1 = min(nqt, (c.q0 + ROWS + 63) / 64);
  c.ctw = (c.q0 + c.w0) / 64;
  return c;
}

// The K and V tiles a query-block cube streams: the key tiles one of its class tiles sees, in
// order, each pair into buffer 0 or 1 ([2][BC][D + 8] each) by cp.async.
struct KvStream {
  const bf16_t* k;
  const bf16_t* v;
  bf16_t* ks;
  bf16_t* vs;
  const u32* class_rows;
  int ct0, ct1, nkt, sk;
  long long ks2, vs2;
};

// The stream of cube c's key/value head (k and v at [b, kvh]) into ks_ and vs_.
__device__ __forceinline__ KvStream kv_stream(const QueryBlock& c, const bf16_t* k, const bf16_t* v, bf16_t* ks_,
                                              bf16_t* vs_, const u32* class_rows, int nkt, int sk, long long ks0,
                                              long long ks1, long long ks2, long long vs0, long long vs1,
                                              long long vs2) {
  return KvStream{k + c.b * ks0 + c.kvh * ks1, v + c.b * vs0 + c.kvh * vs1, ks_, vs_, class_rows, c.ct0, c.ct1, nkt,
                  sk, ks2, vs2};
}

// The first key tile from kt on that the cube loads (nkt when none is left).
__device__ __forceinline__ int next_open(const KvStream& st, int kt) {
  while (kt < st.nkt && !any_open(st.class_rows, st.ct0, st.ct1, st.nkt, kt)) ++kt;
  return kt;
}

// Key tile kt's K and V into buffer `buf` (nothing past the last), and the copy group closed.
template <int D>
__device__ __forceinline__ void load_kv(const KvStream& st, int kt, int buf) {
  if (kt < st.nkt) {
    load_tile_async<D, BC>(st.ks + buf * BC * (D + 8), st.k, kt * BC, st.sk, st.ks2);
    load_tile_async<D, BC>(st.vs + buf * BC * (D + 8), st.v, kt * BC, st.sk, st.vs2);
  }
  cp_async_commit();
}

// acc[mi] += h[mi] · tile for each of a warp's MT slices: h a 16 × 64 matrix held as 8
// accumulator tiles (rounded to bf16 and repacked in place as A fragments, 16 columns at a
// time), tile [64][D + 8], whose B fragments (two neighbouring rows at one column) come
// transposed by ldmatrix: P V in the forward, dS K in dQ.
template <int D, int MT>
__device__ __forceinline__ void slices_times_tile(float (*acc)[D / 8][4], const float (*h)[BC / 8][4],
                                                  const bf16_t* tile, int lane) {
#pragma unroll
  for (int kc = 0; kc < BC / 16; ++kc) {
    u32 a[MT][4];
#pragma unroll
    for (int mi = 0; mi < MT; ++mi) a_from_accumulators(a[mi], h[mi][2 * kc], h[mi][2 * kc + 1]);
    const bf16_t* r = tile + (kc * 16 + ((lane >> 3) & 1) * 8 + (lane & 7)) * (D + 8) + (lane >> 4) * 8;
#pragma unroll
    for (int n = 0; n < D / 8; n += 2) {
      u32 b4[4];
      ldmatrix_x4_trans(b4, r + n * 8);
#pragma unroll
      for (int mi = 0; mi < MT; ++mi) {
        mma_bf16(acc[mi][n], a[mi], b4[0], b4[1]);
        mma_bf16(acc[mi][n + 1], a[mi], b4[2], b4[3]);
      }
    }
  }
}

// One cube: query rows FORWARD_ROWS · x.. of block blockIdx.x (the last first: causal rows
// there see the most keys), head blockIdx.y, batch row blockIdx.z. Warp w owns 16·MT rows of
// them, in MT slices of 16; lane (g = lane / 4, t = lane % 4) holds rows g and g + 8 of each
// slice, columns 2t, 2t + 1 of every 8-wide accumulator tile. Q stays in shared memory (its A
// fragments by ldmatrix per key tile, as FlashAttention-2 keeps it); K and V tiles stream
// through two buffers by cp.async, the next pair loading while the current one is used.
template <int D>
__device__ __forceinline__ void flash_forward(
    const bf16_t* __restrict__ q, const bf16_t* __restrict__ k, const bf16_t* __restrict__ v,
    const unsigned char* __restrict__ mask, const u32* __restrict__ classes, bf16_t* __restrict__ out,
    float* __restrict__ lse, int heads, int kv_heads, int sq, int sk, int nqt, int nkt, int classes_batched,
    long long qs0, long long qs1, long long qs2, long long ks0, long long ks1, long long ks2, long long vs0,
    long long vs1, long long vs2, long long os0, long long os1, long long os2, long long ms0, long long ms1,
    long long ms2, int mask_bytes, float scale) {
  constexpr int LDS = D + 8;  // a row of 16-byte chunks plus one: conflict-free ldmatrix rows
  constexpr int MT = FORWARD_MT(D), ROWS = FORWARD_ROWS(D);
  FLASH_DYNAMIC_SHARED(shared);
  bf16_t* qs_ = (bf16_t*)shared;
  bf16_t* ks_ = qs_ + ROWS * LDS;  // [2][BC][LDS]
  bf16_t* vs_ = ks_ + 2 * BC * LDS;

  const QueryBlock c = query_block<ROWS, MT>(sq, heads, kv_heads, nqt);
  const int h = c.h, b = c.b, lane = c.lane, g = c.g, t = c.t, q0 = c.q0, w0 = c.w0, ctw = c.ctw;
  const unsigned char* mb = mask + b * ms0 * mask_bytes;
  const u32* class_rows = classes + (classes_batched ? b * nqt * nkt : 0);
  const KvStream st = kv_stream(c, k, v, ks_, vs_, class_rows, nkt, sk, ks0, ks1, ks2, vs0, vs1, vs2);
  const float scale2 = scale * LOG2E;

  load_tile_async<D, ROWS>(qs_, q + b * qs0 + h * qs1, q0, sq, qs2);
  int kt = next_open(st, 0);
  load_kv<D>(st, kt, 0);  // one copy group with Q's rows

  float o[MT][D / 8][4];
#pragma unroll
  for (int mi = 0; mi < MT; ++mi)
#pragma unroll
    for (int n = 0; n < D / 8; ++n) o[mi][n][0] = o[mi][n][1] = o[mi][n][2] = o[mi][n][3] = 0.0f;
  // Per slice and row (0: g, 1: g + 8): the running max of scale2 · S (−∞ while no key is
  // visible), and this lane's part of the row sum.
  float m[MT][2], l[MT][2];
#pragma unroll
  for (int mi = 0; mi < MT; ++mi) m[mi][0] = m[mi][1] = NEG_INF, l[mi][0] = l[mi][1] = 0.0f;

  for (int buf = 0; kt < nkt; buf ^= 1) {
    const int next = next_open(st, kt + 1);
    cp_async_wait_all();
    __syncthreads();  // tile kt has landed for every unit, and the other buffer's readers are done
    load_kv<D>(st, next, buf ^ 1);

    const u32 cls = ctw < nqt ? class_rows[ctw * nkt + kt] : TILE_BLOCKED;
    if (cls != TILE_BLOCKED) {  // the same for the whole warp
      const int k0 = kt * BC;
      const bf16_t* kt_ = ks_ + buf * BC * LDS;
      const bf16_t* vt_ = vs_ + buf * BC * LDS;
      // S = Q Kᵀ: B[k][n] = K[key n][dim k], so K's rows give the B fragments as they lie.
      float s[MT][BC / 8][4];
#pragma unroll
      for (int mi = 0; mi < MT; ++mi)
#pragma unroll
        for (int j = 0; j < BC / 8; ++j) s[mi][j][0] = s[mi][j][1] = s[mi][j][2] = s[mi][j][3] = 0.0f;
#pragma unroll
      for (int kk = 0; kk < D / 16; ++kk) {
        u32 qa[MT][4];
#pragma unroll
        for (int mi = 0; mi < MT; ++mi) a_fragment_ldm<D>(qa[mi], qs_, w0 + 16 * mi, kk, lane);
#pragma unroll
        for (int j = 0; j < BC / 8; j += 2) {
          u32 kb4[4];
          b_fragments_ldm<D>(kb4, kt_, j * 8, kk, lane);
#pragma unroll
          for (int mi = 0; mi < MT; ++mi) {
            mma_bf16(s[mi][j], qa[mi], kb4[0], kb4[1]);
            mma_bf16(s[mi][j + 1], qa[mi], kb4[2], kb4[3]);
          }
        }
      }
      // Mask (a mixed tile, or keys past sk: rows past sq are never stored) to −∞, in a pass
      // of its own so that the softmax below has no branch per element.
      if (cls == TILE_MIXED || k0 + BC > sk) {
#pragma unroll
        for (int mi = 0; mi < MT; ++mi) {
          const int r0 = q0 + w0 + 16 * mi + g, r1 = r0 + 8;
#pragma unroll
          for (int j = 0; j < BC / 8; ++j)
#pragma unroll
            for (int e = 0; e < 2; ++e) {
              const int col = k0 + j * 8 + 2 * t + e;
              if (!visible(mb, mask_bytes, ms1, ms2, r0, col, sq, sk, cls)) s[mi][j][e] = NEG_INF;
              if (!visible(mb, mask_bytes, ms1, ms2, r1, col, sq, sk, cls)) s[mi][j][2 + e] = NEG_INF;
            }
        }
      }
      // The online softmax per row, in base 2. A row with no visible key so far has max −∞:
      // its terms are then taken against 0 (FlashAttention's check), which makes them 0.
#pragma unroll
      for (int mi = 0; mi < MT; ++mi) {
        float mx0 = NEG_INF, mx1 = NEG_INF;
#pragma unroll
        for (int j = 0; j < BC / 8; ++j)
#pragma unroll
          for (int e = 0; e < 2; ++e) {
            mx0 = fmaxf(mx0, s[mi][j][e]);
            mx1 = fmaxf(mx1, s[mi][j][2 + e]);
          }
        const float mn0 = fmaxf(m[mi][0], quad_max(mx0) * scale2), mn1 = fmaxf(m[mi][1], quad_max(mx1) * scale2);
        const float base0 = mn0 == NEG_INF ? 0.0f : mn0, base1 = mn1 == NEG_INF ? 0.0f : mn1;
        const float alpha0 = fast_exp2(m[mi][0] - base0), alpha1 = fast_exp2(m[mi][1] - base1);
        m[mi][0] = mn0;
        m[mi][1] = mn1;
        float sum0 = 0.0f, sum1 = 0.0f;
#pragma unroll
        for (int j = 0; j < BC / 8; ++j)
#pragma unroll
          for (int e = 0; e < 2; ++e) {
            s[mi][j][e] = fast_exp2(fmaf(s[mi][j][e], scale2, -base0));
            s[mi][j][2 + e] = fast_exp2(fmaf(s[mi][j][2 + e], scale2, -base1));
            sum0 += s[mi][j][e];
            sum1 += s[mi][j][2 + e];
          }
        l[mi][0] = l[mi][0] * alpha0 + sum0;
        l[mi][1] = l[mi][1] * alpha1 + sum1;
#pragma unroll
        for (int n = 0; n < D / 8; ++n) {
          o[mi][n][0] *= alpha0;
          o[mi][n][1] *= alpha0;
          o[mi][n][2] *= alpha1;
          o[mi][n][3] *= alpha1;
        }
      }
      // O += P V, 16 keys at a time: S's accumulators of key tiles 2c and 2c + 1 are P's A
      // fragment.
      slices_times_tile<D, MT>(o, s, vt_, lane);
    }
    kt = next;
  }

  // lse in base e: m is the max of scale · S times log2 e.
  bf16_t* ob = out + b * os0 + h * os1;
#pragma unroll
  for (int mi = 0; mi < MT; ++mi) {
    const int r0 = q0 + w0 + 16 * mi + g, r1 = r0 + 8;
    const float l0 = quad_sum(l[mi][0]), l1 = quad_sum(l[mi][1]);
    const float inv0 = l0 > 0.0f ? 1.0f / l0 : 0.0f, inv1 = l1 > 0.0f ? 1.0f / l1 : 0.0f;
    store_rows<D>(ob, o[mi], r0, r1, sq, os2, inv0, inv1, t);
    const float ln2 = 0.6931471805599453f;
    if (t == 0 && r0 < sq) lse[((long long)b * heads + h) * sq + r0] = l0 > 0.0f ? (m[mi][0] + log2f(l0)) * ln2 : 0.0f;
    if (t == 0 && r1 < sq) lse[((long long)b * heads + h) * sq + r1] = l1 > 0.0f ? (m[mi][1] + log2f(l1)) * ln2 : 0.0f;
  }
}

// dQ of one query block (grid as the forward's, DQ_ROWS rows a cube): Q and dO rows in shared
// memory, K and V tiles streamed through two buffers by cp.async; per key tile S = Q Kᵀ,
// P = 2^(scale·log2e·S − lse·log2e), dP = dO Vᵀ, dS = P ⊙ (dP − D) (bf16, as the cube kernel
// rounds it), dQ += dS K; dQ · scale at the end.
template <int D>
__device__ __forceinline__ void flash_dq(
    const bf16_t* __restrict__ q, const bf16_t* __restrict__ k, const bf16_t* __restrict__ v,
    const bf16_t* __restrict__ grad, const float* __restrict__ lse, const float* __restrict__ delta,
    const unsigned char* __restrict__ mask, const u32* __restrict__ classes, bf16_t* __restrict__ dq, int heads,
    int kv_heads, int sq, int sk, int nqt, int nkt, int classes_batched, long long qs0, long long qs1, long long qs2,
    long long ks0, long long ks1, long long ks2, long long vs0, long long vs1, long long vs2, long long gs0,
    long long gs1, long long gs2, long long os0, long long os1, long long os2, long long ms0, long long ms1,
    long long ms2, int mask_bytes, float scale) {
  constexpr int LDS = D + 8;
  constexpr int MT = DQ_MT(D), ROWS = DQ_ROWS(D);
  FLASH_DYNAMIC_SHARED(shared);
  bf16_t* qs_ = (bf16_t*)shared;
  bf16_t* gs_ = qs_ + ROWS * LDS;
  bf16_t* ks_ = gs_ + ROWS * LDS;  // [2][BC][LDS]
  bf16_t* vs_ = ks_ + 2 * BC * LDS;

  const QueryBlock c = query_block<ROWS, MT>(sq, heads, kv_heads, nqt);
  const int h = c.h, b = c.b, lane = c.lane, g = c.g, t = c.t, q0 = c.q0, w0 = c.w0, ctw = c.ctw;
  const unsigned char* mb = mask + b * ms0 * mask_bytes;
  const u32* class_rows = classes + (classes_batched ? b * nqt * nkt : 0);
  const KvStream st = kv_stream(c, k, v, ks_, vs_, class_rows, nkt, sk, ks0, ks1, ks2, vs0, vs1, vs2);
  const float scale2 = scale * LOG2E;

  load_tile_async<D, ROWS>(qs_, q + b * qs0 + h * qs1, q0, sq, qs2);
  load_tile_async<D, ROWS>(gs_, grad + b * gs0 + h * gs1, q0, sq, gs2);
  int kt = next_open(st, 0);
  load_kv<D>(st, kt, 0);  // one copy group with Q's and dO's rows

  // Per slice and row (0: g, 1: g + 8): lse · log2 e and D (rows past sq: 0, which makes their
  // dS 0).
  float lse2[MT][2], dlt[MT][2];
  const long long stat = ((long long)b * heads + h) * sq;
#pragma unroll
  for (int mi = 0; mi < MT; ++mi)
#pragma unroll
    for (int hi = 0; hi < 2; ++hi) {
      const int r = q0 + w0 + 16 * mi + g + 8 * hi;
      lse2[mi][hi] = r < sq ? lse[stat + r] * LOG2E : 0.0f;
      dlt[mi][hi] = r < sq ? delta[stat + r] : 0.0f;
    }
  float acc[MT][D / 8][4];
#pragma unroll
  for (int mi = 0; mi < MT; ++mi)
#pragma unroll
    for (int n = 0; n < D / 8; ++n) acc[mi][n][0] = acc[mi][n][1] = acc[mi][n][2] = acc[mi][n][3] = 0.0f;

  for (int buf = 0; kt < nkt; buf ^= 1) {
    const int next = next_open(st, kt + 1);
    cp_async_wait_all();
    __syncthreads();  // tile kt has landed for every unit, and the other buffer's readers are done
    load_kv<D>(st, next, buf ^ 1);

    const u32 cls = ctw < nqt ? class_rows[ctw * nkt + kt] : TILE_BLOCKED;
    if (cls != TILE_BLOCKED) {
      const int k0 = kt * BC;
      const bf16_t* kt_ = ks_ + buf * BC * LDS;
      const bf16_t* vt_ = vs_ + buf * BC * LDS;
      // S = Q Kᵀ and dP = dO Vᵀ: K's and V's rows give the B fragments as they lie.
      float s[MT][BC / 8][4], dp[MT][BC / 8][4];
#pragma unroll
      for (int mi = 0; mi < MT; ++mi)
#pragma unroll
        for (int j = 0; j < BC / 8; ++j)
#pragma unroll
          for (int e = 0; e < 4; ++e) s[mi][j][e] = dp[mi][j][e] = 0.0f;
#pragma unroll
      for (int kk = 0; kk < D / 16; ++kk) {
        u32 qa[MT][4], ga[MT][4];
#pragma unroll
        for (int mi = 0; mi < MT; ++mi) {
          a_fragment_ldm<D>(qa[mi], qs_, w0 + 16 * mi, kk, lane);
          a_fragment_ldm<D>(ga[mi], gs_, w0 + 16 * mi, kk, lane);
        }
#pragma unroll
        for (int j = 0; j < BC / 8; j += 2) {
          u32 kb4[4], vb4[4];
          b_fragments_ldm<D>(kb4, kt_, j * 8, kk, lane);
          b_fragments_ldm<D>(vb4, vt_, j * 8, kk, lane);
#pragma unroll
          for (int mi = 0; mi < MT; ++mi) {
            mma_bf16(s[mi][j], qa[mi], kb4[0], kb4[1]);
            mma_bf16(s[mi][j + 1], qa[mi], kb4[2], kb4[3]);
            mma_bf16(dp[mi][j], ga[mi], vb4[0], vb4[1]);
            mma_bf16(dp[mi][j + 1], ga[mi], vb4[2], vb4[3]);
          }
        }
      }
      // dS in place of S. Only a mixed tile reads the mask: past sk, K and V rows are zeros,
      // so those keys add nothing to dQ; rows past sq are never stored.
#pragma unroll
      for (int mi = 0; mi < MT; ++mi) {
        const int r0 = q0 + w0 + 16 * mi + g, r1 = r0 + 8;
#pragma unroll
        for (int j = 0; j < BC / 8; ++j) {
#pragma unroll
          for (int e = 0; e < 2; ++e) {
            float p0 = fast_exp2(fmaf(s[mi][j][e], scale2, -lse2[mi][0]));
            float p1 = fast_exp2(fmaf(s[mi][j][2 + e], scale2, -lse2[mi][1]));
            if (cls == TILE_MIXED) {
              const int col = k0 + j * 8 + 2 * t + e;
              p0 = visible(mb, mask_bytes, ms1, ms2, r0, col, sq, sk, cls) ? p0 : 0.0f;
              p1 = visible(mb, mask_bytes, ms1, ms2, r1, col, sq, sk, cls) ? p1 : 0.0f;
            }
            s[mi][j][e] = p0 * (dp[mi][j][e] - dlt[mi][0]);
            s[mi][j][2 + e] = p1 * (dp[mi][j][2 + e] - dlt[mi][1]);
          }
        }
      }
      // dQ += dS K.
      slices_times_tile<D, MT>(acc, s, kt_, lane);
    }
    kt = next;
  }

#pragma unroll
  for (int mi = 0; mi < MT; ++mi) {
    const int r0 = q0 + w0 + 16 * mi + g;
    store_rows<D>(dq + b * os0 + h * os1, acc[mi], r0, r0 + 8, sq, os2, scale, scale, t);
  }
}

// dK and dV of one key tile (blockIdx.x) of key/value head blockIdx.y, batch row blockIdx.z,
// summed over the query heads of its group. Warp w owns keys 16w..16w+16 of the tile and works
// on the transposed scores: per query tile Sᵀ = K Qᵀ, Pᵀ = 2^(scale·log2e·Sᵀ − lse·log2e),
// dPᵀ = V dOᵀ, dSᵀ = Pᵀ ⊙ (dPᵀ − D); dV += Pᵀ dO and dK += dSᵀ Q (P and dS rounded to bf16,
// as the cube kernel does); dK · scale at the end. K and V stay in shared memory; the query
// tiles (Q, dO, lse, D) stream through two buffers by cp.async, over every (head, query tile)
// the key tile sees.
template <int D>
__device__ __forceinline__ void flash_dkv(
    const bf16_t* __restrict__ q, const bf16_t* __restrict__ k, const bf16_t* __restrict__ v,
    const bf16_t* __restrict__ grad, const float* __restrict__ lse, const float* __restrict__ delta,
    const unsigned char* __restrict__ mask, const u32* __restrict__ classes, bf16_t* __restrict__ dk,
    bf16_t* __restrict__ dv, int heads, int kv_heads, int sq, int sk, int nqt, int nkt, int classes_batched,
    long long qs0, long long qs1, long long qs2, long long ks0, long long ks1, long long ks2, long long vs0,
    long long vs1, long long vs2, long long gs0, long long gs1, long long gs2, long long dks0, long long dks1,
    long long dks2, long long dvs0, long long dvs1, long long dvs2, long long ms0, long long ms1, long long ms2,
    int mask_bytes, float scale) {
  constexpr int LDS = D + 8;
  FLASH_DYNAMIC_SHARED(shared);
  bf16_t* ks_ = (bf16_t*)shared;
  bf16_t* vs_ = ks_ + BC * LDS;
  bf16_t* qs_ = vs_ + BC * LDS;   // [2][BR][LDS]
  bf16_t* gs_ = qs_ + 2 * BR * LDS;  // [2][BR][LDS]
  float* lse_s = (float*)(gs_ + 2 * BR * LDS);  // [2][BR]
  float* delta_s = lse_s + 2 * BR;              // [2][BR]

  const int kt = blockIdx.x, kvh = blockIdx.y, b = blockIdx.z;
  const int groups = heads / kv_heads;
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31;
  const int g = lane >> 2, t = lane & 3;
  const int k0 = kt * BC;
  const int j0 = k0 + warp * 16 + g, j1 = j0 + 8;  // this lane's two keys
  const unsigned char* mb = mask + b * ms0 * mask_bytes;
  const u32* class_col = classes + (classes_batched ? b * nqt * nkt : 0) + kt;
  const float scale2 = scale * LOG2E;

  // The (head of the group, query tile) pairs in order, i = gi · nqt + qt, skipping tiles the
  // key tile's column blocks (the same for every head).
  const int pairs = groups * nqt;
  auto open_from = [&](int i) {
    while (i < pairs && class_col[(i % nqt) * nkt] == TILE_BLOCKED) ++i;
    return i;
  };
  // Query tile i's Q, dO, lse and D into buffer `buf`.
  auto load_query_tile = [&](int i, int buf) {
    const int h = kvh * groups + i / nqt, q0 = (i % nqt) * BR;
    load_tile_async<D, BR>(qs_ + buf * BR * LDS, q + b * qs0 + h * qs1, q0, sq, qs2);
    load_tile_async<D, BR>(gs_ + buf * BR * LDS, grad + b * gs0 + h * gs1, q0, sq, gs2);
    const long long stat = ((long long)b * heads + h) * sq;
    for (int r = threadIdx.x; r < 2 * BR; r += WARPS * 32) {
      const int row = r % BR;
      const bool in = q0 + row < sq;
      float* dst = (r < BR ? lse_s : delta_s) + buf * BR + row;
      const float* src = (r < BR ? lse : delta) + (in ? stat + q0 + row : 0);
      cp_async4(dst, src, in ? 4 : 0);
    }
  };

  load_tile_async<D, BC>(ks_, k + b * ks0 + kvh * ks1, k0, sk, ks2);
  load_tile_async<D, BC>(vs_, v + b * vs0 + kvh * vs1, k0, sk, vs2);
  int i = open_from(0);
  if (i < pairs) load_query_tile(i, 0);
  cp_async_commit();

  float dka[D / 8][4], dva[D / 8][4];
#pragma unroll
  for (int n = 0; n < D / 8; ++n) {
    dka[n][0] = dka[n][1] = dka[n][2] = dka[n][3] = 0.0f;
    dva[n][0] = dva[n][1] = dva[n][2] = dva[n][3] = 0.0f;
  }

  for (int buf = 0; i < pairs; buf ^= 1) {
    const int next = open_from(i + 1);
    cp_async_wait_all();
    __syncthreads();  // tile i (and K, V) landed for every unit; the other buffer's readers are done
    if (next < pairs) load_query_tile(next, buf ^ 1);
    cp_async_commit();

    const int qt = i % nqt, q0 = qt * BR;
    const u32 cls = class_col[qt * nkt];
    const bf16_t* qt_ = qs_ + buf * BR * LDS;
    const bf16_t* gt_ = gs_ + buf * BR * LDS;
    const float* lt_ = lse_s + buf * BR;
    const float* dt_ = delta_s + buf * BR;

    // Sᵀ = K Qᵀ and dPᵀ = V dOᵀ (the warp's 16 keys × 64 queries): A from the K and V tiles,
    // Q's and dO's rows give the B fragments as they lie.
    float s[BR / 8][4], dp[BR / 8][4];
#pragma unroll
    for (int j = 0; j < BR / 8; ++j)
#pragma unroll
      for (int e = 0; e < 4; ++e) s[j][e] = dp[j][e] = 0.0f;
#pragma unroll
    for (int kk = 0; kk < D / 16; ++kk) {
      u32 ka[4], va[4];
      a_fragment_ldm<D>(ka, ks_, warp * 16, kk, lane);
      a_fragment_ldm<D>(va, vs_, warp * 16, kk, lane);
#pragma unroll
      for (int j = 0; j < BR / 8; j += 2) {
        u32 qb4[4], gb4[4];
        b_fragments_ldm<D>(qb4, qt_, j * 8, kk, lane);
        b_fragments_ldm<D>(gb4, gt_, j * 8, kk, lane);
        mma_bf16(s[j], ka, qb4[0], qb4[1]);
        mma_bf16(s[j + 1], ka, qb4[2], qb4[3]);
        mma_bf16(dp[j], va, gb4[0], gb4[1]);
        mma_bf16(dp[j + 1], va, gb4[2], gb4[3]);
      }
    }
    // Pᵀ in place of Sᵀ, dSᵀ in place of dPᵀ; a column is a query. Only a mixed tile reads the
    // mask: queries past sq have zero Q and dO rows and lse = D = 0, so their dSᵀ and dO add
    // nothing; keys past sk are never stored.
#pragma unroll
    for (int j = 0; j < BR / 8; ++j) {
#pragma unroll
      for (int e = 0; e < 2; ++e) {
        const int c = j * 8 + 2 * t + e;
        const float row_lse2 = lt_[c] * LOG2E, row_delta = dt_[c];
        float p0 = fast_exp2(fmaf(s[j][e], scale2, -row_lse2));
        float p1 = fast_exp2(fmaf(s[j][2 + e], scale2, -row_lse2));
        if (cls == TILE_MIXED) {
          p0 = visible(mb, mask_bytes, ms1, ms2, q0 + c, j0, sq, sk, cls) ? p0 : 0.0f;
          p1 = visible(mb, mask_bytes, ms1, ms2, q0 + c, j1, sq, sk, cls) ? p1 : 0.0f;
        }
        s[j][e] = p0;
        s[j][2 + e] = p1;
        dp[j][e] = p0 * (dp[j][e] - row_delta);
        dp[j][2 + e] = p1 * (dp[j][2 + e] - row_delta);
      }
    }
    // dV += Pᵀ dO, dK += dSᵀ Q: dO's and Q's B fragments come transposed by ldmatrix.
#pragma unroll
    for (int kc = 0; kc < BR / 16; ++kc) {
      u32 pa[4], da[4];
      a_from_accumulators(pa, s[2 * kc], s[2 * kc + 1]);
      a_from_accumulators(da, dp[2 * kc], dp[2 * kc + 1]);
      const int row = (kc * 16 + ((lane >> 3) & 1) * 8 + (lane & 7)) * LDS + (lane >> 4) * 8;
#pragma unroll
      for (int n = 0; n < D / 8; n += 2) {
        u32 g4[4], q4[4];
        ldmatrix_x4_trans(g4, gt_ + row + n * 8);
        ldmatrix_x4_trans(q4, qt_ + row + n * 8);
        mma_bf16(dva[n], pa, g4[0], g4[1]);
        mma_bf16(dva[n + 1], pa, g4[2], g4[3]);
        mma_bf16(dka[n], da, q4[0], q4[1]);
        mma_bf16(dka[n + 1], da, q4[2], q4[3]);
      }
    }
    i = next;
  }

  // This lane's keys j0 and j1 are rows w0 and w0 + 8 of the tile that starts at key k0.
  const int w0 = warp * 16 + g;
  store_rows<D>(dk + b * dks0 + kvh * dks1 + k0 * dks2, dka, w0, w0 + 8, sk - k0, dks2, scale, scale, t);
  store_rows<D>(dv + b * dvs0 + kvh * dvs1 + k0 * dvs2, dva, w0, w0 + 8, sk - k0, dvs2, 1.0f, 1.0f, t);
}

#define FLASH_FORWARD_ENTRY(D)                                                                              \
  extern "C" __global__ void __launch_bounds__(WARPS * 32) flash_forward_d##D(                              \
      const bf16_t* q, const bf16_t* k, const bf16_t* v, const unsigned char* mask, const u32* classes,      \
      bf16_t* out, float* lse, int heads, int kv_heads, int sq, int sk, int nqt, int nkt, int classes_batched, \
      long long qs0, long long qs1, long long qs2, long long ks0, long long ks1, long long ks2, long long vs0, \
      long long vs1, long long vs2, long long os0, long long os1, long long os2, long long ms0, long long ms1, \
      long long ms2, int mask_bytes, float scale) {                                                          \
    flash_forward<D>(q, k, v, mask, classes, out, lse, heads, kv_heads, sq, sk, nqt, nkt, classes_batched, qs0, \
                     qs1, qs2, ks0, ks1, ks2, vs0, vs1, vs2, os0, os1, os2, ms0, ms1, ms2, mask_bytes, scale);  \
  }

FLASH_FORWARD_ENTRY(64)
FLASH_FORWARD_ENTRY(128)

#define FLASH_DQ_ENTRY(D)                                                                                          \
  extern "C" __global__ void __launch_bounds__(WARPS * 32) flash_dq_d##D(                                           \
      const bf16_t* q, const bf16_t* k, const bf16_t* v, const bf16_t* grad, const float* lse, const float* delta, \
      const unsigned char* mask, const u32* classes, bf16_t* dq, int heads, int kv_heads, int sq, int sk, int nqt,  \
      int nkt, int classes_batched, long long qs0, long long qs1, long long qs2, long long ks0, long long ks1,      \
      long long ks2, long long vs0, long long vs1, long long vs2, long long gs0, long long gs1, long long gs2,      \
      long long os0, long long os1, long long os2, long long ms0, long long ms1, long long ms2, int mask_bytes,     \
      float scale) {                                                                                               \
    flash_dq<D>(q, k, v, grad, lse, delta, mask, classes, dq, heads, kv_heads, sq, sk, nqt, nkt, classes_batched,   \
                qs0, qs1, qs2, ks0, ks1, ks2, vs0, vs1, vs2, gs0, gs1, gs2, os0, os1, os2, ms0, ms1, ms2, mask_bytes, \
                scale);                                                                                            \
  }

#define FLASH_DKV_ENTRY(D)                                                                                         \
  extern "C" __global__ void __launch_bounds__(WARPS * 32) flash_dkv_d##D(                                          \
      const bf16_t* q, const bf16_t* k, const bf16_t* v, const bf16_t* grad, const float* lse, const float* delta, \
      const unsigned char* mask, const u32* classes, bf16_t* dk, bf16_t* dv, int heads, int kv_heads, int sq,       \
      int sk, int nqt, int nkt, int classes_batched, long long qs0, long long qs1, long long qs2, long long ks0,     \
      long long ks1, long long ks2, long long vs0, long long vs1, long long vs2, long long gs0, long long gs1,      \
      long long gs2, long long dks0, long long dks1, long long dks2, long long dvs0, long long dvs1, long long dvs2, \
      long long ms0, long long ms1, long long ms2, int mask_bytes, float scale) {                                  \
    flash_dkv<D>(q, k, v, grad, lse, delta, mask, classes, dk, dv, heads, kv_heads, sq, sk, nqt, nkt,               \
                 classes_batched, qs0, qs1, qs2, ks0, ks1, ks2, vs0, vs1, vs2, gs0, gs1, gs2, dks0, dks1, dks2,     \
                 dvs0, dvs1, dvs2, ms0, ms1, ms2, mask_bytes, scale);                                              \
  }

FLASH_DQ_ENTRY(64)
FLASH_DQ_ENTRY(128)
FLASH_DKV_ENTRY(64)
FLASH_DKV_ENTRY(128)

// D = rowsum(dO ⊙ O) [b, h, sq] (f32) for the backward, D / 8 units a row (each reading 16
// bytes of O and of dO, then a shuffle sum): the rows of a warp lie side by side in memory,
// where one unit a row (flash.rs's cube kernel) read 2-byte words 2 KiB apart (round 23: 159 µs
// a layer at the bench shape). Grid: ⌈b·h·sq / (128 / (D / 8))⌉ cubes of 128 units.
template <int D>
__device__ __forceinline__ void flash_delta(const bf16_t* __restrict__ out, const bf16_t* __restrict__ grad,
                                            float* __restrict__ delta, int batch, int heads, int sq,
                                            long long os0, long long os1, long long os2, long long gs0,
                                            long long gs1, long long gs2) {
  constexpr int LANES = D / 8;
  const long long row = ((long long)blockIdx.x * (WARPS * 32) + threadIdx.x) / LANES;
  const int part = threadIdx.x % LANES;
  const long long rows = (long long)batch * heads * sq;
  float sum = 0.0f;
  if (row < rows) {
    const int i = (int)(row % sq), h = (int)((row / sq) % heads);
    const long long b = row / ((long long)sq * heads);
    const uint4 o = *(const uint4*)(out + b * os0 + h * os1 + i * os2 + part * 8);
    const uint4 g = *(const uint4*)(grad + b * gs0 + h * gs1 + i * gs2 + part * 8);
    const u32 ow[4] = {o.x, o.y, o.z, o.w}, gw[4] = {g.x, g.y, g.z, g.w};
#pragma unroll
    for (int w = 0; w < 4; ++w) {
      sum += __uint_as_float(ow[w] << 16) * __uint_as_float(gw[w] << 16);
      sum += __uint_as_float(ow[w] & 0xffff0000u) * __uint_as_float(gw[w] & 0xffff0000u);
    }
  }
#pragma unroll
  for (int m = LANES / 2; m > 0; m /= 2) sum += __shfl_xor_sync(0xffffffffu, sum, m);
  if (row < rows && part == 0) delta[row] = sum;
}

#define FLASH_DELTA_ENTRY(D)                                                                                      \
  extern "C" __global__ void __launch_bounds__(WARPS * 32)                                                       \
      flash_delta_d##D(const bf16_t* out, const bf16_t* grad, float* delta, int batch, int heads, int sq,        \
                       long long os0, long long os1, long long os2, long long gs0, long long gs1, long long gs2) { \
    flash_delta<D>(out, grad, delta, batch, heads, sq, os0, os1, os2, gs0, gs1, gs2);                            \
  }

FLASH_DELTA_ENTRY(64)
FLASH_DELTA_ENTRY(128)
