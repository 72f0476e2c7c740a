// The search of the radius index (registration.RadiusIndex): the nearest point of a cloud
// closer than a radius to each query, over a grid of cells as wide as the radius, shared by
// the CPU and CUDA kernels (radius_cpu.cpp, radius_cuda.cu).
//
// The index (built in torch, no host synchronisation): the cloud's cell of every point,
// floor((p - origin) * inv) per axis with inv = 1 / radius rounded to the points' dtype,
// packed into the key (cx * dims[1] + cy) * dims[2] + cz (int64 arithmetic that wraps); the
// keys sorted ascending with the points in that order and their original indices. A point
// within the radius of a query lies in the query's cell or one of its 26 neighbours, so the
// search looks at those 27 keys only: per (dx, dy) column one lower bound for the key of
// dz = -1, then the run of keys up to that of dz = +1 (three lookups where the range wraps).
// Keys of distinct cells may coincide (cells beyond the grid, or a wrapped key): that only
// adds candidates, which the distance test drops. The answer is exact: the nearest point
// with squared distance < radius^2 ((dx*dx + dy*dy) + dz*dz, as knn computes it), ties to
// the lowest original index; none: distance +inf and index 0.
#pragma once

#include <cmath>
#include <cstdint>

#include "hd.h"

namespace unpwc_svdlo {

// A coordinate's cell on one axis, as torch computes the index's own cells; non-finite
// and far-out coordinates are clamped (their cells hold nothing of the cloud's).
template <typename T>
UNPWC_HD int64_t radius_cell(T x, T origin, T inv) {
  const T u = floor((x - origin) * inv);
  constexpr T kFar = static_cast<T>(4.0e18);
  if (!(u > -kFar)) return -static_cast<int64_t>(4000000000000000000LL);
  if (!(u < kFar)) return static_cast<int64_t>(4000000000000000000LL);
  return static_cast<int64_t>(u);
}

// The first position of keys[0, n) holding a key >= key.
UNPWC_HD int64_t radius_lower_bound(const int64_t* keys, int64_t n, int64_t key) {
  int64_t lo = 0, hi = n;
  while (lo < hi) {
    const int64_t mid = lo + (hi - lo) / 2;
    if (keys[mid] < key) {
      lo = mid + 1;
    } else {
      hi = mid;
    }
  }
  return lo;
}

template <typename T>
struct RadiusBest {
  T d2;
  int64_t idx;
};

template <typename T>
UNPWC_HD void radius_consider(const T* q, const T* pts, const int64_t* order, int64_t j,
                              T r2, RadiusBest<T>& best) {
  const T* p = pts + 3 * j;
  const T dx = q[0] - p[0], dy = q[1] - p[1], dz = q[2] - p[2];
  const T d2 = (dx * dx + dy * dy) + dz * dz;
  const int64_t i = order[j];
  if (d2 < r2 && (d2 < best.d2 || (d2 == best.d2 && i < best.idx))) {
    best.d2 = d2;
    best.idx = i;
  }
}

// The run of `key` among the sorted keys, each point of it considered.
template <typename T>
UNPWC_HD void radius_scan_key(const T* q, const T* pts, const int64_t* keys,
                              const int64_t* order, int64_t n, int64_t key, T r2,
                              RadiusBest<T>& best) {
  for (int64_t j = radius_lower_bound(keys, n, key); j < n && keys[j] == key; ++j) {
    radius_consider(q, pts, order, j, r2, best);
  }
}

// One query: best.d2 = +inf (pass it in) and best.idx = 0 where no point is within reach.
template <typename T>
UNPWC_HD void radius_search(const T* q, const T* pts, const int64_t* keys,
                            const int64_t* order, int64_t n, const T* origin,
                            const int64_t* dims, T inv, T r2, RadiusBest<T>& best) {
  best.idx = INT64_MAX;
  const int64_t cx = radius_cell(q[0], origin[0], inv);
  const int64_t cy = radius_cell(q[1], origin[1], inv);
  const int64_t cz = radius_cell(q[2], origin[2], inv);
  const uint64_t d1 = static_cast<uint64_t>(dims[1]), d2 = static_cast<uint64_t>(dims[2]);
  for (int64_t dx = -1; dx <= 1; ++dx) {
    for (int64_t dy = -1; dy <= 1; ++dy) {
      const uint64_t base =
          (static_cast<uint64_t>(cx + dx) * d1 + static_cast<uint64_t>(cy + dy)) * d2;
      const int64_t lo = static_cast<int64_t>(base + static_cast<uint64_t>(cz - 1));
      const int64_t hi = static_cast<int64_t>(base + static_cast<uint64_t>(cz + 1));
      if (lo <= hi && hi - lo == 2) {
        for (int64_t j = radius_lower_bound(keys, n, lo); j < n && keys[j] <= hi; ++j) {
          radius_consider(q, pts, order, j, r2, best);
        }
      } else {  // the three keys wrap around the int64 range
        for (int64_t dz = -1; dz <= 1; ++dz) {
          radius_scan_key(q, pts, keys, order, n,
                          static_cast<int64_t>(base + static_cast<uint64_t>(cz + dz)), r2,
                          best);
        }
      }
    }
  }
  if (best.idx == INT64_MAX) best.idx = 0;
}

}  // namespace unpwc_svdlo
