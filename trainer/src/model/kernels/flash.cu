// Flash attention as CUDA C, compiled by NVRTC at run time (flash_nvrtc.rs): the forward and
// the two backward kernels in the FlashAttention-2 layout, where the cube kernels (flash.rs)
// cannot go. cubecl's matrix-unit fragments hide which lane holds which element, so its kernels
// store every score tile to shared memory for the softmax and read it back for the next
// product. Here the products are PTX `mma.sync.m16n8k16` with the documented fragment layout:
// a warp's 16 rows stay in registers (S, P, dP, dS and the output accumulators), row
// reductions are quad shuffles, and an accumulator's registers become the next product's A
// fragment in place. Only the streamed tiles pass through shared memory.
//
// Same contracts as flash.rs's kernels: q [b, h, sq, D], k and v [b, kvh, sk, D], dO like q
// (bf16, the last stride 1), a mask read only on tiles classed mixed, tile classes
// [mb, nqt, nkt] for 64 × 64 tiles; the forward writes o (bf16, any strides with the last 1) and
// lse [b, h, sq] (f32; lse 0 and o 0 on rows with no visible key); the backward takes lse and
// D = rowsum(dO ⊙ O) [b, h, sq] (f32) and writes dq, dk, dv (bf16). No headers: NVRTC's
// built-ins only.

typedef unsigned short bf16_t;
typedef unsigned int u32;

#define BR 64
#define BC 64
#define WARPS 4
// TILE_BLOCKED and TILE_MIXED come from flash_plan.rs, as -D options.
#define MASKED -1.0e30f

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
#endif

__device__ __forceinline__ float quad_max(float x) {
  x = fmaxf(x, __shfl_xor_sync(0xffffffffu, x, 1));
  return fmaxf(x, __shfl_xor_sync(0xffffffffu, x, 2));
}

__device__ __forceinline__ float quad_sum(float x) {
  x += __shfl_xor_sync(0xffffffffu, x, 1);
  return x + __shfl_xor_sync(0xffffffffu, x, 2);
}

// Rows row0..row0 + 64 of a [len, D] matrix at `src` (row stride rs, 16-byte aligned rows) into
// `dst` [64][D + 8]; rows at or past len become zeros. All units of the cube take part.
template <int D>
__device__ __forceinline__ void load_tile(bf16_t* dst, const bf16_t* src, int row0, int len, long long rs) {
  for (int idx = threadIdx.x; idx < 64 * (D / 8); idx += WARPS * 32) {
    const int r = idx / (D / 8), c = (idx % (D / 8)) * 8;
    uint4 x = make_uint4(0u, 0u, 0u, 0u);
    if (row0 + r < len) x = *(const uint4*)(src + (long long)(row0 + r) * rs + c);
    *(uint4*)(dst + r * (D + 8) + c) = x;
  }
}

// An A fragment (rows base + g, base + g + 8; columns 16kk + 2t, +8) of a [rows][D + 8] tile.
template <int D>
__device__ __forceinline__ void a_fragment(u32* a, const bf16_t* tile, int base, int kk, int g, int t) {
  const bf16_t* p0 = tile + (base + g) * (D + 8) + kk * 16 + 2 * t;
  const bf16_t* p1 = p0 + 8 * (D + 8);
  a[0] = *(const u32*)p0;
  a[1] = *(const u32*)p1;
  a[2] = *(const u32*)(p0 + 8);
  a[3] = *(const u32*)(p1 + 8);
}

