// The NVRTC flash kernels (trainer/src/model/kernels/flash.cu) run on the host: every CUDA
// thread of a cube is a std::thread, and the warp-wide PTX instructions the kernels use
// (mma.sync m16n8k16 bf16, ldmatrix x4 with and without trans, shuffles) are carried out from
// the fragment layouts the PTX ISA documents, all 32 lanes' registers gathered at a warp
// barrier; cp.async copies land at the latest moment the ISA allows (the unit's wait). Per case
// the forward, the D = rowsum(dO ⊙ O) kernel and the dQ and dK/dV kernels run in turn, and o, lse, D, dq, dk, dv are checked against an f64 reference of masked softmax
// attention on the same bf16 inputs, at shapes with partial tiles, grouped heads, key padding
// and a block mask. This checks the kernels' indexing, masking and softmax algebra against the
// documented layouts; a GPU run (`bench kernels` with HYWORLD_FLASH_NVRTC=all) checks the
// layouts themselves.
//
// Build and run (tests/flash_emulated.rs does this, with the rows per cube of flash_plan.rs's
// NvrtcRows::defines and the shared memory they take): g++ -std=c++20 -O2 -pthread
// -fno-strict-aliasing -DFORWARD_ROWS_64=64 -DDQ_ROWS_64=64 -DFORWARD_ROWS_128=64 -DDQ_ROWS_128=64
// -DFLASH_SHARED_BYTES=105472 tests/reference/flash_emulated.cpp -o /tmp/fe && /tmp/fe
// It prints one line per case and exits 1 when an error ‖Δ‖/‖ref‖ exceeds 1e-2 (lse: 1e-3) or
// anything is non-finite.

#include <barrier>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <functional>
#include <random>
#include <thread>
#include <vector>
#include <algorithm>

#define FLASH_HOST_EMULATION
#define TILE_MIXED 1u
#define TILE_BLOCKED 2u
#define __device__
#define __forceinline__ inline
#define __global__
#define __shared__ static
#define __align__(n) __attribute__((aligned(n)))
#define __launch_bounds__(n)
#define __restrict__

struct Dim3 {
  unsigned x = 0, y = 0, z = 0;
};
thread_local Dim3 threadIdx, blockIdx;
struct uint4 {
  unsigned x, y, z, w;
};
inline uint4 make_uint4(unsigned a, unsigned b, unsigned c, unsigned d) { return uint4{a, b, c, d}; }
inline float __expf(float x) { return std::exp(x); }
inline float fast_exp2(float x) { return std::exp2(x); }
inline float __int_as_float(int i) {
  float f;
  std::memcpy(&f, &i, 4);
  return f;
}
inline float __uint_as_float(unsigned u) {
  float f;
  std::memcpy(&f, &u, 4);
  return f;
}
using std::min;

constexpr int kThreads = 128;
std::barrier<>* cube_barrier = nullptr;
std::barrier<>* warp_barrier[kThreads / 32];
inline void __syncthreads() { cube_barrier->arrive_and_wait(); }

// What each lane of a warp puts in for a collective instruction.
struct Lanes {
  float f[32];
  unsigned a[32][4], b[32][2];
  const void* p[32];
};
Lanes lanes[kThreads / 32];
inline int lane_id() { return threadIdx.x & 31; }
inline int warp_id() { return threadIdx.x >> 5; }
inline void warp_sync() { warp_barrier[warp_id()]->arrive_and_wait(); }

inline float bf16_to_f32(unsigned short h) {
  unsigned u = unsigned(h) << 16;
  float f;
  std::memcpy(&f, &u, 4);
  return f;
}
inline unsigned short f32_to_bf16(float f) {  // round to nearest even (inputs finite)
  unsigned u;
  std::memcpy(&u, &f, 4);
  u += 0x7fffu + ((u >> 16) & 1u);
  return (unsigned short)(u >> 16);
}
inline unsigned pack_bf16(float lo, float hi) { return unsigned(f32_to_bf16(lo)) | (unsigned(f32_to_bf16(hi)) << 16); }
inline float half_of(unsigned reg, int half) { return bf16_to_f32((unsigned short)(half ? reg >> 16 : reg & 0xffffu)); }

