// Symmetric 6x6 eigen-decomposition (parallel-order cyclic Jacobi, double) and the
// pseudo-inverse solve of one point-to-plane system on 8 lanes of a warp: the finish of the
// p2pl_solve forward. Lane k < 6 holds row k of the matrix and row k of the eigenvectors
// in registers; lanes 6 and 7 hold zero padding, so that the butterfly sums run over a power
// of two. Device code, written against a one-call exchange interface (`lanes.shfl(v, src)`:
// the value v of lane src, every lane calling it together) so that a host test can run the
// same code on emulated lanes.
//
// Same function as eigh6 + pinv_solve6 (eigh6.h) to rounding: the same rotation (the same
// root t of t^2 + 2 theta t - 1 = 0, its sign convention included), the same convergence test
// (upper off-diagonal sum of squares <= 1e-34 of the total, at most 50 sweeps), ascending
// eigenvalues with ties in diagonal order (eigh6's stable sort), and the same kept() rule
// (w > rtol * the largest, the largest > 0). What differs:
//  * the order of the rotations: a sweep is 5 rounds of 3 disjoint pairs (round-robin: round
//    r pairs r with 5 and i with (2r - i) mod 5 for the other i < 5), every pair once per
//    sweep. The three rotations of a round touch disjoint rows and columns, so they commute
//    and their angles come from the matrix at the start of the round; each lane computes the
//    angle of its own pair: the serial chain per sweep is 5 angles instead of 15;
//  * the angle without divisions (two reciprocal square roots, see rotation()), on the
//    matrix scaled by a power of two to a largest entry in [1, 2) (exact; undone on the
//    eigenvalues), so that no square overflows or underflows. Where eigh6's own squares
//    would (float64 entries beyond about 1e154 or under 1e-154) eigh6 stops unconverged and
//    this code does not.
#pragma once

#include <cmath>

#include "hd.h"

