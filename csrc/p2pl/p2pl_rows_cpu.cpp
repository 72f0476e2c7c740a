// Row passes of the CPU point-to-plane solve. float32 rows go through fixed-width lanes (the
// loops over `l` vectorise). On x86-64 both passes are compiled twice, for AVX2 (with an
// explicit 8-row xyz deinterleave) and for the baseline ISA, and picked at run time; every
// variant computes the same function bit for bit (the same rows in the same lanes, the same
// operations, no contraction). float64 rows go through the
// scalar per-row algebra of p2pl_math.h.
#include "p2pl/p2pl_rows_cpu.h"

#include <algorithm>
#include <cstdlib>
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#include <immintrin.h>
#endif

#include "p2pl/eigh6.h"
#include "p2pl/p2pl_math.h"
#include "variants.h"

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define UNPWC_X86 1
#else
#define UNPWC_X86 0
#endif

namespace unpwc_svdlo {
namespace {

constexpr int L = 8;                // lanes
constexpr int64_t kBlockRows = 256;  // rows per float partial sum (32 a lane)

#if UNPWC_X86
// 8 consecutive (x, y, z) rows, p[0..24), into x, y and z, each in row order.
__attribute__((target("avx2"))) inline void deinterleave8(const float* p, float* x, float* y,
                                                           float* z) {
  __m256 m03 = _mm256_castps128_ps256(_mm_loadu_ps(p + 0));
  __m256 m14 = _mm256_castps128_ps256(_mm_loadu_ps(p + 4));
  __m256 m25 = _mm256_castps128_ps256(_mm_loadu_ps(p + 8));
  m03 = _mm256_insertf128_ps(m03, _mm_loadu_ps(p + 12), 1);
  m14 = _mm256_insertf128_ps(m14, _mm_loadu_ps(p + 16), 1);
  m25 = _mm256_insertf128_ps(m25, _mm_loadu_ps(p + 20), 1);
  const __m256 xy = _mm256_shuffle_ps(m14, m25, _MM_SHUFFLE(2, 1, 3, 2));
  const __m256 yz = _mm256_shuffle_ps(m03, m14, _MM_SHUFFLE(1, 0, 2, 1));
  _mm256_storeu_ps(x, _mm256_shuffle_ps(m03, xy, _MM_SHUFFLE(2, 0, 3, 0)));
  _mm256_storeu_ps(y, _mm256_shuffle_ps(yz, xy, _MM_SHUFFLE(3, 1, 2, 0)));
  _mm256_storeu_ps(z, _mm256_shuffle_ps(yz, m25, _MM_SHUFFLE(3, 0, 3, 1)));
}

// The inverse: x, y and z of 8 rows (each in row order) into p[0..24) as (x, y, z) rows.
// Per 128-bit lane (rows 0-3 and 4-7): [x0 y0 z0 x1] [y1 z1 x2 y2] [z2 x3 y3 z3].
__attribute__((target("avx2"))) inline void interleave8(const float* x, const float* y,
                                                         const float* z, float* p) {
  const __m256 X = _mm256_loadu_ps(x), Y = _mm256_loadu_ps(y), Z = _mm256_loadu_ps(z);
  const __m256 xy_lo = _mm256_unpacklo_ps(X, Y);  // x0 y0 x1 y1
  const __m256 xy_hi = _mm256_unpackhi_ps(X, Y);  // x2 y2 x3 y3
  const __m256 t0 = _mm256_shuffle_ps(Z, xy_lo, _MM_SHUFFLE(0, 2, 0, 0));  // z0 . x1 .
  const __m256 o0 = _mm256_shuffle_ps(xy_lo, t0, _MM_SHUFFLE(2, 0, 1, 0));
  const __m256 t1 = _mm256_shuffle_ps(xy_lo, Z, _MM_SHUFFLE(0, 1, 0, 3));  // y1 . z1 .
  const __m256 o1 = _mm256_shuffle_ps(t1, xy_hi, _MM_SHUFFLE(1, 0, 2, 0));
  const __m256 t2 = _mm256_shuffle_ps(Z, xy_hi, _MM_SHUFFLE(0, 2, 0, 2));  // z2 . x3 .
  const __m256 t3 = _mm256_shuffle_ps(xy_hi, Z, _MM_SHUFFLE(0, 3, 0, 3));  // y3 . z3 .
  const __m256 o2 = _mm256_shuffle_ps(t2, t3, _MM_SHUFFLE(2, 0, 2, 0));
  _mm256_storeu_ps(p + 0, _mm256_permute2f128_ps(o0, o1, 0x20));
  _mm256_storeu_ps(p + 8, _mm256_permute2f128_ps(o2, o0, 0x30));
  _mm256_storeu_ps(p + 16, _mm256_permute2f128_ps(o1, o2, 0x31));
}
#endif

#if UNPWC_X86
// The AVX2 variants run where the CPU has AVX2, unless a test named the p2pl_cpu variant
// "baseline" (variants.h) to check that both agree bit for bit.
bool use_avx2() {
  static const bool cpu = __builtin_cpu_supports("avx2");
  return cpu && variant(VariantOp::kP2plCpu)[0] == 'a';
}
#endif

// Upper-triangle (i, j) of each of the 21 entries, in tri_index order.
constexpr int kTi[21] = {0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 4, 4, 5};
constexpr int kTj[21] = {0, 1, 2, 3, 4, 5, 1, 2, 3, 4, 5, 2, 3, 4, 5, 3, 4, 5, 4, 5, 5};

// Rows r .. r+L-1 as structure-of-arrays lanes; rows at or past r1 get zero weight.
struct Lanes {
  float s[3][L], t[3][L], n[3][L], w[L];
  float a[6][L], b[L];