inline float __shfl_xor_sync(unsigned, float x, int mask) {
  Lanes& w = lanes[warp_id()];
  w.f[lane_id()] = x;
  warp_sync();
  float r = w.f[lane_id() ^ mask];
  warp_sync();
  return r;
}

// The PTX ISA's m16n8k16 .bf16 layouts (groupID g = lane / 4, t = lane % 4): A register i holds
// row g + 8·(i & 1), columns 2t + 8·(i >> 1) + {0, 1}; B register i rows (k) 2t + 8i + {0, 1},
// column g; C element i row g + 8·(i >> 1), column 2t + (i & 1).
inline void mma_bf16(float* c, const unsigned* a, unsigned b0, unsigned b1) {
  Lanes& w = lanes[warp_id()];
  const int l = lane_id();
  for (int i = 0; i < 4; ++i) w.a[l][i] = a[i];
  w.b[l][0] = b0;
  w.b[l][1] = b1;
  warp_sync();
  auto A = [&](int r, int k) {
    return half_of(w.a[(r % 8) * 4 + (k % 8) / 2][(r >= 8 ? 1 : 0) + (k >= 8 ? 2 : 0)], k % 2);
  };
  auto B = [&](int k, int n) { return half_of(w.b[n * 4 + (k % 8) / 2][k >= 8 ? 1 : 0], k % 2); };
  const int g = l / 4, t = l % 4;
  float out[4];
  for (int i = 0; i < 4; ++i) {
    const int r = g + 8 * (i >> 1), n = 2 * t + (i & 1);
    float acc = c[i];
    for (int k = 0; k < 16; ++k) acc += A(r, k) * B(k, n);
    out[i] = acc;
  }
  warp_sync();
  for (int i = 0; i < 4; ++i) c[i] = out[i];
}

// ldmatrix .x4 .trans: lanes 8i..8i+7 give the row addresses of matrix i; lane T's register i
// holds matrix i's rows 2·(T % 4) and +1 at column T / 4 (lower row in the low half).
inline void ldmatrix_x4_trans(unsigned* r, const unsigned short* p) {
  Lanes& w = lanes[warp_id()];
  const int l = lane_id();
  w.p[l] = p;
  warp_sync();
  for (int i = 0; i < 4; ++i) {
    const unsigned short* row0 = (const unsigned short*)w.p[8 * i + 2 * (l % 4)];
    const unsigned short* row1 = (const unsigned short*)w.p[8 * i + 2 * (l % 4) + 1];
    r[i] = unsigned(row0[l / 4]) | (unsigned(row1[l / 4]) << 16);
  }
  warp_sync();
}

// ldmatrix .x4: lanes 8i..8i+7 give the row addresses of matrix i; lane T's register i holds
// matrix i's row T / 4 at columns 2·(T % 4) and +1 (the lower column in the low half).
inline void ldmatrix_x4(unsigned* r, const unsigned short* p) {
  Lanes& w = lanes[warp_id()];
  const int l = lane_id();
  w.p[l] = p;
  warp_sync();
  for (int i = 0; i < 4; ++i) {
    const unsigned short* row = (const unsigned short*)w.p[8 * i + l / 4];
    r[i] = unsigned(row[2 * (l % 4)]) | (unsigned(row[2 * (l % 4) + 1]) << 16);
  }
  warp_sync();
}

