// Voxel mean on the CPU: the arithmetic mean of every occupied cell of side voxel_size.
//
// Cells are ordered lexicographically by their integer coordinates (x, then y, then z), the
// order torch.unique(dim=0) gives, so the output order depends on the set of points only.
// Cell coordinates are packed into one mixed-radix key (which keeps that order), stored above
// the row index in one 64-bit word and sorted with a parallel LSD radix sort; grids of more
// than 2^32 cells fall back to a comparison sort. Sums are accumulated in double in sorted
// order, so the result is deterministic for any thread count.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <numeric>
#include <tuple>
#include <vector>

#include "common.h"
#include "op_args.h"

namespace unpwc_svdlo {
namespace {

constexpr const char* kOp = "voxel_mean";
constexpr double kMaxCell = 9007199254740992.0;  // 2^53: cell indices stay exact
constexpr int64_t kGrain = 16384;                 // rows per parallel block (fixed)

// floor(v) as an integer without a libm call (|v| < 2^53 is checked by the caller).
template <typename T>
inline int64_t floor_int(T v) {
  const int64_t i = static_cast<int64_t>(v);  // truncates toward zero
  return i - (static_cast<T>(i) > v);
}

// Scratch words kept per calling thread and only grown, so that repeated calls on scans of
// similar size neither zero-fill nor fault in fresh pages.
uint64_t* scratch(std::vector<uint64_t>& v, int64_t n) {
  if (static_cast<int64_t>(v.size()) < n) v.resize(n);
  return v.data();
}

// Stable parallel LSD radix sort of n packed (key << 32 | row) words on key bits [0, bits),
// using tmp (n words) as the second buffer; returns the buffer holding the result. Blocks are
// fixed, so the result does not depend on the number of threads. Digits on which every key
// agrees are skipped.
uint64_t* radix_sort_packed(uint64_t* a, uint64_t* tmp, int64_t n, int bits) {
  constexpr int kDigit = 11;
  constexpr int64_t kBins = int64_t(1) << kDigit;
  const int64_t blocks = (n + kGrain - 1) / kGrain;
  std::vector<int64_t> hist(blocks * kBins);
  for (int shift = 32; shift < 32 + bits; shift += kDigit) {
    std::fill(hist.begin(), hist.end(), 0);
    at::parallel_for(0, blocks, 1, [&](int64_t b0, int64_t b1) {
      for (int64_t blk = b0; blk < b1; ++blk) {
        int64_t* h = hist.data() + blk * kBins;
        const int64_t end = std::min(n, (blk + 1) * kGrain);
        for (int64_t i = blk * kGrain; i < end; ++i) ++h[(a[i] >> shift) & (kBins - 1)];
      }
    });
    // Exclusive prefix sum in (digit, block) order: stable across blocks.
    int64_t sum = 0, busy = 0;
    for (int64_t d = 0; d < kBins; ++d) {
      int64_t total = 0;
      for (int64_t blk = 0; blk < blocks; ++blk) {
        const int64_t c = hist[blk * kBins + d];
        hist[blk * kBins + d] = sum;
        sum += c;
        total += c;
      }
      busy += total > 0;
    }
    if (busy <= 1) continue;  // every key has this digit: nothing to reorder
    at::parallel_for(0, blocks, 1, [&](int64_t b0, int64_t b1) {
      for (int64_t blk = b0; blk < b1; ++blk) {
        int64_t* h = hist.data() + blk * kBins;
        const int64_t end = std::min(n, (blk + 1) * kGrain);
        for (int64_t i = blk * kGrain; i < end; ++i) tmp[h[(a[i] >> shift) & (kBins - 1)]++] = a[i];
      }
    });
    std::swap(a, tmp);
  }
  return a;
}

template <typename T>
inline void cell_of(const T* row, T vs, int64_t* c) {
  for (int a = 0; a < 3; ++a) c[a] = floor_int(row[a] / vs);
}

// The passes below are compiled for the common 3- and 4-column clouds (CC = C, so the row
// loops unroll and vectorise) and once for any C (CC = 0).
template <typename T, int CC>
std::tuple<Tensor, Tensor, Tensor> voxel_mean_impl(const Tensor& pts, double voxel_size) {
  const int64_t N = pts.size(0), C = CC > 0 ? CC : pts.size(1);
  const T* p = pts.const_data_ptr<T>();
  const T vs = static_cast<T>(voxel_size);
  TORCH_CHECK_VALUE(vs > T(0), kOp, ": voxel_size ", voxel_size, " rounds to zero in ",
                    pts.scalar_type());
  // Pass 1 (parallel): the input checks and the coordinate bounds, per block, branch-free
  // (NaN and inf fail |v| <= max); a block with a bad value is rescanned for its first row.
  // Division by vs > 0 and floor are monotonic under rounding, so the cell bounds are the
  // cells of the coordinate bounds, exactly.
  const int64_t blocks = (N + kGrain - 1) / kGrain;
  std::vector<T> blo(3 * blocks), bhi(3 * blocks);
  std::vector<int64_t> bad(blocks, -1);
  at::parallel_for(0, blocks, 1, [&](int64_t b0, int64_t b1) {
    constexpr T kMax = std::numeric_limits<T>::max();
    for (int64_t blk = b0; blk < b1; ++blk) {
      T lo[3] = {kMax, kMax, kMax}, hi[3] = {-kMax, -kMax, -kMax};
      bool nonfinite = false;
      const int64_t begin = blk * kGrain, end = std::min(N, (blk + 1) * kGrain);
      for (int64_t i = begin; i < end; ++i) {
        const T* row = p + i * C;
        for (int64_t c = 0; c < C; ++c) nonfinite |= !(std::abs(row[c]) <= kMax);
        for (int a = 0; a < 3; ++a) {
          lo[a] = row[a] < lo[a] ? row[a] : lo[a];
          hi[a] = row[a] > hi[a] ? row[a] : hi[a];
        }
      }
      if (nonfinite) {
        for (int64_t i = begin; i < end && bad[blk] < 0; ++i)
          for (int64_t c = 0; c < C; ++c)
            if (!std::isfinite(p[i * C + c])) bad[blk] = i;
      }
      for (int a = 0; a < 3; ++a) {
        blo[3 * blk + a] = lo[a];
        bhi[3 * blk + a] = hi[a];
      }
    }
  });
  int64_t lo[3], hi[3];
  for (int a = 0; a < 3; ++a) {
    T cmin = blo[a], cmax = bhi[a];
    for (int64_t blk = 0; blk < blocks; ++blk) {
      TORCH_CHECK_VALUE(bad[blk] < 0, kOp, ": points has a non-finite value in row ", bad[blk]);
      cmin = std::min(cmin, blo[3 * blk + a]);
      cmax = std::max(cmax, bhi[3 * blk + a]);
    }
    TORCH_CHECK_VALUE(std::abs(cmin / vs) < static_cast<T>(kMaxCell) &&
                          std::abs(cmax / vs) < static_cast<T>(kMaxCell),
                      kOp, ": coordinates up to ", std::max(std::abs(cmin), std::abs(cmax)),
                      " are too far from the origin for voxel_size ", voxel_size,
                      " (cell index beyond 2^53)");
    lo[a] = floor_int(cmin / vs);
    hi[a] = floor_int(cmax / vs);
  }
  // word[s] = (cell rank key) << 32 | row, sorted: the points in lexicographic cell order,
  // one run of equal keys per occupied cell.
  thread_local std::vector<uint64_t> buf_a, buf_b;
  uint64_t* word = scratch(buf_a, N);
  using u128 = unsigned __int128;
  u128 range[3];
  for (int a = 0; a < 3; ++a) range[a] = static_cast<u128>(hi[a] - lo[a]) + 1;
  const u128 cells = range[0] * range[1] * range[2];  // each range < 2^55: no overflow
  if (cells <= static_cast<u128>(UINT32_MAX) + 1) {
    // A mixed-radix key of at most 32 bits keeps the lexicographic order.
    const uint64_t ry = static_cast<uint64_t>(range[1]), rz = static_cast<uint64_t>(range[2]);
    at::parallel_for(0, N, kGrain, [&](int64_t i0, int64_t i1) {
      for (int64_t i = i0; i < i1; ++i) {
        int64_t ci[3];
        cell_of(p + i * C, vs, ci);
        const uint64_t key = (static_cast<uint64_t>(ci[0] - lo[0]) * ry +
                              static_cast<uint64_t>(ci[1] - lo[1])) * rz +
                             static_cast<uint64_t>(ci[2] - lo[2]);
        word[i] = key << 32 | static_cast<uint64_t>(i);
      }
    });
    int bits = 0;
    for (uint64_t top = static_cast<uint64_t>(cells - 1); top; top >>= 1) ++bits;
    word = radix_sort_packed(word, scratch(buf_b, N), N, bits);
  } else {  // a grid too fine for a 32-bit key: comparison sort, then the rank as the key
    std::vector<int64_t> cell(3 * N);
    for (int64_t i = 0; i < N; ++i) cell_of(p + i * C, vs, &cell[3 * i]);
    std::vector<uint32_t> order(N);
    std::iota(order.begin(), order.end(), 0u);
    std::sort(order.begin(), order.end(), [&](uint32_t i, uint32_t j) {
      const int64_t *ci = &cell[3 * i], *cj = &cell[3 * j];
      return std::lexicographical_compare(ci, ci + 3, cj, cj + 3) ||
             (std::equal(ci, ci + 3, cj) && i < j);
    });
    uint64_t rank = 0;
    for (int64_t s = 0; s < N; ++s) {
      if (s > 0 && !std::equal(&cell[3 * order[s]], &cell[3 * order[s] + 3],
                               &cell[3 * order[s - 1]])) {
        ++rank;
      }
      word[s] = rank << 32 | order[s];
    }
  }
  // Pass 2: each run of equal keys is one output cell, summed in double in sorted order.
  // Parallel over fixed blocks of sorted positions: a block counts the runs that start in it,
  // an exclusive prefix sum numbers them, and each block then finishes the runs it starts
  // (reading past its end where a run does), so no list of run starts is built.
  const uint64_t* sorted = word;
  auto starts_run = [sorted](int64_t s) {
    return s == 0 || (sorted[s] >> 32) != (sorted[s - 1] >> 32);
  };
  const int64_t sblocks = (N + kGrain - 1) / kGrain;
  std::vector<int64_t> first(sblocks + 1, 0);
  at::parallel_for(0, sblocks, 1, [&](int64_t b0, int64_t b1) {
    for (int64_t blk = b0; blk < b1; ++blk) {
      int64_t n_runs = 0;
      for (int64_t s = blk * kGrain, end = std::min(N, (blk + 1) * kGrain); s < end; ++s)
        n_runs += starts_run(s);
      first[blk + 1] = n_runs;
    }
  });
  for (int64_t blk = 0; blk < sblocks; ++blk) first[blk + 1] += first[blk];
  const int64_t V = first[sblocks];
  Tensor centres = at::empty({V, C}, pts.options());
  Tensor counts = at::empty({V}, pts.options().dtype(at::kLong));
  Tensor inverse = at::empty({N}, pts.options().dtype(at::kLong));
  T* cp = centres.data_ptr<T>();
  int64_t* np = counts.data_ptr<int64_t>();
  int64_t* inv = inverse.data_ptr<int64_t>();
  at::parallel_for(0, sblocks, 1, [&](int64_t b0, int64_t b1) {
    double fixed[CC > 0 ? CC : 1];
    std::vector<double> dynamic(CC > 0 ? 0 : C);
    double* acc = CC > 0 ? fixed : dynamic.data();
    for (int64_t blk = b0; blk < b1; ++blk) {
      const int64_t end = std::min(N, (blk + 1) * kGrain);
      int64_t s = blk * kGrain, v = first[blk];
      while (s < end && !starts_run(s)) ++s;  // the tail of a run an earlier block finishes
      while (s < end) {
        const uint64_t key = sorted[s] >> 32;
        for (int64_t c = 0; c < C; ++c) acc[c] = 0.0;
        const int64_t s0 = s;
        for (; s < N && (sorted[s] >> 32) == key; ++s) {
          const int64_t row = static_cast<int64_t>(sorted[s] & 0xffffffffu);
          for (int64_t c = 0; c < C; ++c) acc[c] += static_cast<double>(p[row * C + c]);
          inv[row] = v;
        }
        const int64_t cnt = s - s0;
        for (int64_t c = 0; c < C; ++c) cp[v * C + c] = static_cast<T>(acc[c] / cnt);
        np[v] = cnt;
        ++v;
      }
    }
  });
  return {centres, counts, inverse};
}

std::tuple<Tensor, Tensor, Tensor> voxel_mean_cpu(const Tensor& points, double voxel_size) {
  check_voxel_args(points, voxel_size);
  const Tensor pts = points.contiguous();
  std::tuple<Tensor, Tensor, Tensor> out;
  AT_DISPATCH_FLOATING_TYPES(pts.scalar_type(), "voxel_mean_cpu",
                             [&] {
                               switch (pts.size(1)) {
                                 case 3: out = voxel_mean_impl<scalar_t, 3>(pts, voxel_size); break;
                                 case 4: out = voxel_mean_impl<scalar_t, 4>(pts, voxel_size); break;
                                 default: out = voxel_mean_impl<scalar_t, 0>(pts, voxel_size);
                               }
                             });
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(unpwc_svdlo, CPU, m) { m.impl("voxel_mean", &voxel_mean_cpu); }

}  // namespace unpwc_svdlo
