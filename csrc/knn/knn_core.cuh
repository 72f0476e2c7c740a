// Brute-force k nearest neighbours on CUDA without a distance matrix, shared by knn and
// estimate_normals.
//
// One thread per query keeps a sorted list of its K best (squared distance, index) pairs in
// registers (K a compile-time bucket >= k; the first k entries of the K best are the k best).
// The block streams the reference cloud through shared memory in tiles of points padded to
// four components (one 16- or 32-byte broadcast load per candidate). Candidates arrive in
// ascending index order and enter the list only when strictly closer than its last entry,
// after all equal distances, so ties go to the lower index exactly as a stable sort of all
// distances would give. Distances are ((dx*dx + dy*dy) + dz*dz), correctly rounded.
//
// The buffered scan (opt-in: the knn_cuda variant buffered, K >= 16)
// gives the same list with less work where the queries of a warp are far apart: inserting
// into a K-long register list costs about 2K instructions, and in the plain scan nearly
// every candidate pays it, because some lane of the warp is inserting at almost every step
// early on and the others wait for it. The buffered scan
// only compares each candidate with `bound`, the list's last distance as of the last merge,
// and keeps those strictly below it in a BUF-long per-thread buffer; when any lane's buffer
// is full (a warp vote) or the scan ends, every lane pushes its buffer into its list in
// arrival order. `bound` is never below the list's current last distance, so every
// candidate the plain scan would insert reaches the list, in the same order, through the
// same push: the result is the same bits (tests/test_cuda.py compares the two). Where a
// warp's queries are spatial neighbours (the network's clouds) they insert at the same steps
// and the plain scan wastes little; there the buffer's vote and merges cost more than they
// save, so it is not the default (docs/decisions.md, "knn on CUDA has four scans").
// The knn_cuda variant (variants.h) selects the scan for knn and estimate_normals.
#pragma once

#include <cstdlib>
#include <cstring>

#include "cuda_common.cuh"
#include "variants.h"

namespace unpwc_svdlo {

constexpr int kKnnThreads = 128;  // queries per block
constexpr int kKnnTile = 512;     // reference points per shared-memory tile

// A point padded to four components: one 16-byte (float) or 32-byte (double) load.
template <typename T>
struct alignas(4 * sizeof(T)) Point4 {
  T x, y, z, w;
};

template <typename T, int K>
struct TopK {
  T d[K];
  uint32_t i[K];

  __device__ __forceinline__ void init() {
#pragma unroll
    for (int j = 0; j < K; ++j) {
      d[j] = dev_inf<T>();
      i[j] = 0xffffffffu;
    }
  }

  // Inserts (dist, idx) if dist < the current K-th distance, after entries of equal distance.
  __device__ __forceinline__ void push(T dist, uint32_t idx) {
    if (!(dist < d[K - 1])) return;
    bool placed = false;
#pragma unroll
    for (int j = K - 1; j > 0; --j) {
      if (!placed) {
        if (d[j - 1] > dist) {
          d[j] = d[j - 1];
          i[j] = i[j - 1];
        } else {
          d[j] = dist;
          i[j] = idx;
          placed = true;
        }
      }
    }
    if (!placed) {
      d[0] = dist;
      i[0] = idx;
    }
  }