// cp.async as late as the PTX ISA lets it land: each unit's copies wait in a queue until its
// cp.async.wait_group, so a kernel that reads a tile before waiting for it reads stale bytes.
struct PendingCopy {
  void* dst;
  const void* src;
  int bytes, size;
};
thread_local std::vector<PendingCopy> pending_copies;
inline void cp_async16(void* dst, const void* src, int bytes) { pending_copies.push_back({dst, src, bytes, 16}); }
inline void cp_async4(void* dst, const void* src, int bytes) { pending_copies.push_back({dst, src, bytes, 4}); }
inline void cp_async_commit() {}
inline void cp_async_wait_all() {
  for (const PendingCopy& c : pending_copies) {
    std::memset(c.dst, 0, c.size);
    std::memcpy(c.dst, c.src, c.bytes);
  }
  pending_copies.clear();
}

// Dynamic shared memory: one block for every cube (they run one at a time) of
// FLASH_SHARED_BYTES, a -D option: the most any kernel takes by NvrtcRows::shared_bytes, the
// launches' own figure. A canary after it catches a kernel that lays out more than that.
#ifndef FLASH_SHARED_BYTES
#error "the emulation takes FLASH_SHARED_BYTES (tests/flash_emulated.rs passes it)"
#endif
struct alignas(16) SharedBlock {
  unsigned char bytes[FLASH_SHARED_BYTES];
  unsigned char canary[4096];
};
SharedBlock shared_block;
#define FLASH_DYNAMIC_SHARED(name) unsigned char* name = shared_block.bytes
#include "../../trainer/src/model/kernels/flash.cu"

// Runs `kernel` over grid (x, y, z), one cube at a time, kThreads host threads a cube.
void launch(int gx, int gy, int gz, const std::function<void()>& kernel) {
  std::memset(shared_block.canary, 0xa5, sizeof shared_block.canary);
  cube_barrier = new std::barrier<>(kThreads);
  for (int w = 0; w < kThreads / 32; ++w) warp_barrier[w] = new std::barrier<>(32);
  for (int bz = 0; bz < gz; ++bz)
    for (int by = 0; by < gy; ++by)
      for (int bx = 0; bx < gx; ++bx) {
        std::vector<std::thread> units;
        for (int u = 0; u < kThreads; ++u)
          units.emplace_back([&, u] {
            threadIdx = Dim3{unsigned(u), 0, 0};
            blockIdx = Dim3{unsigned(bx), unsigned(by), unsigned(bz)};
            kernel();
          });
        for (auto& t : units) t.join();
      }
  for (int w = 0; w < kThreads / 32; ++w) delete warp_barrier[w];
  delete cube_barrier;
  for (unsigned char c : shared_block.canary) {
    if (c != 0xa5) {
      std::printf("a kernel wrote past FLASH_SHARED_BYTES = %d of shared memory\n", FLASH_SHARED_BYTES);
      std::exit(1);
    }
  }
}

// ‖got − ref‖ / ‖ref‖, and whether every value of got is finite.
struct Error {
  double num = 0, den = 0;
  bool finite = true;
  void add(double got, double ref) {
    finite = finite && std::isfinite(got);
    num += (got - ref) * (got - ref);
    den += ref * ref;
  }
  double rel() const { return std::sqrt(num / std::max(den, 1e-30)); }
};

struct Case {
  const char* name;
  int b, h, kv, sq, sk, d, mb;
  bool causal;
  std::vector<int> lengths;  // key padding per mask row (empty: none)
  int hole_end;              // block mask: keys >= hole_end hidden from queries... (0: none)
  int late_rows = 0;         // queries below this see no key of the first 64 (a row fully masked in a tile others see)
  int empty_rows = 0;        // queries below this see no key at all (o 0, lse 0, no gradient)
};