// An A fragment (rows r0 and r1 = r0 + 8 of the warp; columns 16kk + 2t, +8) read straight from
// a [len, D] matrix in global memory at row stride rs; rows at or past len read as zeros.
__device__ __forceinline__ void a_fragment_global(u32* a, const bf16_t* m, int r0, int r1, int len, long long rs, int kk,
                                                  int t) {
  const int c = kk * 16 + 2 * t;
  a[0] = r0 < len ? *(const u32*)(m + r0 * rs + c) : 0u;
  a[1] = r1 < len ? *(const u32*)(m + r1 * rs + c) : 0u;
  a[2] = r0 < len ? *(const u32*)(m + r0 * rs + c + 8) : 0u;
  a[3] = r1 < len ? *(const u32*)(m + r1 * rs + c + 8) : 0u;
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

// Where a query-tile cube (the forward's and dQ's grid) works: query tile blockIdx.x (the last
// first: causal rows there see the most keys), head blockIdx.y, batch row blockIdx.z; lane
// (g = lane / 4, t = lane % 4) of warp w holds query rows r0 = 16w + g and r1 = r0 + 8 of it.
struct QueryCube {
  int qt, h, b, kvh, lane, g, t, r0, r1;
};

__device__ __forceinline__ QueryCube query_cube(int nqt, int heads, int kv_heads) {
  QueryCube c;
  c.qt = nqt - 1 - (int)blockIdx.x;
  c.h = blockIdx.y;
  c.b = blockIdx.z;
  c.kvh = c.h / (heads / kv_heads);
  c.lane = threadIdx.x & 31;
  c.g = c.lane >> 2;
  c.t = c.lane & 3;
  c.r0 = c.qt * BR + (threadIdx.x >> 5) * 16 + c.g;
  c.r1 = c.r0 + 8;
  return c;
}

// acc[j] += a · tile[j·8 .. j·8 + 8]ᵀ for the 8 column tiles of a 64-row [64][D + 8] tile: the
// warp's 16 rows (A fragments `a`, d in chunks of 16) against every row of `tile`, whose B
// registers are neighbouring dims of one of its rows; and the same for acc2, a2, tile2 unless
// acc2 is null (interleaved: two separate passes make ptxas spill at d 64).
template <int D>
__device__ __forceinline__ void rows_times_tiles(float (*acc)[4], const u32 (*a)[4], const bf16_t* tile,
                                                 float (*acc2)[4], const u32 (*a2)[4], const bf16_t* tile2, int g,
                                                 int t) {
#pragma unroll
  for (int j = 0; j < 8; ++j) {
    const bf16_t* r = tile + (j * 8 + g) * (D + 8) + 2 * t;
    const bf16_t* r2 = acc2 ? tile2 + (j * 8 + g) * (D + 8) + 2 * t : nullptr;
#pragma unroll
    for (int kk = 0; kk < D / 16; ++kk) {
      mma_bf16(acc[j], a[kk], *(const u32*)(r + kk * 16), *(const u32*)(r + kk * 16 + 8));
      if (acc2) mma_bf16(acc2[j], a2[kk], *(const u32*)(r2 + kk * 16), *(const u32*)(r2 + kk * 16 + 8));
    }
  }
}

// acc += h · tile for the warp's 16 × 64 matrix h held as 8 accumulator tiles (rounded to bf16
// and repacked in place as A fragments, 16 columns at a time) and a [64][D + 8] tile, whose B
// fragments (two neighbouring rows at one column) come transposed by ldmatrix.
template <int D>
__device__ __forceinline__ void held_times_tile(float (*acc)[4], const float (*h)[4], const bf16_t* tile, int lane) {
#pragma unroll
  for (int kc = 0; kc < 4; ++kc) {
    u32 a[4];
    a_from_accumulators(a, h[2 * kc], h[2 * kc + 1]);
    const bf16_t* r = tile + (kc * 16 + ((lane >> 3) & 1) * 8 + (lane & 7)) * (D + 8) + (lane >> 4) * 8;
#pragma unroll
    for (int n = 0; n < D / 8; n += 2) {
      u32 b4[4];
      ldmatrix_x4_trans(b4, r + n * 8);
      mma_bf16(acc[n], a, b4[0], b4[1]);
      mma_bf16(acc[n + 1], a, b4[2], b4[3]);
    }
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

// One cube: query tile blockIdx.x (the last first: causal rows there see the most keys), head
// blockIdx.y, batch row blockIdx.z. Warp w owns query rows 16w..16w+16 of the tile; lane
// (g = lane / 4, t = lane % 4) holds rows g and g + 8 of them, columns 2t, 2t + 1 of every
// 8-wide accumulator tile.
template <int D>
__device__ __forceinline__ void flash_forward(
    const bf16_t* __restrict__ q, const bf16_t* __restrict__ k, const bf16_t* __restrict__ v,
    const unsigned char* __restrict__ mask, const u32* __restrict__ classes, bf16_t* __restrict__ out,
    float* __restrict__ lse, int heads, int kv_heads, int sq, int sk, int nqt, int nkt, int classes_batched,
    long long qs0, long long qs1, long long qs2, long long ks0, long long ks1, long long ks2, long long vs0,
    long long vs1, long long vs2, long long os0, long long os1, long long os2, long long ms0, long long ms1,
    long long ms2, int mask_bytes, float scale) {
  constexpr int LDS = D + 8;  // a row of 16-byte chunks plus one: conflict-free fragment reads
  __shared__ __align__(16) bf16_t ks_[BC * LDS];
  __shared__ __align__(16) bf16_t vs_[BC * LDS];

  const QueryCube cube = query_cube(nqt, heads, kv_heads);
  const int qt = cube.qt, h = cube.h, b = cube.b, kvh = cube.kvh, lane = cube.lane, g = cube.g, t = cube.t;
  const int r0 = cube.r0, r1 = cube.r1;
  const bf16_t* qb = q + b * qs0 + h * qs1;
  const bf16_t* kb = k + b * ks0 + kvh * ks1;
  const bf16_t* vb = v + b * vs0 + kvh * vs1;
  const unsigned char* mb = mask + b * ms0 * mask_bytes;
  const u32* class_row = classes + (classes_batched ? b * nqt * nkt : 0) + qt * nkt;

  // Q as A fragments, d in chunks of 16: registers 0/1 rows g/g+8 at columns 2t, 2 and 3 at 2t+8.
  u32 qa[D / 16][4];
#pragma unroll
  for (int kk = 0; kk < D / 16; ++kk) a_fragment_global(qa[kk], qb, r0, r1, sq, qs2, kk, t);
  float o[D / 8][4];
#pragma unroll
  for (int n = 0; n < D / 8; ++n) o[n][0] = o[n][1] = o[n][2] = o[n][3] = 0.0f;
  float m0 = MASKED, m1 = MASKED, l0 = 0.0f, l1 = 0.0f;  // l: this lane's part of the row sum

  for (int kt = 0; kt < nkt; ++kt) {
    const u32 cls = class_row[kt];
    if (cls == TILE_BLOCKED) continue;  // the same for the whole cube
    const int k0 = kt * BC;
    __syncthreads();  // the last tile's readers are done
    load_tile<D>(ks_, kb, k0, sk, ks2);
    load_tile<D>(vs_, vb, k0, sk, vs2);
    __syncthreads();

    // S = Q Kᵀ: B[k][n] = K[key n][dim k], so a B register is two neighbouring dims of a key row.
    float s[BC / 8][4] = {};
    rows_times_tiles<D>(s, qa, ks_, nullptr, nullptr, nullptr, g, t);

    // Scale and mask (as flash.rs's `visible`), then the online softmax per row.
    float mx0 = MASKED, mx1 = MASKED;
#pragma unroll
    for (int j = 0; j < BC / 8; ++j) {
#pragma unroll
      for (int e = 0; e < 2; ++e) {
        const int col = k0 + j * 8 + 2 * t + e;
        s[j][e] = visible(mb, mask_bytes, ms1, ms2, r0, col, sq, sk, cls) ? s[j][e] * scale : MASKED;
        s[j][2 + e] = visible(mb, mask_bytes, ms1, ms2, r1, col, sq, sk, cls) ? s[j][2 + e] * scale : MASKED;
        mx0 = fmaxf(mx0, s[j][e]);
        mx1 = fmaxf(mx1, s[j][2 + e]);
      }
    }
    const float mn0 = fmaxf(m0, quad_max(mx0)), mn1 = fmaxf(m1, quad_max(mx1));
    const float alpha0 = __expf(m0 - mn0), alpha1 = __expf(m1 - mn1);
    m0 = mn0;
    m1 = mn1;
    float sum0 = 0.0f, sum1 = 0.0f;
#pragma unroll
    for (int j = 0; j < BC / 8; ++j) {
#pragma unroll
      for (int e = 0; e < 2; ++e) {
        s[j][e] = s[j][e] > -1.0e29f ? __expf(s[j][e] - mn0) : 0.0f;
        s[j][2 + e] = s[j][2 + e] > -1.0e29f ? __expf(s[j][2 + e] - mn1) : 0.0f;
        sum0 += s[j][e];
        sum1 += s[j][2 + e];
      }
    }
    l0 = l0 * alpha0 + sum0;
    l1 = l1 * alpha1 + sum1;
#pragma unroll
    for (int n = 0; n < D / 8; ++n) {
      o[n][0] *= alpha0;
      o[n][1] *= alpha0;
      o[n][2] *= alpha1;
      o[n][3] *= alpha1;
    }

    // O += P V, 16 keys at a time: S's accumulators of key tiles 2c and 2c + 1 are P's A
    // fragment; V's B fragments (two neighbouring keys of a dim) come transposed by ldmatrix.
    held_times_tile<D>(o, s, vs_, lane);
  }

  l0 = quad_sum(l0);
  l1 = quad_sum(l1);
  const float inv0 = l0 > 0.0f ? 1.0f / l0 : 0.0f, inv1 = l1 > 0.0f ? 1.0f / l1 : 0.0f;
  store_rows<D>(out + b * os0 + h * os1, o, r0, r1, sq, os2, inv0, inv1, t);
  if (t == 0 && r0 < sq) lse[((long long)b * heads + h) * sq + r0] = l0 > 0.0f ? m0 + logf(l0) : 0.0f;
  if (t == 0 && r1 < sq) lse[((long long)b * heads + h) * sq + r1] = l1 > 0.0f ? m1 + logf(l1) : 0.0f;
}

// dQ of one query tile (grid as the forward's): Q and dO as A fragments in registers, K and V
// tiles streamed; per key tile S = Q Kᵀ, P = e^(scale·S − lse), dP = dO Vᵀ, dS = P ⊙ (dP − D)
// (bf16, as the cube kernel rounds it), dQ += dS K; dQ · scale at the end.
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
  __shared__ __align__(16) bf16_t ks_[BC * LDS];
  __shared__ __align__(16) bf16_t vs_[BC * LDS];

  const QueryCube cube = query_cube(nqt, heads, kv_heads);
  const int qt = cube.qt, h = cube.h, b = cube.b, kvh = cube.kvh, lane = cube.lane, g = cube.g, t = cube.t;
  const int r0 = cube.r0, r1 = cube.r1;
  const bf16_t* qb = q + b * qs0 + h * qs1;
  const bf16_t* gb = grad + b * gs0 + h * gs1;
  const bf16_t* kb = k + b * ks0 + kvh * ks1;
  const bf16_t* vb = v + b * vs0 + kvh * vs1;
  const unsigned char* mb = mask + b * ms0 * mask_bytes;
  const u32* class_row = classes + (classes_batched ? b * nqt * nkt : 0) + qt * nkt;

  u32 qa[D / 16][4], ga[D / 16][4];
#pragma unroll
  for (int kk = 0; kk < D / 16; ++kk) {
    a_fragment_global(qa[kk], qb, r0, r1, sq, qs2, kk, t);
    a_fragment_global(ga[kk], gb, r0, r1, sq, gs2, kk, t);
  }
  const long long stat = ((long long)b * heads + h) * sq;
  const float lse0 = r0 < sq ? lse[stat + r0] : 0.0f, lse1 = r1 < sq ? lse[stat + r1] : 0.0f;
  const float delta0 = r0 < sq ? delta[stat + r0] : 0.0f, delta1 = r1 < sq ? delta[stat + r1] : 0.0f;
  float acc[D / 8][4];
#pragma unroll
  for (int n = 0; n < D / 8; ++n) acc[n][0] = acc[n][1] = acc[n][2] = acc[n][3] = 0.0f;

  for (int kt = 0; kt < nkt; ++kt) {
    const u32 cls = class_row[kt];
    if (cls == TILE_BLOCKED) continue;
    const int k0 = kt * BC;
    __syncthreads();
    load_tile<D>(ks_, kb, k0, sk, ks2);
    load_tile<D>(vs_, vb, k0, sk, vs2);
    __syncthreads();

    // S = Q Kᵀ and dP = dO Vᵀ: B registers are neighbouring dims of a key's K or V row.
    float s[BC / 8][4] = {}, dp[BC / 8][4] = {};
    rows_times_tiles<D>(s, qa, ks_, dp, ga, vs_, g, t);
    // dS in place of S.
#pragma unroll
    for (int j = 0; j < BC / 8; ++j) {
#pragma unroll
      for (int e = 0; e < 2; ++e) {
        const int col = k0 + j * 8 + 2 * t + e;
        const float p0 = visible(mb, mask_bytes, ms1, ms2, r0, col, sq, sk, cls) ? __expf(s[j][e] * scale - lse0) : 0.0f;
        const float p1 =
            visible(mb, mask_bytes, ms1, ms2, r1, col, sq, sk, cls) ? __expf(s[j][2 + e] * scale - lse1) : 0.0f;
        s[j][e] = p0 * (dp[j][e] - delta0);
        s[j][2 + e] = p1 * (dp[j][2 + e] - delta1);
      }
    }
    // dQ += dS K: K's B fragments (neighbouring keys of a dim) come transposed by ldmatrix.
    held_times_tile<D>(acc, s, ks_, lane);
  }

  store_rows<D>(dq + b * os0 + h * os1, acc, r0, r1, sq, os2, scale, scale, t);
}

#ifndef FLASH_DYNAMIC_SHARED
#define FLASH_DYNAMIC_SHARED(name) extern __shared__ __align__(16) unsigned char name[]
#endif

// Bytes of dynamic shared memory the dK/dV kernel takes: K, V, Q and dO tiles and the 64 rows'
// lse and D.
#define DKV_SHARED_BYTES(D) (4 * 64 * ((D) + 8) * 2 + 2 * 64 * 4)

// dK and dV of one key tile (blockIdx.x) of key/value head blockIdx.y, batch row blockIdx.z,
// summed over the query heads of its group. Warp w owns keys 16w..16w+16 of the tile and works
// on the transposed scores: per query tile Sᵀ = K Qᵀ, Pᵀ = e^(scale·Sᵀ − lse), dPᵀ = V dOᵀ,
// dSᵀ = Pᵀ ⊙ (dPᵀ − D); dV += Pᵀ dO and dK += dSᵀ Q (P and dS rounded to bf16, as the cube
// kernel does); dK · scale at the end.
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
  bf16_t* vs_ = ks_ + 64 * LDS;
  bf16_t* qs_ = vs_ + 64 * LDS;
  bf16_t* gs_ = qs_ + 64 * LDS;
  float* lse_s = (float*)(gs_ + 64 * LDS);
  float* delta_s = lse_s + 64;

  const int kt = blockIdx.x, kvh = blockIdx.y, b = blockIdx.z;
  const int groups = heads / kv_heads;
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31;
  const int g = lane >> 2, t = lane & 3;
  const int k0 = kt * BC;
  const int j0 = k0 + warp * 16 + g, j1 = j0 + 8;  // this lane's two keys
  const unsigned char* mb = mask + b * ms0 * mask_bytes;
  const u32* class_col = classes + (classes_batched ? b * nqt * nkt : 0) + kt;

  load_tile<D>(ks_, k + b * ks0 + kvh * ks1, k0, sk, ks2);
  load_tile<D>(vs_, v + b * vs0 + kvh * vs1, k0, sk, vs2);
  float dka[D / 8][4], dva[D / 8][4];
#pragma unroll
  for (int n = 0; n < D / 8; ++n) {
    dka[n][0] = dka[n][1] = dka[n][2] = dka[n][3] = 0.0f;
    dva[n][0] = dva[n][1] = dva[n][2] = dva[n][3] = 0.0f;
  }

  for (int gi = 0; gi < groups; ++gi) {
    const int h = kvh * groups + gi;
    const bf16_t* qb = q + b * qs0 + h * qs1;
    const bf16_t* gb = grad + b * gs0 + h * gs1;
    const long long stat = ((long long)b * heads + h) * sq;
    for (int qt = 0; qt < nqt; ++qt) {
      const u32 cls = class_col[qt * nkt];
      if (cls == TILE_BLOCKED) continue;
      const int q0 = qt * BR;
      __syncthreads();  // the last tile's readers are done (and K, V are in place)
      load_tile<D>(qs_, qb, q0, sq, qs2);
      load_tile<D>(gs_, gb, q0, sq, gs2);
      for (int i = threadIdx.x; i < 64; i += WARPS * 32) {
        lse_s[i] = q0 + i < sq ? lse[stat + q0 + i] : 0.0f;
        delta_s[i] = q0 + i < sq ? delta[stat + q0 + i] : 0.0f;
      }
      __syncthreads();

      // Sᵀ = K Qᵀ and dPᵀ = V dOᵀ (the warp's 16 keys × 64 queries): A from the K and V tiles,
      // B registers neighbouring dims of a query's Q or dO row.
      float s[BR / 8][4], dp[BR / 8][4];
#pragma unroll
      for (int j = 0; j < BR / 8; ++j) {
        s[j][0] = s[j][1] = s[j][2] = s[j][3] = 0.0f;
        dp[j][0] = dp[j][1] = dp[j][2] = dp[j][3] = 0.0f;
      }
#pragma unroll
      for (int kk = 0; kk < D / 16; ++kk) {
        u32 ka[4], va[4];
        a_fragment<D>(ka, ks_, warp * 16, kk, g, t);
        a_fragment<D>(va, vs_, warp * 16, kk, g, t);
#pragma unroll
        for (int j = 0; j < BR / 8; ++j) {
          const bf16_t* qr = qs_ + (j * 8 + g) * LDS + kk * 16 + 2 * t;
          const bf16_t* gr = gs_ + (j * 8 + g) * LDS + kk * 16 + 2 * t;
          mma_bf16(s[j], ka, *(const u32*)qr, *(const u32*)(qr + 8));
          mma_bf16(dp[j], va, *(const u32*)gr, *(const u32*)(gr + 8));
        }
      }
      // Pᵀ in place of Sᵀ, dSᵀ in place of dPᵀ; a column is a query.
#pragma unroll
      for (int j = 0; j < BR / 8; ++j) {
#pragma unroll
        for (int e = 0; e < 2; ++e) {
          const int c = j * 8 + 2 * t + e;
          const float row_lse = lse_s[c], row_delta = delta_s[c];
          const float p0 = visible(mb, mask_bytes, ms1, ms2, q0 + c, j0, sq, sk, cls) ? __expf(s[j][e] * scale - row_lse) : 0.0f;
          const float p1 =
              visible(mb, mask_bytes, ms1, ms2, q0 + c, j1, sq, sk, cls) ? __expf(s[j][2 + e] * scale - row_lse) : 0.0f;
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
          ldmatrix_x4_trans(g4, gs_ + row + n * 8);
          ldmatrix_x4_trans(q4, qs_ + row + n * 8);
          mma_bf16(dva[n], pa, g4[0], g4[1]);
          mma_bf16(dva[n + 1], pa, g4[2], g4[3]);
          mma_bf16(dka[n], da, q4[0], q4[1]);
          mma_bf16(dka[n + 1], da, q4[2], q4[3]);
        }
      }
    }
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
