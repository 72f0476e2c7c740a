// Farthest point sampling on CUDA: one block per cloud, the cloud kept in registers.
//
// Each of up to 1024 threads holds P <= 8 points (coordinates and running minimum squared
// distance) in registers, so a cloud of up to 8192 points never leaves the chip. One
// iteration: every thread updates its P distances to the newest sample, takes its local
// farthest (lowest index on ties), each warp reduces (key, index) with two redux
// instructions and its winning lane publishes key, index and coordinates to shared memory;
// after the iteration's only __syncthreads every warp redundantly reduces the 32 warp
// winners, so the next sample is known everywhere without a second barrier (the warp slots
// are double-buffered). Distances are ((dx*dx + dy*dy) + dz*dz) with explicit round-to-
// nearest operations, so the indices equal the CPU twin's and the naive loop's exactly.
// float32 clouds of 1025..8192 points take pruned kernels (Morton-sorted buckets whose box
// test skips, exactly, the points a sample cannot reach): pruned2 (8 warps) where the device
// has its shared memory, else pruned (32 warps). Larger clouds take a kernel that keeps the
// distances in global memory.
#include <ATen/Dispatch.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <cub/block/block_radix_sort.cuh>

#include <atomic>
#include <cstring>
#include <type_traits>

#include "cuda_common.cuh"
#include "op_args.h"
#include "warp_argmax.cuh"
#include "variants.h"