  // The same list for candidates arriving in any index order (the nearfirst scan): ordered
  // by (distance, index), so an equal distance goes before the entries of higher index.
  // Infinite and NaN distances never enter, as in push.
  __device__ __forceinline__ void push_any(T dist, uint32_t idx) {
    if (!(dist < d[K - 1] || (dist == d[K - 1] && idx < i[K - 1] && dist < dev_inf<T>())))
      return;
    bool placed = false;
#pragma unroll
    for (int j = K - 1; j > 0; --j) {
      if (!placed) {
        if (d[j - 1] > dist || (d[j - 1] == dist && i[j - 1] > idx)) {
          d[j] = d[j - 1];
          i[j] = i[j - 1];
        } else {
          d[j] = dist;
          i[j] = idx;
          placed = true;
        }
      }
    }
    if (!placed) {
      d[0] = dist;
      i[0] = idx;
    }
  }
};

// The scans (the knn_cuda variants): plain, pruned (the default) and buffered, all giving the
// same bits. The pruned scan is the plain one that skips a tile when the block's queries cannot
// use it: while the tile loads, the block reduces its bounding box; each live query bounds
// its distance to every point of the tile from below by its distance to the box (the same
// correctly rounded operations on per-axis gaps no larger than its offsets to any tile point,
// so the bound is never above a computed distance: rounding is monotonic), and the tile is
// skipped when no query's bound is below its list's last distance: none of its points would
// have entered any list. The network's clouds come in voxel-cell order, so a block's queries
// lie close together and most tiles are skipped; on random-order clouds nearly none is and
// the box costs a few instructions per point of the tile.
//
// The nearfirst scan (opt-in, the knn_cuda variant nearfirst; the same bits again) is the pruned
// one visiting the tiles nearest first: it starts at the tile where the block's own queries would
// sit if the reference cloud were laid out like the query cloud (the same tile when both are
// one cloud) and wraps around. Candidates then arrive out of index order, so they enter by
// (distance, index) (TopK::push_any), which gives the list the ascending scan builds, and a
// tile is skipped only when every bound is above the list's last distance (an equal distance
// of lower index may still enter). On clouds in cell or scan order the lists get short in the
// first tile instead of shrinking through every ever-closer point.
constexpr int kScanPlain = 0, kScanPruned = 1, kScanBuffered = 2, kScanNearFirst = 3;

// The buffered scan's buffer for a K-long list (0: the plain scan). Small lists are cheap
// to insert into, so they always take the plain scan.
template <int K>
constexpr int kKnnBuffer = K >= 64 ? 4 : (K >= 16 ? 8 : 0);

// The scan the knn_cuda variant names (variants.h): "pruned" (the default, also for "auto"),
// "plain", "buffered" or "nearfirst".
inline int knn_scan_mode() {
  const char* name = variant(VariantOp::kKnnCuda);
  if (std::strcmp(name, "plain") == 0) return kScanPlain;
  if (std::strcmp(name, "buffered") == 0) return kScanBuffered;
  if (std::strcmp(name, "nearfirst") == 0) return kScanNearFirst;
  return kScanPruned;
}

// The kernel instance of the selected scan, given the four (buffered: pass the plain one
// where K is below the buffered scan's 16); the variant is read once a call.
template <typename Kernel>
Kernel knn_scan_kernel(Kernel plain, Kernel pruned, Kernel buffered, Kernel nearfirst) {
  switch (knn_scan_mode()) {
    case kScanPlain:
      return plain;
    case kScanBuffered:
      return buffered;
    case kScanNearFirst:
      return nearfirst;
    default:
      return pruned;
  }
}

// Per-axis gap from q to [lo, hi] (0 inside), with the sign of q - r for the box's points r.
template <typename T>
__device__ __forceinline__ T box_gap(T q, T lo, T hi) {
  return q < lo ? sub_rn(q, lo) : (q > hi ? sub_rn(q, hi) : T(0));
}

// Streams the n reference points `ref` through shared memory `tile` (kKnnTile entries) and
// pushes every one into `top` for a live query (qx, qy, qz): directly (plain), skipping the
// tiles no query of the block can use (pruned), or through the buffer described at the top
// of this file (buffered). Every thread of the block must call it (it synchronises the
// block; the buffered scan also votes across each full warp and the pruned one reduces
// across the block, so the block must be whole warps, as kKnnThreads is).
// `start`: the nearfirst scan's first tile (any value; taken modulo the tile count).
template <typename T, int K, int MODE = kScanPlain>
__device__ __forceinline__ void knn_scan(const T* __restrict__ ref, int64_t n, bool live, T qx,
                                         T qy, T qz, Point4<T>* tile,
                                         TopK<T, K>& top, int64_t start = 0) {
  constexpr bool kPrune = MODE == kScanPruned || MODE == kScanNearFirst;
  constexpr int BUF = MODE == kScanBuffered ? kKnnBuffer<K> : 0;
  constexpr int kSlots = BUF > 0 ? BUF : 1;
  constexpr int kWarps = kKnnThreads / 32;
  __shared__ T part[kWarps][6];   // the pruned scan's per-warp box (lo xyz, hi xyz)
  T bd[kSlots];
  uint32_t bi[kSlots];
  int nb = 0;
  T bound = top.d[K - 1];
  const int64_t tiles = (n + kKnnTile - 1) / kKnnTile;
  const int64_t first = MODE == kScanNearFirst && tiles > 0 ? start % tiles : 0;
  for (int64_t t = 0; t < tiles; ++t) {
    const int64_t base = (first + t < tiles ? first + t : first + t - tiles) * kKnnTile;
    const int count = static_cast<int>(n - base < kKnnTile ? n - base : kKnnTile);
    __syncthreads();
    if constexpr (kPrune) {
      T lo[3] = {dev_inf<T>(), dev_inf<T>(), dev_inf<T>()};
      T hi[3] = {-dev_inf<T>(), -dev_inf<T>(), -dev_inf<T>()};
      for (int j = threadIdx.x; j < count; j += blockDim.x) {
        const T* p = ref + 3 * (base + j);
        tile[j] = {p[0], p[1], p[2], T(0)};
#pragma unroll
        for (int a = 0; a < 3; ++a) {
          lo[a] = p[a] < lo[a] ? p[a] : lo[a];
          hi[a] = p[a] > hi[a] ? p[a] : hi[a];
        }
      }
#pragma unroll
      for (int off = 16; off > 0; off >>= 1) {
#pragma unroll
        for (int a = 0; a < 3; ++a) {
          const T l = __shfl_xor_sync(0xffffffffu, lo[a], off);
          const T h = __shfl_xor_sync(0xffffffffu, hi[a], off);
          lo[a] = l < lo[a] ? l : lo[a];
          hi[a] = h > hi[a] ? h : hi[a];
        }
      }
      if (threadIdx.x % 32 == 0) {
#pragma unroll
        for (int a = 0; a < 3; ++a) {
          part[threadIdx.x / 32][a] = lo[a];
          part[threadIdx.x / 32][3 + a] = hi[a];
        }
      }
      __syncthreads();
#pragma unroll
      for (int w = 0; w < kWarps; ++w) {
#pragma unroll
        for (int a = 0; a < 3; ++a) {
          lo[a] = part[w][a] < lo[a] ? part[w][a] : lo[a];
          hi[a] = part[w][3 + a] > hi[a] ? part[w][3 + a] : hi[a];
        }
      }
      const T gx = box_gap(qx, lo[0], hi[0]), gy = box_gap(qy, lo[1], hi[1]),
              gz = box_gap(qz, lo[2], hi[2]);
      const T lb = add_rn(add_rn(mul_rn(gx, gx), mul_rn(gy, gy)), mul_rn(gz, gz));
      // (nearfirst: <=, an equal distance of lower index may still enter through push_any)
      const bool useful = MODE == kScanNearFirst ? lb <= top.d[K - 1] : lb < top.d[K - 1];
      if (!__syncthreads_or(live && useful)) continue;   // block-uniform
    } else {
      for (int j = threadIdx.x; j < count; j += blockDim.x) {
        const T* p = ref + 3 * (base + j);
        tile[j] = {p[0], p[1], p[2], T(0)};
      }
      __syncthreads();
    }
    if constexpr (MODE == kScanNearFirst) {
      if (live) {
#pragma unroll 4
        for (int j = 0; j < count; ++j) {
          const Point4<T> r = tile[j];
          top.push_any(sqdist3_dev(qx, qy, qz, r.x, r.y, r.z), static_cast<uint32_t>(base + j));
        }
      }
    } else if constexpr (BUF == 0) {
      if (live) {
#pragma unroll 4
        for (int j = 0; j < count; ++j) {
          const Point4<T> r = tile[j];
          top.push(sqdist3_dev(qx, qy, qz, r.x, r.y, r.z), static_cast<uint32_t>(base + j));
        }
      }
    } else {
      // Every lane runs the loop (count is the same for the whole block) for the vote.
#pragma unroll 4
      for (int j = 0; j < count; ++j) {
        const Point4<T> r = tile[j];
        const T v = sqdist3_dev(qx, qy, qz, r.x, r.y, r.z);
        if (live && v < bound) {
#pragma unroll
          for (int s = 0; s < BUF; ++s) {
            if (s == nb) {
              bd[s] = v;
              bi[s] = static_cast<uint32_t>(base + j);
            }
          }
          ++nb;
        }
        if (__any_sync(0xffffffffu, nb == BUF)) {
#pragma unroll
          for (int s = 0; s < BUF; ++s) {
            if (s < nb) top.push(bd[s], bi[s]);
          }
          nb = 0;
          bound = top.d[K - 1];
        }
      }
    }
  }
  if constexpr (BUF > 0) {
#pragma unroll
    for (int s = 0; s < BUF; ++s) {
      if (s < nb) top.push(bd[s], bi[s]);
    }
  }
}

}  // namespace unpwc_svdlo