int main() {
  const std::vector<Case> cases = {
      {"causal 130, 2 heads per kv, d 64", 1, 4, 2, 130, 130, 64, 1, true, {}, 0},
      {"causal + key padding 100/61, d 64", 2, 4, 2, 100, 100, 64, 2, true, {100, 61}, 0},
      {"causal 77, 4 heads per kv, d 128", 2, 4, 1, 77, 77, 128, 1, true, {}, 0},
      {"1 head per kv, no mask, d 64", 1, 2, 2, 70, 150, 64, 1, false, {}, 0},
      {"block mask 5 x 133, d 128", 2, 4, 2, 5, 133, 128, 2, false, {70, 128}, 128},
      {"rows masked in a tile or everywhere, d 64", 1, 2, 1, 150, 150, 64, 1, false, {}, 0, 40, 7},
  };
  std::mt19937_64 rng(7);
  std::normal_distribution<float> normal(0.0f, 1.0f);
  bool ok = true;
  for (const Case& c : cases) {
    auto draw = [&](size_t n, float sd) {
      std::vector<unsigned short> x(n);
      for (auto& e : x) e = f32_to_bf16(normal(rng) * sd);
      return x;
    };
    const size_t nq = size_t(c.b) * c.h * c.sq * c.d, nk = size_t(c.b) * c.kv * c.sk * c.d;
    auto q = draw(nq, 2.0f), k = draw(nk, 2.0f), v = draw(nk, 1.0f);
    // The mask [mb, sq, sk], true (1) = blocked, as `bench kernels` builds it: causal, key
    // padding (keys past the row's length), the expert's block (queries see the prefix up to
    // the row's length and every key from hole_end on).
    std::vector<unsigned char> mask(size_t(c.mb) * c.sq * c.sk, 0);
    for (int m = 0; m < c.mb; ++m)
      for (int i = 0; i < c.sq; ++i)
        for (int j = 0; j < c.sk; ++j) {
          bool blocked = c.causal && j > i;
          if (!c.lengths.empty()) {
            const int len = c.lengths[m];
            blocked = blocked || (c.hole_end ? (j >= len && j < c.hole_end) : j >= len);
          }
          blocked = blocked || (i < c.late_rows && j < 64) || i < c.empty_rows;
          mask[(size_t(m) * c.sq + i) * c.sk + j] = blocked;
        }
    const int nqt = (c.sq + 63) / 64, nkt = (c.sk + 63) / 64;
    std::vector<unsigned> classes(size_t(c.mb) * nqt * nkt);
    for (int m = 0; m < c.mb; ++m)
      for (int qt = 0; qt < nqt; ++qt)
        for (int kt = 0; kt < nkt; ++kt) {
          int open = 0, shut = 0;
          for (int i = qt * 64; i < std::min(c.sq, qt * 64 + 64); ++i)
            for (int j = kt * 64; j < std::min(c.sk, kt * 64 + 64); ++j)
              (mask[(size_t(m) * c.sq + i) * c.sk + j] ? shut : open)++;
          classes[(size_t(m) * nqt + qt) * nkt + kt] = open == 0 ? TILE_BLOCKED : shut == 0 ? 0u : TILE_MIXED;
        }
    // o, dq in [b, sq, h, d] memory seen as [b, h, sq, d], dk, dv in [b, sk, kv, d] (the
    // layouts the model's forward and flash.rs's backward make); q, k, v, dO contiguous.
    auto g = draw(nq, 1.0f);
    std::vector<unsigned short> o(nq, 0xffffu), dq(nq, 0xffffu), dk(nk, 0xffffu), dv(nk, 0xffffu);
    std::vector<float> lse(size_t(c.b) * c.h * c.sq, NAN), delta(size_t(c.b) * c.h * c.sq, NAN);
    const long long qs[3] = {(long long)c.h * c.sq * c.d, (long long)c.sq * c.d, c.d};
    const long long ks[3] = {(long long)c.kv * c.sk * c.d, (long long)c.sk * c.d, c.d};
    const long long os[3] = {(long long)c.sq * c.h * c.d, c.d, (long long)c.h * c.d};
    const long long kos[3] = {(long long)c.sk * c.kv * c.d, c.d, (long long)c.kv * c.d};
    const long long ms[3] = {c.mb > 1 ? (long long)c.sq * c.sk : 0, c.sk, 1};
    const float scale = 1.0f / std::sqrt(float(c.d));
    const bool wide = c.d == 128;
    const int forward_rows = wide ? FORWARD_ROWS(128) : FORWARD_ROWS(64);
    launch((c.sq + forward_rows - 1) / forward_rows, c.h, c.b, [&] {
      (wide ? flash_forward_d128 : flash_forward_d64)(q.data(), k.data(), v.data(), mask.data(), classes.data(), o.data(),
                                                      lse.data(), c.h, c.kv, c.sq, c.sk, nqt, nkt, c.mb > 1, qs[0], qs[1],
                                                      qs[2], ks[0], ks[1], ks[2], ks[0], ks[1], ks[2], os[0], os[1], os[2],
                                                      ms[0], ms[1], ms[2], 1, scale);
    });
    // D = rowsum(dO ⊙ O) by the delta kernel, checked against the same sum in f64.
    const int delta_rows = 128 / (c.d / 8);
    launch((c.b * c.h * c.sq + delta_rows - 1) / delta_rows, 1, 1, [&] {
      (wide ? flash_delta_d128 : flash_delta_d64)(o.data(), g.data(), delta.data(), c.b, c.h, c.sq, os[0], os[1], os[2],
                                                  qs[0], qs[1], qs[2]);
    });
    Error edelta;
    for (int b = 0; b < c.b; ++b)
      for (int h = 0; h < c.h; ++h)
        for (int i = 0; i < c.sq; ++i) {
          double sum = 0;
          for (int e = 0; e < c.d; ++e)
            sum += double(bf16_to_f32(o[b * os[0] + h * os[1] + i * os[2] + e])) *
                   bf16_to_f32(g[b * qs[0] + h * qs[1] + i * qs[2] + e]);
          edelta.add(delta[(size_t(b) * c.h + h) * c.sq + i], sum);
        }
    const int dq_rows = wide ? DQ_ROWS(128) : DQ_ROWS(64);
    launch((c.sq + dq_rows - 1) / dq_rows, c.h, c.b, [&] {
      (wide ? flash_dq_d128 : flash_dq_d64)(q.data(), k.data(), v.data(), g.data(), lse.data(), delta.data(), mask.data(),
                                            classes.data(), dq.data(), c.h, c.kv, c.sq, c.sk, nqt, nkt, c.mb > 1, qs[0],
                                            qs[1], qs[2], ks[0], ks[1], ks[2], ks[0], ks[1], ks[2], qs[0], qs[1], qs[2],
                                            os[0], os[1], os[2], ms[0], ms[1], ms[2], 1, scale);
    });
    launch(nkt, c.kv, c.b, [&] {
      (wide ? flash_dkv_d128 : flash_dkv_d64)(q.data(), k.data(), v.data(), g.data(), lse.data(), delta.data(), mask.data(),
                                              classes.data(), dk.data(), dv.data(), c.h, c.kv, c.sq, c.sk, nqt, nkt, c.mb > 1,
                                              qs[0], qs[1], qs[2], ks[0], ks[1], ks[2], ks[0], ks[1], ks[2], qs[0], qs[1],
                                              qs[2], kos[0], kos[1], kos[2], kos[0], kos[1], kos[2], ms[0], ms[1], ms[2], 1,
                                              scale);
    });
    // The f64 reference: P = softmax(scale · q kᵀ, masked), o = P v; dP = dO vᵀ,
    // dS = P ⊙ (dP − rowsum(dO ⊙ o)), dq = scale · dS k, dk = scale · Σ_heads dSᵀ q, dv = Σ_heads Pᵀ dO.
    auto at = [&](const std::vector<unsigned short>& x, size_t i) { return double(bf16_to_f32(x[i])); };
    std::vector<double> dk_ref(nk, 0.0), dv_ref(nk, 0.0);
    Error eo, else_, edq, edk, edv;
    for (int b = 0; b < c.b; ++b)
      for (int h = 0; h < c.h; ++h) {
        const int kvh = h / (c.h / c.kv);
        const int m = c.mb > 1 ? b : 0;
        for (int i = 0; i < c.sq; ++i) {
          const size_t qi = ((size_t(b) * c.h + h) * c.sq + i) * c.d;
          auto kj = [&](int j) { return ((size_t(b) * c.kv + kvh) * c.sk + j) * c.d; };
          std::vector<double> p(c.sk, 0.0);
          double mx = -INFINITY;
          for (int j = 0; j < c.sk; ++j) {
            if (mask[(size_t(m) * c.sq + i) * c.sk + j]) continue;
            double dot = 0;
            for (int e = 0; e < c.d; ++e) dot += at(q, qi + e) * at(k, kj(j) + e);
            p[j] = dot * scale;
            mx = std::max(mx, p[j]);
          }
          double l = 0;
          for (int j = 0; j < c.sk; ++j) {
            const bool open = !mask[(size_t(m) * c.sq + i) * c.sk + j];
            p[j] = open ? std::exp(p[j] - mx) : 0.0;
            l += p[j];
          }
          for (int j = 0; j < c.sk; ++j) p[j] = l > 0 ? p[j] / l : 0.0;
          else_.add(lse[(size_t(b) * c.h + h) * c.sq + i], l > 0 ? mx + std::log(l) : 0.0);
          std::vector<double> orow(c.d, 0.0), dqrow(c.d, 0.0);
          for (int e = 0; e < c.d; ++e)
            for (int j = 0; j < c.sk; ++j) orow[e] += p[j] * at(v, kj(j) + e);
          double rowsum = 0;
          for (int e = 0; e < c.d; ++e) {
            eo.add(at(o, b * os[0] + h * os[1] + i * os[2] + e), orow[e]);
            rowsum += at(g, qi + e) * orow[e];
          }
          for (int j = 0; j < c.sk; ++j) {
            if (p[j] == 0.0) continue;
            double dpj = 0;
            for (int e = 0; e < c.d; ++e) dpj += at(g, qi + e) * at(v, kj(j) + e);
            const double ds = p[j] * (dpj - rowsum);
            for (int e = 0; e < c.d; ++e) {
              dqrow[e] += scale * ds * at(k, kj(j) + e);
              dk_ref[kj(j) + e] += scale * ds * at(q, qi + e);
              dv_ref[kj(j) + e] += p[j] * at(g, qi + e);
            }
          }
          for (int e = 0; e < c.d; ++e) edq.add(at(dq, b * os[0] + h * os[1] + i * os[2] + e), dqrow[e]);
        }
      }
    for (int b = 0; b < c.b; ++b)
      for (int kvh = 0; kvh < c.kv; ++kvh)
        for (int j = 0; j < c.sk; ++j)
          for (int e = 0; e < c.d; ++e) {
            const size_t ref = ((size_t(b) * c.kv + kvh) * c.sk + j) * c.d + e;
            const size_t got = b * kos[0] + kvh * kos[1] + j * kos[2] + e;
            edk.add(at(dk, got), dk_ref[ref]);
            edv.add(at(dv, got), dv_ref[ref]);
          }
    const bool finite = eo.finite && else_.finite && edelta.finite && edq.finite && edk.finite && edv.finite;
    const double worst = std::max({eo.rel(), edq.rel(), edk.rel(), edv.rel()});
    const bool held = finite && worst <= 1e-2 && else_.rel() <= 1e-3 && edelta.rel() <= 1e-5;
    ok = ok && held;
    std::printf("%-40s o %.2e lse %.2e delta %.2e dq %.2e dk %.2e dv %.2e%s\n", c.name, eo.rel(), else_.rel(),
                edelta.rel(), edq.rel(), edk.rel(), edv.rel(), held ? "" : (finite ? "  FAILED" : "  NON-FINITE"));
  }
  return ok ? 0 : 1;
}