namespace unpwc_svdlo {
namespace {

constexpr const char* kOp = "farthest_point_sample";
constexpr int kMaxThreads = 1024;
constexpr int kMaxWarps = kMaxThreads / 32;
constexpr int kMaxPerThread = 8;

// The block's bounding box, in two halves around the caller's __syncthreads(): each warp
// reduces its threads' lo/hi and lane 0 publishes them; after the barrier every thread folds
// the warps' boxes.
template <int W>
__device__ __forceinline__ void publish_warp_box(float (&lo)[3], float (&hi)[3],
                                                 float (&box)[2][3][W], int lane, int warp) {
  for (int a = 0; a < 3; ++a) {
    for (int off = 16; off > 0; off >>= 1) {
      lo[a] = fminf(lo[a], __shfl_xor_sync(kFullMask, lo[a], off));
      hi[a] = fmaxf(hi[a], __shfl_xor_sync(kFullMask, hi[a], off));
    }
    if (lane == 0) {
      box[0][a][warp] = lo[a];
      box[1][a][warp] = hi[a];
    }
  }
}

template <int W>
__device__ __forceinline__ void fold_block_box(float (&lo)[3], float (&hi)[3],
                                               const float (&box)[2][3][W]) {
  for (int a = 0; a < 3; ++a)
    for (int w = 0; w < W; ++w) {
      lo[a] = fminf(lo[a], box[0][a][w]);
      hi[a] = fmaxf(hi[a], box[1][a][w]);
    }
}

template <typename T>
struct WarpSlots {
  typename KeyOf<T>::type key[2][kMaxWarps];
  uint32_t idx[2][kMaxWarps];
  T xyz[2][kMaxWarps][3];
};

// Publishes the warp's winner, synchronises the block, and returns the block's winner (its
// index and coordinates) in every thread.
template <typename T>
__device__ __forceinline__ uint32_t block_argmax(WarpSlots<T>& slots, int buf,
                                                 typename KeyOf<T>::type key, uint32_t idx,
                                                 const T* xyz, T* q) {
  using K = typename KeyOf<T>::type;
  const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5;
  const int warps = blockDim.x >> 5;
  K wk;
  uint32_t wi;
  warp_argmax(key, idx, wk, wi);
  const unsigned owner = __ballot_sync(kFullMask, idx == wi && wi != kNoIndex);
  if (owner == 0u ? lane == 0 : lane == __ffs(owner) - 1) {
    slots.key[buf][warp] = wk;
    slots.idx[buf][warp] = wi;
    for (int a = 0; a < 3; ++a) slots.xyz[buf][warp][a] = owner == 0u ? T(0) : xyz[a];
  }
  __syncthreads();
  const K ck = lane < warps ? slots.key[buf][lane] : K::zero();
  const uint32_t ci = lane < warps ? slots.idx[buf][lane] : kNoIndex;
  K bk;
  uint32_t bi;
  warp_argmax(ck, ci, bk, bi);
  const int src = __ffs(__ballot_sync(kFullMask, ci == bi && bi != kNoIndex)) - 1;
  for (int a = 0; a < 3; ++a) q[a] = slots.xyz[buf][src < 0 ? 0 : src][a];
  return bi;
}

template <typename T, int P>
__global__ void __launch_bounds__(kMaxThreads)
    fps_reg_kernel(const T* __restrict__ points, int64_t n, int64_t m, int64_t* __restrict__ out) {
  using K = typename KeyOf<T>::type;
  __shared__ WarpSlots<T> slots;
  const T* pts = points + 3 * n * blockIdx.x;
  int64_t* o = out + m * blockIdx.x;
  const int nt = blockDim.x;
  T x[P], y[P], z[P], md[P];
#pragma unroll
  for (int j = 0; j < P; ++j) {
    const int64_t i = threadIdx.x + int64_t(j) * nt;
    const bool live = i < n;
    x[j] = live ? pts[3 * i] : T(0);
    y[j] = live ? pts[3 * i + 1] : T(0);
    z[j] = live ? pts[3 * i + 2] : T(0);
    md[j] = dev_inf<T>();
  }
  T q[3] = {pts[0], pts[1], pts[2]};
  if (threadIdx.x == 0) o[0] = 0;
  for (int64_t s = 1; s < m; ++s) {
    K best = K::zero();
    uint32_t bi = kNoIndex;
    T bxyz[3] = {T(0), T(0), T(0)};
#pragma unroll
    for (int j = 0; j < P; ++j) {
      const uint32_t i = threadIdx.x + uint32_t(j) * nt;
      if (i < n) {
        const T d = sqdist3_dev(x[j], y[j], z[j], q[0], q[1], q[2]);
        md[j] = d < md[j] ? d : md[j];
        const K kj = K::of(md[j]);
        if (bi == kNoIndex || kj > best) {  // indices ascend with j: ties keep the lowest
          best = kj;
          bi = i;
          bxyz[0] = x[j];
          bxyz[1] = y[j];
          bxyz[2] = z[j];
        }
      }
    }
    const uint32_t win = block_argmax(slots, static_cast<int>(s & 1), best, bi, bxyz, q);
    if (threadIdx.x == 0) o[s] = win;
  }
}

// float32, up to 8192 points: exact pruning as the CPU twin does. The block first sorts its
// cloud by a 30-bit Morton code (cub::BlockRadixSort), so each thread owns a spatially compact
// bucket of 8 points (kept in ascending index order, for the tie rule) and each warp a compact
// region. A thread whose bucket's box lies at least its largest running distance away from
// the new sample skips the bucket: no distance in it can shrink, so its farthest point stays
// its candidate. The box bound uses the same rounded operations as the point distances, and
// rounding is monotonic, so the skip is exact. Later samples touch few warps.
constexpr int kPrunedPts = 8;

__device__ __forceinline__ uint32_t spread10(uint32_t v) {  // 10 bits -> every third bit
  v &= 0x3ffu;
  v = (v | (v << 16)) & 0x030000ffu;
  v = (v | (v << 8)) & 0x0300f00fu;
  v = (v | (v << 4)) & 0x030c30c3u;
  v = (v | (v << 2)) & 0x09249249u;
  return v;
}

__global__ void __launch_bounds__(kMaxThreads)
    fps_pruned_kernel(const float* __restrict__ points, int64_t n, int64_t m,
                      int64_t* __restrict__ out) {
  using Sort = cub::BlockRadixSort<uint32_t, kMaxThreads, kPrunedPts, uint32_t>;
  __shared__ typename Sort::TempStorage sort_tmp;
  __shared__ WarpSlots<float> slots;
  __shared__ float box[2][3][kMaxWarps];
  const float* pts = points + 3 * n * blockIdx.x;
  int64_t* o = out + m * blockIdx.x;
  const int tid = threadIdx.x, lane = tid & 31, warp = tid >> 5;
  // Cloud bounds for the Morton quantisation.
  float lo[3] = {dev_inf<float>(), dev_inf<float>(), dev_inf<float>()};
  float hi[3] = {-dev_inf<float>(), -dev_inf<float>(), -dev_inf<float>()};
  for (int64_t i = tid; i < n; i += kMaxThreads)
    for (int a = 0; a < 3; ++a) {
      lo[a] = fminf(lo[a], pts[3 * i + a]);
      hi[a] = fmaxf(hi[a], pts[3 * i + a]);
    }
  publish_warp_box(lo, hi, box, lane, warp);
  __syncthreads();
  fold_block_box(lo, hi, box);
  uint32_t key[kPrunedPts], id[kPrunedPts];
#pragma unroll
  for (int j = 0; j < kPrunedPts; ++j) {
    const int64_t i = int64_t(tid) * kPrunedPts + j;
    if (i < n) {
      uint32_t c[3];
      for (int a = 0; a < 3; ++a) {
        const float ext = hi[a] - lo[a];
        const float u = ext > 0.0f ? (pts[3 * i + a] - lo[a]) / ext * 1023.0f : 0.0f;
        c[a] = static_cast<uint32_t>(fminf(fmaxf(u, 0.0f), 1023.0f));
      }
      key[j] = (spread10(c[0]) << 2) | (spread10(c[1]) << 1) | spread10(c[2]);
      id[j] = static_cast<uint32_t>(i);
    } else {
      key[j] = 0xffffffffu;  // padding sorts last
      id[j] = kNoIndex;
    }
  }
  Sort(sort_tmp).Sort(key, id);
  // This thread's bucket in ascending index order (padding, kNoIndex, last).
#pragma unroll
  for (int r = 0; r < kPrunedPts - 1; ++r)
#pragma unroll
    for (int j = 0; j < kPrunedPts - 1 - r; ++j) {
      const uint32_t a = id[j], b = id[j + 1];
      id[j] = a < b ? a : b;
      id[j + 1] = a < b ? b : a;
    }
  float x[kPrunedPts], y[kPrunedPts], z[kPrunedPts], md[kPrunedPts];
  float blo[3] = {dev_inf<float>(), dev_inf<float>(), dev_inf<float>()};
  float bhi[3] = {-dev_inf<float>(), -dev_inf<float>(), -dev_inf<float>()};
#pragma unroll
  for (int j = 0; j < kPrunedPts; ++j) {
    const bool live = id[j] != kNoIndex;
    x[j] = live ? pts[3 * int64_t(id[j])] : 0.0f;
    y[j] = live ? pts[3 * int64_t(id[j]) + 1] : 0.0f;
    z[j] = live ? pts[3 * int64_t(id[j]) + 2] : 0.0f;
    md[j] = live ? dev_inf<float>() : 0.0f;  // padding stays at 0 and comes last
    if (live) {
      blo[0] = fminf(blo[0], x[j]);
      blo[1] = fminf(blo[1], y[j]);
      blo[2] = fminf(blo[2], z[j]);
      bhi[0] = fmaxf(bhi[0], x[j]);
      bhi[1] = fmaxf(bhi[1], y[j]);
      bhi[2] = fmaxf(bhi[2], z[j]);
    }
  }
  // Candidate of this bucket: its largest running distance, lowest index attaining it.
  float best = id[0] != kNoIndex ? dev_inf<float>() : 0.0f;
  uint32_t bi = id[0];
  float bxyz[3] = {x[0], y[0], z[0]};
  float q[3] = {pts[0], pts[1], pts[2]};
  if (tid == 0) o[0] = 0;
  for (int64_t s = 1; s < m; ++s) {
    float g[3];
    for (int a = 0; a < 3; ++a) {
      g[a] = q[a] < blo[a] ? sub_rn(blo[a], q[a]) : (q[a] > bhi[a] ? sub_rn(q[a], bhi[a]) : 0.0f);
    }
    const float gap = add_rn(add_rn(mul_rn(g[0], g[0]), mul_rn(g[1], g[1])), mul_rn(g[2], g[2]));
    if (gap < best) {
      best = -1.0f;
#pragma unroll
      for (int j = 0; j < kPrunedPts; ++j) {
        const float d = sqdist3_dev(x[j], y[j], z[j], q[0], q[1], q[2]);
        md[j] = d < md[j] ? d : md[j];
        if (md[j] > best) {  // ascending index with j: ties keep the lowest
          best = md[j];
          bi = id[j];
          bxyz[0] = x[j];
          bxyz[1] = y[j];
          bxyz[2] = z[j];
        }
      }
    }
    const Key32 k = bi == kNoIndex ? Key32::zero() : Key32::of(best);
    const uint32_t win = block_argmax(slots, static_cast<int>(s & 1), k, bi, bxyz, q);
    if (tid == 0) o[s] = win;
  }
}

// float32, up to 8192 points, with 8 warps instead of 32 ("pruned2"). An iteration of the
// pruned kernel is bound by the fixed cost every one of its 32 warps pays (box test, warp
// reduction, the redundant block reduction after the barrier) and by the latency chain of
// the warp that updates. Here 256 threads (2 warps per scheduler) each own 4 buckets of 8
// points in registers (coordinates, running distance, index), the 4 bucket boxes and
// candidates; every lane also holds its warp's box and largest running distance.
//  * Layout: the block sorts its cloud by a Morton code on one common scale for the three
//    axes (cells are cubes in metres: the buckets of a flat lidar cloud are compact, not
//    slabs), bucket k is Morton ranks 8k..8k+7 in ascending index order, warp w owns buckets
//    128w..128w+127 (a compact region of 1024 points) and lane l of it the buckets
//    128w + 32b + l, b = 0..3. Bucket-major: the buckets one sample touches are neighbours
//    in Morton order, so they tend to share b and a warp runs few of its 4 update bodies.
//  * Warp test: if the warp's box is at least its largest running distance away from the
//    new sample, no distance of the warp can shrink and its candidate stands. The box, the
//    distance and the sample are bit-identical in every lane, so the branch is warp-uniform.
//  * Else each lane tests its 4 bucket boxes and updates the buckets that fail: distances,
//    then an argmax tree over the 8 ascending indices (the right half wins only when strictly
//    larger: ties to the lower index). If any bucket of the warp changed, each lane combines
//    its 4 candidates (largest distance, then lowest index) and one redux gives the warp's
//    largest distance.
//  * The lanes holding that distance store it in the warp's key slot and atomicMin
//    (stamp | index) into its index slot: a native 32-bit shared atomic resolves ties to the
//    lowest index without a second redux. The index is kept as its byte offset in the cloud
//    copy (16 * index, 17 bits: one AND after the reduction gives the address); the stamp,
//    8191 - s in the bits above, makes iteration s's entries smaller than those left from
//    iteration s - 2, so the slots need no reset.
//  * One __syncthreads; every thread reduces the 8 slots itself (largest key, then lowest
//    index) and reads the winner's coordinates from a copy of the cloud in shared memory.
//    Slots are double-buffered by iteration parity: written in iteration s, read after
//    barrier s, written again in iteration s + 2, after barrier s + 1, which every reader has
//    passed.
// The skips use the pruned kernel's argument (box bounds with the same rounded operations,
// rounding is monotonic): the indices are the naive loop's exactly.
constexpr int kP2Threads = 256;
constexpr int kP2Warps = kP2Threads / 32;
constexpr int kP2Buckets = 4;                  // per thread
constexpr int kP2Pts = 8;                      // per bucket
constexpr int kP2Items = kP2Buckets * kP2Pts;  // per thread
constexpr int kP2Cap = kP2Threads * kP2Items;  // 8192 points
constexpr int kP2OffBits = 17;  // index slot: 16 * index (a float4 offset) in the low bits
constexpr uint32_t kP2OffMask = static_cast<uint32_t>(kP2Cap - 1) << 4;
static_assert(kP2Cap == kMaxPerThread * kMaxThreads, "pruned2 serves the pruned kernel's clouds");
static_assert((kP2Cap & (kP2Cap - 1)) == 0 && 16 * kP2Cap == (1 << kP2OffBits) &&
                  uint64_t(kP2Cap) << kP2OffBits <= (uint64_t(1) << 32),
              "offsets fill the low field exactly, stamps below kP2Cap fit above it");
static_assert(kP2Warps == 8, "the slot reduction below reads 8 warps' slots");

using P2Sort = cub::BlockRadixSort<uint32_t, kP2Threads, kP2Items, uint32_t>;
// Dynamic shared memory, used in turn by the sort's scratch, the sorted indices, and the cloud
// as float4 (the winner's coordinates in one 16-byte load).
constexpr size_t kP2Smem = sizeof(P2Sort::TempStorage) > kP2Cap * sizeof(float4)
                               ? sizeof(P2Sort::TempStorage)
                               : kP2Cap * sizeof(float4);

// Squared distance from (qx, qy, qz) to the box [lo, hi] with sqdist3_dev's rounded
// operations. Per axis max(lo - q, q - hi, 0): at most one difference is positive, and for any
// p in the box |p - q| rounds to at least it, so the bound never exceeds p's distance. An empty
// box (lo = +inf, hi = -inf) is infinitely far.
__device__ __forceinline__ float p2_box_gap(const float (&lo)[3], const float (&hi)[3], float qx,
                                            float qy, float qz) {
  const float gx = fmaxf(fmaxf(sub_rn(lo[0], qx), sub_rn(qx, hi[0])), 0.0f);
  const float gy = fmaxf(fmaxf(sub_rn(lo[1], qy), sub_rn(qy, hi[1])), 0.0f);
  const float gz = fmaxf(fmaxf(sub_rn(lo[2], qz), sub_rn(qz, hi[2])), 0.0f);
  return add_rn(add_rn(mul_rn(gx, gx), mul_rn(gy, gy)), mul_rn(gz, gz));
}

// A thread's candidate from its buckets': the largest running distance (as key bits), the
// lowest index attaining it (kNoIndex for a thread of padding only).
__device__ __forceinline__ void p2_combine(const float (&best)[kP2Buckets],
                                           const uint32_t (&bid)[kP2Buckets], uint32_t& key,
                                           uint32_t& idx) {
  const float k = fmaxf(fmaxf(best[0], best[1]), fmaxf(best[2], best[3]));
  uint32_t i = kNoIndex;
#pragma unroll
  for (int b = 0; b < kP2Buckets; ++b) i = min(i, best[b] == k ? bid[b] : kNoIndex);
  key = __float_as_uint(k);
  idx = i;
}

__global__ void __launch_bounds__(kP2Threads, 1)
    fps_pruned2_kernel(const float* __restrict__ points, int64_t n64, int64_t m64,
                       int64_t* __restrict__ out) {
  extern __shared__ __align__(16) unsigned char p2_smem[];
  __shared__ float cbox[2][3][kP2Warps];
  __shared__ __align__(16) uint32_t skey[2][kP2Warps];  // warp's largest running distance
  __shared__ __align__(16) uint32_t senc[2][kP2Warps];  // (stamp | lowest index) attaining it
  const int n = static_cast<int>(n64), m = static_cast<int>(m64);
  const float* pts = points + 3 * n64 * blockIdx.x;
  int64_t* o = out + m64 * blockIdx.x;
  const int tid = threadIdx.x, lane = tid & 31, warp = tid >> 5;

  // Cloud bounds, for the Morton quantisation.
  float lo[3] = {dev_inf<float>(), dev_inf<float>(), dev_inf<float>()};
  float hi[3] = {-dev_inf<float>(), -dev_inf<float>(), -dev_inf<float>()};
#pragma unroll
  for (int k = 0; k < kP2Items; ++k) {  // unrolled: the loads are in flight together
    const int i = k * kP2Threads + tid;
    if (i < n)
      for (int a = 0; a < 3; ++a) {
        lo[a] = fminf(lo[a], pts[3 * i + a]);
        hi[a] = fmaxf(hi[a], pts[3 * i + a]);
      }
  }
  publish_warp_box(lo, hi, cbox, lane, warp);
  if (tid < kP2Warps * 2) {  // a warp of padding never writes its slots: key 0, no index
    (&skey[0][0])[tid] = 0u;
    (&senc[0][0])[tid] = 0xffffffffu;
  }
  __syncthreads();
  fold_block_box(lo, hi, cbox);
  const float ext = fmaxf(fmaxf(hi[0] - lo[0], hi[1] - lo[1]), hi[2] - lo[2]);

  // Morton keys (one scale for all axes), read striped (coalesced), sorted with the indices.
  uint32_t key[kP2Items], val[kP2Items];
#pragma unroll
  for (int k = 0; k < kP2Items; ++k) {
    const int i = k * kP2Threads + tid;
    if (i < n) {
      uint32_t c[3];
      for (int a = 0; a < 3; ++a) {
        const float u = ext > 0.0f ? (pts[3 * i + a] - lo[a]) / ext * 1023.0f : 0.0f;
        c[a] = static_cast<uint32_t>(fminf(fmaxf(u, 0.0f), 1023.0f));
      }
      key[k] = (spread10(c[0]) << 2) | (spread10(c[1]) << 1) | spread10(c[2]);
      val[k] = static_cast<uint32_t>(i);
    } else {
      key[k] = 0xffffffffu;  // padding sorts after every 30-bit code
      val[k] = kNoIndex;
    }
  }
  P2Sort(*reinterpret_cast<P2Sort::TempStorage*>(p2_smem)).SortBlockedToStriped(key, val);
  __syncthreads();  // the sort's scratch becomes the table of sorted indices
  uint32_t* sid = reinterpret_cast<uint32_t*>(p2_smem);
#pragma unroll
  for (int k = 0; k < kP2Items; ++k) sid[k * kP2Threads + tid] = val[k];  // striped: rank
  __syncthreads();
  uint32_t id[kP2Buckets][kP2Pts];
#pragma unroll
  for (int b = 0; b < kP2Buckets; ++b) {
    const uint4* src =
        reinterpret_cast<const uint4*>(sid + ((warp * kP2Buckets + b) * 32 + lane) * kP2Pts);
    const uint4 u0 = src[0], u1 = src[1];
    id[b][0] = u0.x, id[b][1] = u0.y, id[b][2] = u0.z, id[b][3] = u0.w;
    id[b][4] = u1.x, id[b][5] = u1.y, id[b][6] = u1.z, id[b][7] = u1.w;
  }
  __syncthreads();  // the table becomes the cloud copy
  float4* spts = reinterpret_cast<float4*>(p2_smem);
#pragma unroll
  for (int k = 0; k < kP2Items; ++k) {
    const int i = k * kP2Threads + tid;
    if (i < n) spts[i] = make_float4(pts[3 * i], pts[3 * i + 1], pts[3 * i + 2], 0.0f);
  }
  // Each bucket in ascending index order (padding, kNoIndex, last), for the tie rule.
#pragma unroll
  for (int b = 0; b < kP2Buckets; ++b)
#pragma unroll
    for (int r = 0; r < kP2Pts - 1; ++r)
#pragma unroll
      for (int j = 0; j < kP2Pts - 1 - r; ++j) {
        const uint32_t u = id[b][j], v = id[b][j + 1];
        id[b][j] = min(u, v);
        id[b][j + 1] = max(u, v);
      }
  __syncthreads();
  float x[kP2Buckets][kP2Pts], y[kP2Buckets][kP2Pts], z[kP2Buckets][kP2Pts];
  float md[kP2Buckets][kP2Pts];
  float blo[kP2Buckets][3], bhi[kP2Buckets][3], best[kP2Buckets];
  uint32_t bid[kP2Buckets];
#pragma unroll
  for (int b = 0; b < kP2Buckets; ++b) {
    for (int a = 0; a < 3; ++a) {
      blo[b][a] = dev_inf<float>();
      bhi[b][a] = -dev_inf<float>();
    }
#pragma unroll
    for (int j = 0; j < kP2Pts; ++j) {
      const bool live = id[b][j] != kNoIndex;
      float4 p = make_float4(0.0f, 0.0f, 0.0f, 0.0f);
      if (live) p = spts[id[b][j]];
      x[b][j] = p.x;
      y[b][j] = p.y;
      z[b][j] = p.z;
      md[b][j] = live ? dev_inf<float>() : 0.0f;  // padding stays at 0 and comes last
      if (live) {
        blo[b][0] = fminf(blo[b][0], p.x);
        blo[b][1] = fminf(blo[b][1], p.y);
        blo[b][2] = fminf(blo[b][2], p.z);
        bhi[b][0] = fmaxf(bhi[b][0], p.x);
        bhi[b][1] = fmaxf(bhi[b][1], p.y);
        bhi[b][2] = fmaxf(bhi[b][2], p.z);
      }
    }
    // Candidate of the bucket: its largest running distance, lowest index attaining it.
    best[b] = id[b][0] != kNoIndex ? dev_inf<float>() : 0.0f;
    bid[b] = id[b][0];
  }
  // The warp's box, made bit-identical in every lane (lane 0's), so the warp test is uniform.
  float wlo[3], whi[3];
#pragma unroll
  for (int a = 0; a < 3; ++a) {
    wlo[a] = fminf(fminf(blo[0][a], blo[1][a]), fminf(blo[2][a], blo[3][a]));
    whi[a] = fmaxf(fmaxf(bhi[0][a], bhi[1][a]), fmaxf(bhi[2][a], bhi[3][a]));
    for (int off = 16; off > 0; off >>= 1) {
      wlo[a] = fminf(wlo[a], __shfl_xor_sync(kFullMask, wlo[a], off));
      whi[a] = fmaxf(whi[a], __shfl_xor_sync(kFullMask, whi[a], off));
    }
    wlo[a] = __shfl_sync(kFullMask, wlo[a], 0);
    whi[a] = __shfl_sync(kFullMask, whi[a], 0);
  }
  uint32_t tkey, tidx;  // this thread's candidate
  p2_combine(best, bid, tkey, tidx);
  uint32_t wkey = warp_max_u32(tkey);  // the warp's largest running distance
  float qx = spts[0].x, qy = spts[0].y, qz = spts[0].z;
  if (tid == 0) o[0] = 0;
  for (int s = 1; s < m; ++s) {
    const int buf = s & 1;
    if (p2_box_gap(wlo, whi, qx, qy, qz) < __uint_as_float(wkey)) {  // warp-uniform
      bool changed = false;
#pragma unroll
      for (int b = 0; b < kP2Buckets; ++b) {
        if (p2_box_gap(blo[b], bhi[b], qx, qy, qz) < best[b]) {
          changed = true;
          float v[kP2Pts];
          uint32_t iv[kP2Pts];
#pragma unroll
          for (int j = 0; j < kP2Pts; ++j) {
            md[b][j] = fminf(md[b][j], sqdist3_dev(x[b][j], y[b][j], z[b][j], qx, qy, qz));
            v[j] = md[b][j];
            iv[j] = id[b][j];
          }
          // Argmax tree; indices ascend with j, so the right half wins only when larger.
#pragma unroll
          for (int w = 1; w < kP2Pts; w *= 2)
#pragma unroll
            for (int j = 0; j < kP2Pts; j += 2 * w) {
              const bool right = v[j + w] > v[j];
              v[j] = right ? v[j + w] : v[j];
              iv[j] = right ? iv[j + w] : iv[j];
            }
          best[b] = v[0];
          bid[b] = iv[0];
        }
      }
      if (__any_sync(kFullMask, changed)) {
        p2_combine(best, bid, tkey, tidx);
        wkey = warp_max_u32(tkey);
      }
    }
    if (tkey == wkey && tidx != kNoIndex) {  // tidx < n: its offset fits the field
      skey[buf][warp] = wkey;
      atomicMin(&senc[buf][warp],
                (static_cast<uint32_t>(kP2Cap - 1 - s) << kP2OffBits) | (tidx << 4));
    }
    __syncthreads();
    // The block's winner: largest key over the 8 warps, then the lowest index among them.
    const uint4 ka = *reinterpret_cast<const uint4*>(&skey[buf][0]);
    const uint4 kb = *reinterpret_cast<const uint4*>(&skey[buf][4]);
    const uint4 ea = *reinterpret_cast<const uint4*>(&senc[buf][0]);
    const uint4 eb = *reinterpret_cast<const uint4*>(&senc[buf][4]);
    const uint32_t top =
        max(max(max(ka.x, ka.y), max(ka.z, ka.w)), max(max(kb.x, kb.y), max(kb.z, kb.w)));
    const uint32_t e0 = min(ka.x == top ? ea.x : kNoIndex, ka.y == top ? ea.y : kNoIndex);
    const uint32_t e1 = min(ka.z == top ? ea.z : kNoIndex, ka.w == top ? ea.w : kNoIndex);
    const uint32_t e2 = min(kb.x == top ? eb.x : kNoIndex, kb.y == top ? eb.y : kNoIndex);
    const uint32_t e3 = min(kb.z == top ? eb.z : kNoIndex, kb.w == top ? eb.w : kNoIndex);
    // Drop the stamp; the mask also keeps the read inside the copy whatever the slots hold.
    const uint32_t off = min(min(e0, e1), min(e2, e3)) & kP2OffMask;
    const float4 qn = *reinterpret_cast<const float4*>(p2_smem + off);
    qx = qn.x;
    qy = qn.y;
    qz = qn.z;
    if (tid == 0) o[s] = off >> 4;
  }
}

// Clouds beyond 8192 points: running distances in global memory (scratch, (B, N)).
template <typename T>
__global__ void __launch_bounds__(kMaxThreads)
    fps_global_kernel(const T* __restrict__ points, int64_t n, int64_t m, T* __restrict__ mind,
                      int64_t* __restrict__ out) {
  using K = typename KeyOf<T>::type;
  __shared__ WarpSlots<T> slots;
  const T* pts = points + 3 * n * blockIdx.x;
  T* md = mind + n * blockIdx.x;
  int64_t* o = out + m * blockIdx.x;
  for (int64_t i = threadIdx.x; i < n; i += blockDim.x) md[i] = dev_inf<T>();
  T q[3] = {pts[0], pts[1], pts[2]};
  if (threadIdx.x == 0) o[0] = 0;
  for (int64_t s = 1; s < m; ++s) {
    K best = K::zero();
    uint32_t bi = kNoIndex;
    T bxyz[3] = {T(0), T(0), T(0)};
    for (int64_t i = threadIdx.x; i < n; i += blockDim.x) {
      const T px = pts[3 * i], py = pts[3 * i + 1], pz = pts[3 * i + 2];
      const T d = sqdist3_dev(px, py, pz, q[0], q[1], q[2]);
      T v = md[i];
      if (d < v) {
        v = d;
        md[i] = d;
      }
      const K kv = K::of(v);
      if (bi == kNoIndex || kv > best) {
        best = kv;
        bi = static_cast<uint32_t>(i);
        bxyz[0] = px;
        bxyz[1] = py;
        bxyz[2] = pz;
      }
    }
    const uint32_t win = block_argmax(slots, static_cast<int>(s & 1), best, bi, bxyz, q);
    if (threadIdx.x == 0) o[s] = win;
  }
}

template <typename T, int P>
void launch_reg(const Tensor& pts, int64_t B, int64_t N, int64_t m, Tensor& idx) {
  const int threads = static_cast<int>(ceil_div(ceil_div(N, P), 32) * 32);
  fps_reg_kernel<T, P><<<static_cast<unsigned>(B), threads, 0, current_stream()>>>(
      pts.const_data_ptr<T>(), N, m, idx.data_ptr<int64_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

// pruned2 takes kP2Smem bytes of dynamic shared memory, above the 48 KiB default: sm_80 and
// sm_90 allow it (opt-in), sm_86 and sm_89 (99 KiB a block) do not and keep the pruned kernel.
// Checked, and opted in, once per device (up to 64 devices; beyond, on every call).
bool pruned2_ready() {
  static std::atomic<uint64_t> checked{0}, usable{0};
  int dev = 0;
  C10_CUDA_CHECK(cudaGetDevice(&dev));
  const uint64_t bit = dev < 64 ? uint64_t(1) << dev : 0;
  if (bit != 0 && (checked.load() & bit) != 0) return (usable.load() & bit) != 0;
  int optin = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&optin, cudaDevAttrMaxSharedMemoryPerBlockOptin, dev));
  const bool ok = static_cast<size_t>(optin) >= kP2Smem + 1024;  // + its static slots
  if (ok) {
    C10_CUDA_CHECK(cudaFuncSetAttribute(fps_pruned2_kernel,
                                        cudaFuncAttributeMaxDynamicSharedMemorySize,
                                        static_cast<int>(kP2Smem)));
    usable.fetch_or(bit);
  }
  checked.fetch_or(bit);  // after usable: a reader that sees it checked sees the verdict
  return ok;
}

void launch_pruned2(const Tensor& pts, int64_t B, int64_t N, int64_t m, Tensor& idx) {
  fps_pruned2_kernel<<<static_cast<unsigned>(B), kP2Threads, kP2Smem, current_stream()>>>(
      pts.const_data_ptr<float>(), N, m, idx.data_ptr<int64_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

// Which kernel serves float32 clouds of 1025..8192 points: the 8-warp pruned kernel (pruned2)
// where the device has its shared memory, else the 32-warp pruned kernel. The fps_cuda
// variant pruned (variants.h) runs the 32-warp kernel on any device, so that the tests and
// benchmarks check on one card the kernel that other cards run; float64 and clouds outside
// 1025..8192 keep their own kernels whatever it says.
enum class FpsKernel { kPruned2, kPruned };

FpsKernel fps_kernel_choice() {
  const char* name = variant(VariantOp::kFpsCuda);
  if (std::strcmp(name, "pruned") == 0) return FpsKernel::kPruned;
  return FpsKernel::kPruned2;
}

Tensor farthest_point_sample_cuda(const Tensor& points, int64_t m) {
  check_fps_args(points, m);
  const int64_t B = points.size(0), N = points.size(1);
  TORCH_CHECK_VALUE(N < (int64_t(1) << 32) - 1, kOp, ": clouds are limited to 2^32 - 1 points");
  const c10::cuda::CUDAGuard guard(points.device());
  const Tensor pts = points.contiguous();
  Tensor idx = at::empty({B, m}, pts.options().dtype(at::kLong));
  if (B == 0) return idx;
  DeviceFlags flags(pts, 1);
  AT_DISPATCH_FLOATING_TYPES(pts.scalar_type(), "farthest_point_sample_cuda", [&] {
    flags.first_nonfinite<scalar_t>(0, pts, 1);
    const bool pruned = std::is_same_v<scalar_t, float> && N > kMaxThreads &&
                        N <= kMaxPerThread * kMaxThreads;
    if (pruned && fps_kernel_choice() == FpsKernel::kPruned2 && pruned2_ready()) {
      launch_pruned2(pts, B, N, m, idx);
    } else if (pruned) {
      fps_pruned_kernel<<<static_cast<unsigned>(B), kMaxThreads, 0, current_stream()>>>(
          reinterpret_cast<const float*>(pts.const_data_ptr<scalar_t>()), N, m,
          idx.data_ptr<int64_t>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    } else if (N <= kMaxThreads) {
      launch_reg<scalar_t, 1>(pts, B, N, m, idx);
    } else if (N <= 2 * kMaxThreads) {
      launch_reg<scalar_t, 2>(pts, B, N, m, idx);
    } else if (N <= 4 * kMaxThreads) {
      launch_reg<scalar_t, 4>(pts, B, N, m, idx);
    } else if (N <= kMaxPerThread * kMaxThreads) {
      launch_reg<scalar_t, kMaxPerThread>(pts, B, N, m, idx);
    } else {
      Tensor mind = at::empty({B, N}, pts.options());
      fps_global_kernel<scalar_t><<<static_cast<unsigned>(B), kMaxThreads, 0, current_stream()>>>(
          pts.const_data_ptr<scalar_t>(), N, m, mind.data_ptr<scalar_t>(),
          idx.data_ptr<int64_t>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
  });
  const int64_t bad = flags.read()[0];
  if (bad != kNoBad) {
    const int64_t p = bad / 3;
    TORCH_CHECK_VALUE(false, kOp, ": points has a non-finite coordinate (cloud ", p / N,
                      ", point ", p % N, ")");
  }
  return idx;
}

}  // namespace

TORCH_LIBRARY_IMPL(unpwc_svdlo, CUDA, m) {
  m.impl("farthest_point_sample", &farthest_point_sample_cuda);
}

}  // namespace unpwc_svdlo