namespace unpwc_svdlo {
namespace lanes6 {

#if !defined(__CUDA_ARCH__)
using std::fabs;  // the host test's build
using std::fmax;
using std::ilogb;
using std::ldexp;
#endif

constexpr int kLanes = 8;  // lanes taking part (mask 0xff); 6 rows and 2 of padding

// r[c] of a 6-vector in registers for a run-time c (a select chain; 0 outside [0, 6)).
UNPWC_HD double pick(const double* r, int c) {
  double v = 0.0;
  UNPWC_UNROLL
  for (int j = 0; j < 6; ++j) v = j == c ? r[j] : v;
  return v;
}

UNPWC_HD double rsqrt_d(double x) {
#if defined(__CUDA_ARCH__)
  return rsqrt(x);
#else
  return 1.0 / std::sqrt(x);
#endif
}

UNPWC_HD constexpr int min_i(int a, int b) { return a < b ? a : b; }
UNPWC_HD constexpr int max_i(int a, int b) { return a < b ? b : a; }

// Pair k (0..2) of round r (0..4), p < q; constants once the round loops are unrolled.
UNPWC_HD constexpr int pair_p(int r, int k) {
  return k == 0 ? r : min_i((r + k) % 5, (r + 5 - k) % 5);
}
UNPWC_HD constexpr int pair_q(int r, int k) {
  return k == 0 ? 5 : max_i((r + k) % 5, (r + 5 - k) % 5);
}

// The lane paired with `lane` in round r (padding lanes pair with themselves).
UNPWC_HD int partner(int r, int lane) {
  if (lane >= 6) return lane;
  if (lane == 5) return r;
  if (lane == r) return 5;
  return (2 * r - lane + 10) % 5;
}

// Sum over the 8 lanes by xor butterfly. Every lane ends with the same bits (at each level
// both lanes of a pair add the same two values, and addition commutes), so a decision taken
// on the sum is uniform over the lanes.
template <class Lanes>
UNPWC_HD double sum8(const Lanes& lanes, int lane, double v) {
  v += lanes.shfl(v, lane ^ 4);
  v += lanes.shfl(v, lane ^ 2);
  v += lanes.shfl(v, lane ^ 1);
  return v;
}

// Largest value over the 8 lanes (fmax commutes: uniform like sum8).
template <class Lanes>
UNPWC_HD double max8(const Lanes& lanes, int lane, double v) {
  v = fmax(v, lanes.shfl(v, lane ^ 4));
  v = fmax(v, lanes.shfl(v, lane ^ 2));
  v = fmax(v, lanes.shfl(v, lane ^ 1));
  return v;
}

// The rotation (c, s) = (1, t) / sqrt(1 + t^2) of eigh6, t = sign(theta) / (|theta| +
// sqrt(theta^2 + 1)), theta = d / e, d = aqq - app, e = 2 apq != 0, rewritten with r = |(d, e)|
// and u = |d| + r (no cancellation) as t = sign(theta) |e| / u, c = u / |(u, e)|,
// s = sign(theta) |e| / |(u, e)|. On the scaled matrix |d| and |e| stay under 2^5, so the
// squares cannot overflow; a pair with both under 2^-480 (entries 1e-144 of the largest) is
// left unrotated, apq set to 0 as eigh6 does where its theta^2 overflows.
UNPWC_HD void rotation(double app, double aqq, double apq, double& c, double& s) {
  const double d = aqq - app, e = 2.0 * apq;
  const double ad = fabs(d), ae = fabs(e);
  c = 1.0;
  s = 0.0;
  if (!(fmax(ad, ae) >= 0x1p-480)) return;
  const double q = d * d + e * e;
  const double u = ad + q * rsqrt_d(q);
  const double rho = rsqrt_d(u * u + e * e);
  const double sg = d == 0.0 || (d > 0.0) == (e > 0.0) ? 1.0 : -1.0;  // theta >= 0 (-0 too)
  c = u * rho;
  s = sg * ae * rho;
}

// One round: the rotations of the 3 pairs of round r (j: this lane's partner), A <- J^T A J,
// V <- V J (J the product of the three). Element for element the operations of eigh6's
// rotation.
template <class Lanes>
UNPWC_HD void jacobi_round(const Lanes& lanes, int lane, int r, int j, double a[6],
                           double v[6]) {
  const int lo = min_i(lane, j), hi = max_i(lane, j);
  const double diag = pick(a, lane), mine = pick(a, j);
  const double app = lanes.shfl(diag, lo), aqq = lanes.shfl(diag, hi);
  const double apq = lanes.shfl(mine, lo);  // the upper element a[p][q], as eigh6 reads it
  double c = 1.0, s = 0.0;  // apq == 0 (and the padding): the identity, eigh6's `continue`
  if (apq != 0.0) rotation(app, aqq, apq, c, s);
  // A <- A J, V <- V J: columns p and q of every pair, in each lane's own row.
  UNPWC_UNROLL
  for (int k = 0; k < 3; ++k) {
    const int p = pair_p(r, k), q = pair_q(r, k);
    const double ck = lanes.shfl(c, p), sk = lanes.shfl(s, p);
    const double akp = a[p], akq = a[q];
    a[p] = ck * akp - sk * akq;
    a[q] = sk * akp + ck * akq;
    const double vkp = v[p], vkq = v[q];
    v[p] = ck * vkp - sk * vkq;
    v[q] = sk * vkp + ck * vkq;
  }
  // A <- J^T A: row p becomes c row_p - s row_q, row q becomes s row_p + c row_q, the other
  // row coming from the partner lane (written c * own + (-+s) * other: the same roundings).
  const double sg = lane < j ? -s : s;
  UNPWC_UNROLL
  for (int col = 0; col < 6; ++col) {
    const double other = lanes.shfl(a[col], j);
    a[col] = c * a[col] + sg * other;
  }
  if (apq != 0.0) {
    UNPWC_UNROLL
    for (int col = 0; col < 6; ++col) a[col] = col == j ? 0.0 : a[col];
  }
}

// a: lane k's row of a symmetric 6x6 (destroyed: its diagonal element ends as eigenvalue k,
// unsorted, at the input's scale); v: lane k's row of the eigenvectors (column i belongs to eigenvalue i). Padding
// lanes pass zeros. Returns the number of sweeps run.
template <class Lanes>
UNPWC_HD int eigh6_lanes(const Lanes& lanes, int lane, double a[6], double v[6]) {
  UNPWC_UNROLL
  for (int j = 0; j < 6; ++j) v[j] = j == lane ? 1.0 : 0.0;
  // Largest entry to [1, 2): a = 2^-ex a (exact but for results under 2^-1022 of the largest);
  // no scaling for a zero or non-finite matrix (which stops at sweep 0).
  double big = 0.0;
  UNPWC_UNROLL
  for (int j = 0; j < 6; ++j) big = fmax(big, fabs(a[j]));
  big = max8(lanes, lane, big);
  const int ex = big > 0.0 && big <= 1.7976931348623157e308 ? ilogb(big) : 0;
  UNPWC_UNROLL
  for (int j = 0; j < 6; ++j) a[j] = ldexp(a[j], -ex);
  int sweep = 0;
  for (; sweep < 50; ++sweep) {
    // eigh6's test on the upper triangle only: the two triangles are updated by different
    // lanes and differ by rounding, and a rounding-sized element left below the diagonal
    // where the upper one is exactly 0 would never be rotated away.
    double off = 0.0, diag = 0.0;
    UNPWC_UNROLL
    for (int j = 0; j < 6; ++j) {
      const double sq = a[j] * a[j];
      diag = j == lane ? sq : diag;
      off = j > lane ? off + sq : off;
    }
    off = sum8(lanes, lane, off);
    const double total = sum8(lanes, lane, diag) + 2.0 * off;
    if (!(off > 1e-34 * total)) break;  // also stops on NaN/inf, as eigh6
    UNPWC_UNROLL
    for (int r = 0; r < 5; ++r) jacobi_round(lanes, lane, r, partner(r, lane), a, v);
  }
  UNPWC_UNROLL
  for (int j = 0; j < 6; ++j) a[j] = ldexp(a[j], ex);
  return sweep;
}

// After eigh6_lanes: x[lane] of x = H^+ g (g[lane] in g), the lane's eigenvalue w and its
// position `rank` in ascending order (ties by diagonal position, as eigh6's stable sort).
template <class Lanes>
UNPWC_HD double pinv_solve6_lanes(const Lanes& lanes, int lane, const double a[6],
                                  const double v[6], double g, double rtol, double& w,
                                  int& rank) {
  w = pick(a, lane);
  double wj[6];
  UNPWC_UNROLL
  for (int j = 0; j < 6; ++j) wj[j] = lanes.shfl(w, j);
  rank = 0;
  double wmax = wj[0];  // eigh6's w[5] after the sort (the largest)
  UNPWC_UNROLL
  for (int j = 0; j < 6; ++j) {
    rank += j != lane && (wj[j] < w || (wj[j] == w && j < lane)) ? 1 : 0;
    wmax = wj[j] > wmax ? wj[j] : wmax;
  }
  double x = 0.0;
  UNPWC_UNROLL
  for (int j = 0; j < 6; ++j) {
    const double proj = sum8(lanes, lane, v[j] * g);  // (column j of V) . g
    if (wmax > 0.0 && wj[j] > rtol * wmax) x += proj / wj[j] * v[j];
  }
  return x;
}

}  // namespace lanes6
}  // namespace unpwc_svdlo
