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
// The scan skips a tile when the block's queries cannot use it: while the tile loads, the
// block reduces its bounding box; each live query bounds its distance to every point of the
// tile from below by its distance to the box (the same correctly rounded operations on
// per-axis gaps no larger than its offsets to any tile point, so the bound is never above a
// computed distance: rounding is monotonic), and the tile is skipped when no query's bound
// is below its list's last distance: none of its points would have entered any list. The
// network's clouds come in voxel-cell order, so a block's queries lie close together and
// most tiles are skipped; on random-order clouds nearly none is and the box costs a few
// instructions per point of the tile.
#pragma once

#include "cuda_common.cuh"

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
};

// Per-axis gap from q to [lo, hi] (0 inside), with the sign of q - r for the box's points r.
template <typename T>
__device__ __forceinline__ T box_gap(T q, T lo, T hi) {
  return q < lo ? sub_rn(q, lo) : (q > hi ? sub_rn(q, hi) : T(0));
}

// Streams the n reference points `ref` through shared memory `tile` (kKnnTile entries) and
// pushes every one into `top` for a live query (qx, qy, qz), skipping the tiles no query of
// the block can use. Every thread of the block must call it (it synchronises and reduces
// across the block, so the block must be whole warps, as kKnnThreads is).
template <typename T, int K>
__device__ __forceinline__ void knn_scan(const T* __restrict__ ref, int64_t n, bool live, T qx,
                                         T qy, T qz, Point4<T>* tile, TopK<T, K>& top) {
  constexpr int kWarps = kKnnThreads / 32;
  __shared__ T part[kWarps][6];   // the tile's box per warp (lo xyz, hi xyz)
  for (int64_t base = 0; base < n; base += kKnnTile) {
    const int count = static_cast<int>(n - base < kKnnTile ? n - base : kKnnTile);
    __syncthreads();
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
    if (!__syncthreads_or(live && lb < top.d[K - 1])) continue;   // block-uniform
    if (live) {
#pragma unroll 4
      for (int j = 0; j < count; ++j) {
        const Point4<T> r = tile[j];
        top.push(sqdist3_dev(qx, qy, qz, r.x, r.y, r.z), static_cast<uint32_t>(base + j));
      }
    }
  }
}

}  // namespace unpwc_svdlo