  template <bool kAvx2 = false>
  inline __attribute__((always_inline)) void load(const float* sp, const float* tp,
                                                  const float* np, const float* wp, int64_t r,
                                                  int64_t r1) {
#if UNPWC_X86
    if (kAvx2 && r + L <= r1) {
      deinterleave8(sp + 3 * r, s[0], s[1], s[2]);
      deinterleave8(tp + 3 * r, t[0], t[1], t[2]);
      deinterleave8(np + 3 * r, n[0], n[1], n[2]);
      for (int l = 0; l < L; ++l) w[l] = wp == nullptr ? 1.0f : wp[r + l];
    } else
#endif
    if (r + L <= r1) {
      for (int l = 0; l < L; ++l) {
        for (int c = 0; c < 3; ++c) {
          s[c][l] = sp[3 * (r + l) + c];
          t[c][l] = tp[3 * (r + l) + c];
          n[c][l] = np[3 * (r + l) + c];
        }
        w[l] = wp == nullptr ? 1.0f : wp[r + l];
      }
    } else {
      for (int l = 0; l < L; ++l) {
        const bool live = r + l < r1;
        for (int c = 0; c < 3; ++c) {
          s[c][l] = live ? sp[3 * (r + l) + c] : 0.0f;
          t[c][l] = live ? tp[3 * (r + l) + c] : 0.0f;
          n[c][l] = live ? np[3 * (r + l) + c] : 0.0f;
        }
        w[l] = live ? (wp == nullptr ? 1.0f : wp[r + l]) : 0.0f;
      }
    }
    // p2pl_row, lane by lane (same operations, same order).
    for (int l = 0; l < L; ++l) {
      a[0][l] = s[1][l] * n[2][l] - s[2][l] * n[1][l];
      a[1][l] = s[2][l] * n[0][l] - s[0][l] * n[2][l];
      a[2][l] = s[0][l] * n[1][l] - s[1][l] * n[0][l];
      a[3][l] = n[0][l];
      a[4][l] = n[1][l];
      a[5][l] = n[2][l];
      b[l] = (n[0][l] * (t[0][l] - s[0][l]) + n[1][l] * (t[1][l] - s[1][l])) +
             n[2][l] * (t[2][l] - s[2][l]);
    }
  }
};

template <bool kAvx2>
inline __attribute__((always_inline)) void accumulate_body(const float* sp, const float* tp,
                                                           const float* np, const float* wp,
                                                           int64_t r0, int64_t r1, double* out) {
  double h[kAcc] = {};
  Lanes x;
  for (int64_t q0 = r0; q0 < r1; q0 += kBlockRows) {
    const int64_t q1 = std::min(r1, q0 + kBlockRows);
    alignas(32) float acc[kAcc][L] = {};
    for (int64_t r = q0; r < q1; r += L) {
      x.template load<kAvx2>(sp, tp, np, wp, r, q1);
      alignas(32) float wa[6][L];
      for (int i = 0; i < 6; ++i)
        for (int l = 0; l < L; ++l) wa[i][l] = x.w[l] * x.a[i][l];
#pragma GCC unroll 21
      for (int e = 0; e < 21; ++e)
        for (int l = 0; l < L; ++l) acc[e][l] += wa[kTi[e]][l] * x.a[kTj[e]][l];
#pragma GCC unroll 6
      for (int i = 0; i < 6; ++i)
        for (int l = 0; l < L; ++l) acc[21 + i][l] += wa[i][l] * x.b[l];
    }
    for (int e = 0; e < kAcc; ++e)
      for (int l = 0; l < L; ++l) h[e] += static_cast<double>(acc[e][l]);
  }
  for (int e = 0; e < kAcc; ++e) out[e] = h[e];
}

#if UNPWC_X86
__attribute__((target("avx2"))) void accumulate_avx2(const float* sp, const float* tp,
                                                     const float* np, const float* wp,
                                                     int64_t r0, int64_t r1, double* out) {
  accumulate_body<true>(sp, tp, np, wp, r0, r1, out);
}
#endif

void accumulate_f32(const float* sp, const float* tp, const float* np, const float* wp,
                    int64_t r0, int64_t r1, double* out) {
#if UNPWC_X86
  if (use_avx2()) return accumulate_avx2(sp, tp, np, wp, r0, r1, out);
#endif
  accumulate_body<false>(sp, tp, np, wp, r0, r1, out);
}

template <bool kAvx2>
inline __attribute__((always_inline)) void backward_body(const float* sp, const float* tp,
                                                         const float* np, const float* wp,
                                                         const double* md, const double* gd,
                                                         int64_t r0, int64_t r1, float* gs,
                                                         float* gt, float* gn, float* gw) {
  float m[6][6], g[6];
  for (int i = 0; i < 6; ++i) {
    g[i] = static_cast<float>(gd[i]);
    for (int j = 0; j < 6; ++j) m[i][j] = static_cast<float>(md[i * 6 + j]);
  }
  Lanes x;
  for (int64_t r = r0; r < r1; r += L) {
    x.template load<kAvx2>(sp, tp, np, wp, r, r1);
    float ga[L] = {}, ama[L] = {}, ab[6][L], bb[L];
    for (int i = 0; i < 6; ++i)
      for (int l = 0; l < L; ++l) ga[l] += g[i] * x.a[i][l];
    for (int i = 0; i < 6; ++i) {
      float ma[L] = {};
      for (int j = 0; j < 6; ++j)
        for (int l = 0; l < L; ++l) ma[l] += m[i][j] * x.a[j][l];
      for (int l = 0; l < L; ++l) {
        ama[l] += ma[l] * x.a[i][l];
        ab[i][l] = x.w[l] * (ma[l] + g[i] * x.b[l]);
      }
    }
    for (int l = 0; l < L; ++l) bb[l] = x.w[l] * ga[l];
    float sb[3][L], tb[3][L], nb[3][L], wb[L];
    const auto& s = x.s;
    const auto& t = x.t;
    const auto& n = x.n;
    for (int l = 0; l < L; ++l) {
      sb[0][l] = (n[1][l] * ab[2][l] - n[2][l] * ab[1][l]) - bb[l] * n[0][l];
      sb[1][l] = (n[2][l] * ab[0][l] - n[0][l] * ab[2][l]) - bb[l] * n[1][l];
      sb[2][l] = (n[0][l] * ab[1][l] - n[1][l] * ab[0][l]) - bb[l] * n[2][l];
      for (int c = 0; c < 3; ++c) tb[c][l] = bb[l] * n[c][l];
      nb[0][l] = (ab[1][l] * s[2][l] - ab[2][l] * s[1][l]) + ab[3][l] + bb[l] * (t[0][l] - s[0][l]);
      nb[1][l] = (ab[2][l] * s[0][l] - ab[0][l] * s[2][l]) + ab[4][l] + bb[l] * (t[1][l] - s[1][l]);
      nb[2][l] = (ab[0][l] * s[1][l] - ab[1][l] * s[0][l]) + ab[5][l] + bb[l] * (t[2][l] - s[2][l]);
      wb[l] = 0.5f * ama[l] + x.b[l] * ga[l];
    }
#if UNPWC_X86
    if (kAvx2 && r + L <= r1) {
      interleave8(sb[0], sb[1], sb[2], gs + 3 * r);
      interleave8(tb[0], tb[1], tb[2], gt + 3 * r);
      interleave8(nb[0], nb[1], nb[2], gn + 3 * r);
      if (gw != nullptr) {
        for (int l = 0; l < L; ++l) gw[r + l] = wb[l];
      }
    } else
#endif
    if (r + L <= r1) {  // a full block: fixed trip counts, the stores vectorise
      for (int l = 0; l < L; ++l) {
        for (int c = 0; c < 3; ++c) {
          gs[3 * (r + l) + c] = sb[c][l];
          gt[3 * (r + l) + c] = tb[c][l];
          gn[3 * (r + l) + c] = nb[c][l];
        }
      }
      if (gw != nullptr) {
        for (int l = 0; l < L; ++l) gw[r + l] = wb[l];
      }
    } else {
      for (int l = 0; l < r1 - r; ++l) {
        for (int c = 0; c < 3; ++c) {
          gs[3 * (r + l) + c] = sb[c][l];
          gt[3 * (r + l) + c] = tb[c][l];
          gn[3 * (r + l) + c] = nb[c][l];
        }
        if (gw != nullptr) gw[r + l] = wb[l];
      }
    }
  }
}

#if UNPWC_X86
__attribute__((target("avx2"))) void backward_avx2(const float* sp, const float* tp,
                                                   const float* np, const float* wp,
                                                   const double* md, const double* gd,
                                                   int64_t r0, int64_t r1, float* gs, float* gt,
                                                   float* gn, float* gw) {
  backward_body<true>(sp, tp, np, wp, md, gd, r0, r1, gs, gt, gn, gw);
}
#endif

void backward_f32(const float* sp, const float* tp, const float* np, const float* wp,
                  const double* md, const double* gd, int64_t r0, int64_t r1, float* gs,
                  float* gt, float* gn, float* gw) {
#if UNPWC_X86
  if (use_avx2()) return backward_avx2(sp, tp, np, wp, md, gd, r0, r1, gs, gt, gn, gw);
#endif
  backward_body<false>(sp, tp, np, wp, md, gd, r0, r1, gs, gt, gn, gw);
}

}  // namespace

void p2pl_accumulate_rows(const float* s, const float* t, const float* n, const float* w,
                          int64_t r0, int64_t r1, double* acc) {
  accumulate_f32(s, t, n, w, r0, r1, acc);
}

void p2pl_accumulate_rows(const double* s, const double* t, const double* n, const double* w,
                          int64_t r0, int64_t r1, double* acc) {
  double h[kAcc] = {};
  for (int64_t r = r0; r < r1; ++r) {
    double a[6], b;
    p2pl_row(s + 3 * r, t + 3 * r, n + 3 * r, a, b);
    const double wr = w == nullptr ? 1.0 : w[r];
    int e = 0;
    for (int i = 0; i < 6; ++i)
      for (int j = i; j < 6; ++j) h[e++] += wr * a[i] * a[j];
    for (int i = 0; i < 6; ++i) h[21 + i] += wr * a[i] * b;
  }
  for (int e = 0; e < kAcc; ++e) acc[e] = h[e];
}

void p2pl_backward_rows(const float* s, const float* t, const float* n, const float* w,
                        const double* m, const double* gbar, int64_t r0, int64_t r1, float* gs,
                        float* gt, float* gn, float* gw) {
  backward_f32(s, t, n, w, m, gbar, r0, r1, gs, gt, gn, gw);
}

void p2pl_backward_rows(const double* s, const double* t, const double* n, const double* w,
                        const double* m, const double* gbar, int64_t r0, int64_t r1, double* gs,
                        double* gt, double* gn, double* gw) {
  const auto* mm = reinterpret_cast<const double(*)[6]>(m);
  for (int64_t r = r0; r < r1; ++r) {
    p2pl_row_backward(s + 3 * r, t + 3 * r, n + 3 * r, w == nullptr ? 1.0 : w[r], mm, gbar,
                      gs + 3 * r, gt + 3 * r, gn + 3 * r, gw == nullptr ? nullptr : gw + r);
  }
}

}  // namespace unpwc_svdlo
