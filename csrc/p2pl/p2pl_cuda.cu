// Batched linearised point-to-plane solve on CUDA and its backward.
//
// Forward, two kernels:
//  rows: blocks of 256 threads own 2048 consecutive rows of one system; each thread
//     accumulates the 27 sums (A^T W A upper triangle, A^T W b) of its 8 rows in the input
//     precision (float32 partial sums over 8 rows, like the CPU twin's 8-row lane sums),
//     then the block reduces them in double in a fixed order (each warp's 27 sums by a
//     reduce-scatter, then the warps in order) and writes one partial per block.
//     Negative or NaN weights are recorded (lowest row) for the error.
//  finish: 4 systems per warp, one per segment of 8 lanes: a system's partials added in order
//     (deterministic), kept as normal_eqs, non-finite sums flagged, and the
//     eigen-decomposition and pinv solve on the segment's lanes (p2pl/eigh6_lanes.cuh: the
//     same function as eigh6 + pinv_solve6 to rounding).
// Backward: one thread per system runs eigh6 again on the saved sums and
// pinv_solve6_backward; then one thread per row applies p2pl_row_backward (p2pl_math.h).
// The data-dependent checks are read back once per call, through pinned host memory that the
// last finishing warp writes (wait_flags).
#include <ATen/Dispatch.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/empty_like.h>
#include <torch/library.h>

#include <c10/cuda/CUDAFunctions.h>

#include <atomic>
#include <optional>
#include <tuple>

#include "cuda_common.cuh"
#include "op_args.h"
#include "p2pl/eigh6.h"
#include "p2pl/eigh6_lanes.cuh"
#include "p2pl/p2pl_math.h"

namespace unpwc_svdlo {
namespace {

constexpr const char* kOp = "p2pl_solve";
constexpr int kRowThreads = 256;
constexpr int kRowsPerThread = 8;
constexpr int64_t kRowsPerBlock = int64_t(kRowThreads) * kRowsPerThread;
constexpr int kSolveThreads = 32;

// Half of a warp reduce-scatter step: lanes hold H entries; entry i of the lanes whose bit
// H/2 is clear pairs with entry i of the partner (lane ^ H/2), entry i + H/2 for the others;
// each lane keeps H/2 sums (its half of the pairs).
template <int H>
__device__ __forceinline__ void scatter_step(double* v, int lane) {
  const bool up = (lane & (H / 2)) != 0;
#pragma unroll
  for (int i = 0; i < H / 2; ++i) {
    const double send = up ? v[i] : v[i + H / 2];
    const double keep = up ? v[i + H / 2] : v[i];
    v[i] = keep + __shfl_xor_sync(0xffffffffu, send, H / 2);
  }
}

// The warp's sum of entry `lane` of acc (0 for lanes >= kAcc), by a reduce-scatter: 16 + 8 +
// 4 + 2 + 1 exchanges (the first in T: a float shuffled, then widened, is the same double)
// instead of 5 per entry (135 double shuffles for 27 entries). Every sum pairs the same
// lanes in the same order as a per-entry shfl_down tree (lane j with j + 16, then + 8, ...;
// addition is commutative), so each result is that tree's bits.
template <typename T>
__device__ __forceinline__ double warp_scatter_sum(const T* acc, int lane) {
  const bool up = (lane & 16) != 0;
  double v[16];
#pragma unroll
  for (int i = 0; i < 16; ++i) {
    const T lo = acc[i], hi = i + 16 < kAcc ? acc[i + 16] : T(0);
    const T got = __shfl_xor_sync(0xffffffffu, up ? lo : hi, 16);
    v[i] = static_cast<double>(up ? hi : lo) + static_cast<double>(got);
  }
  scatter_step<16>(v, lane);
  scatter_step<8>(v, lane);
  scatter_step<4>(v, lane);
  scatter_step<2>(v, lane);
  return v[0];
}

// The row pass of block blockIdx.x (system blockIdx.x / S, segment blockIdx.x % S): its 27
// sums in partial[blockIdx.x], written by threads 0..26 (every thread reaches the barrier).
template <typename T>
__global__ void __launch_bounds__(kRowThreads)
    p2pl_rows_kernel(const T* __restrict__ s, const T* __restrict__ t, const T* __restrict__ n,
                     const T* __restrict__ w, int64_t N, int64_t S, double* __restrict__ partial,
                     int64_t* bad_weight) {
  const int64_t b = blockIdx.x / S, seg = blockIdx.x % S;
  const int64_t r0 = b * N + seg * kRowsPerBlock;
  const int64_t r1 = min(r0 + kRowsPerBlock, (b + 1) * N);
  T acc[kAcc];
#pragma unroll
  for (int e = 0; e < kAcc; ++e) acc[e] = T(0);
#pragma unroll 2
  for (int64_t r = r0 + threadIdx.x; r < r1; r += kRowThreads) {
    T a[6], rb;
    p2pl_row(s + 3 * r, t + 3 * r, n + 3 * r, a, rb);
    T wr = T(1);
    if (w != nullptr) {
      wr = w[r];
      if (!(wr >= T(0))) flag_min(bad_weight, r);
    }
    T wa[6];
#pragma unroll
    for (int i = 0; i < 6; ++i) wa[i] = wr * a[i];
    int e = 0;
#pragma unroll
    for (int i = 0; i < 6; ++i)
#pragma unroll
      for (int j = i; j < 6; ++j) acc[e++] += wa[i] * a[j];
#pragma unroll
    for (int i = 0; i < 6; ++i) acc[21 + i] += wa[i] * rb;
  }
  // Block reduction in double, fixed order: each warp's sums, then the warps in order.
  __shared__ double red[kRowThreads / 32][kAcc];
  const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5;
  const double warp_sum = warp_scatter_sum(acc, lane);
  if (lane < kAcc) red[warp][lane] = warp_sum;
  __syncthreads();
  if (threadIdx.x < kAcc) {
    double v = 0.0;
    for (int wi = 0; wi < kRowThreads / 32; ++wi) v += red[wi][threadIdx.x];
    partial[blockIdx.x * int64_t(kAcc) + threadIdx.x] = v;
  }
}

__device__ __forceinline__ void unpack_dev(const double* acc, double h[6][6], double* g) {
  for (int i = 0; i < 6; ++i)
    for (int j = i; j < 6; ++j) h[i][j] = h[j][i] = acc[tri_index(i, j)];
  for (int i = 0; i < 6; ++i) g[i] = acc[21 + i];
}

// ---------------------------------------------------------------- finish
// eigh6_lanes.cuh's exchange within one of the 4 segments of 8 lanes of a warp (the mask
// names the segment: segments may take different branches, e.g. stop after different sweep
// counts, when they solve different systems).
struct WarpLanes8 {
  __device__ __forceinline__ double shfl(double v, int src) const {
    return __shfl_sync(0xffu << (threadIdx.x & 24), v, src, lanes6::kLanes);
  }
};

// One warp, all 32 lanes: segment g (lanes 8g..8g+7) finishes system b (its own value per
// segment; `active` false: a padding segment, which solves zeros and writes nothing). Sums
// of the partials, checks, eigen-decomposition and solve.
template <typename T>
__device__ __forceinline__ void finish_segment(const double* __restrict__ partial, int64_t b,
                                               bool active, int64_t S, double rtol,
                                               T* __restrict__ x, T* __restrict__ eigvals,
                                               double* __restrict__ normal_eqs,
                                               int64_t* bad_system) {
  __shared__ double sums[4][kAcc];
  const int lane = threadIdx.x & 31, seg = lane >> 3, k = lane & (lanes6::kLanes - 1);
  // Lane k adds entries k, k + 8, k + 16, k + 24 of its system's partials, each in block
  // order (deterministic: the same bits on every run). L2 loads (__ldcg): each partial is
  // read once.
  bool bad = false;
#pragma unroll
  for (int e = k; e < kAcc; e += lanes6::kLanes) {
    double acc = 0.0;
    if (active) {
      const double* p = partial + b * S * kAcc + e;
      for (int64_t c = 0; c < S; ++c) acc += __ldcg(p + c * kAcc);
      normal_eqs[b * kAcc + e] = acc;
    }
    sums[seg][e] = acc;
    bad |= !isfinite(acc);
  }
  const unsigned bad_lanes = __ballot_sync(0xffffffffu, bad);
  __syncwarp();
  if (active && k == 0 && ((bad_lanes >> (8 * seg)) & 0xffu) != 0) flag_min(bad_system, b);
  // Lane k < 6 takes row k of H and g[k]; padding lanes (k = 6, 7) take zeros.
  double a[6];
#pragma unroll
  for (int j = 0; j < 6; ++j) a[j] = k < 6 ? sums[seg][tri_index(min(k, j), max(k, j))] : 0.0;
  const double g = k < 6 ? sums[seg][21 + k] : 0.0;
  const WarpLanes8 lanes;
  double v[6], wv;
  int rank;
  lanes6::eigh6_lanes(lanes, k, a, v);
  const double xk = lanes6::pinv_solve6_lanes(lanes, k, a, v, g, rtol, wv, rank);
  if (active && k < 6) {
    x[b * 6 + k] = static_cast<T>(xk);
    eigvals[b * 6 + rank] = static_cast<T>(wv);
  }
}

// After a finishing warp (all lanes): the last of the call's `count` finishing warps copies
// the two check slots into pinned host memory, then writes the call's token there; the host
// waits for the token (see wait_flags). Release/acquire through the arrival counter `done`:
// every flag_min of the call precedes some finishing warp's arrival (the row kernel's flags
// precede the finish kernel; a finishing warp flags before it arrives).
__device__ __forceinline__ void report_done(const int64_t* flags, unsigned* done, int64_t count,
                                            volatile int64_t* host, int64_t token) {
  __syncwarp();
  if ((threadIdx.x & 31) != 0 || host == nullptr) return;
  __threadfence();
  const unsigned before = atomicAdd(done, 1u);  // starts at 0xffffffff (memset to 0xff)
  if (before + 1u != static_cast<unsigned>(count - 1)) return;
  __threadfence();
  host[0] = __ldcg(reinterpret_cast<const long long*>(flags));
  host[1] = __ldcg(reinterpret_cast<const long long*>(flags) + 1);
  __threadfence_system();
  host[2] = token;
}

// The finish, after p2pl_rows_kernel: one warp per 4 systems (a system per segment).
template <typename T>
__global__ void __launch_bounds__(32)
    p2pl_finish_kernel(const double* __restrict__ partial, int64_t B, int64_t S, double rtol,
                       T* __restrict__ x, T* __restrict__ eigvals,
                       double* __restrict__ normal_eqs, int64_t* flags, unsigned* done,
                       volatile int64_t* host, int64_t token) {
  const int64_t b = 4 * int64_t(blockIdx.x) + (threadIdx.x >> 3);
  finish_segment(partial, b, b < B, S, rtol, x, eigvals, normal_eqs, flags + 1);
  report_done(flags, done, gridDim.x, host, token);
}

// The check slots of a call (ws: the device workspace, slots 0 and 1).
// Waits for the token that report_done writes into pinned host memory (`host`, whose device
// address the kernel got; a spin on the host, with a stream query now and then so that a
// failed kernel raises instead of hanging); where no device address exists, or the stream
// ended without the token, one copy of the device slots instead.
void wait_flags(const int64_t* ws, volatile int64_t* host, bool mapped, int64_t token,
                int64_t bad[2]) {
  if (c10::cuda::warning_state().get_sync_debug_mode() != c10::cuda::SyncDebugMode::L_DISABLED)
    c10::cuda::warn_or_error_on_sync();
  const c10::cuda::CUDAStream stream = c10::cuda::getCurrentCUDAStream();
  bool got = false;
  if (mapped) {
    for (unsigned spin = 1;; ++spin) {
      if (host[2] == token) {
        got = true;
        break;
      }
      if (spin % 4096 == 0 && stream.query()) {  // done (or raises on a kernel error)
        got = host[2] == token;
        break;
      }
    }
  }
  if (got) {
    std::atomic_thread_fence(std::memory_order_acquire);  // the slots were written before it
    bad[0] = host[0];
    bad[1] = host[1];
  } else {
    c10::cuda::memcpy_and_sync(bad, ws, 2 * sizeof(int64_t), cudaMemcpyDeviceToHost, stream);
  }
  for (int i = 0; i < 2; ++i) bad[i] = bad[i] == -1 ? kNoBad : bad[i];
}

std::tuple<Tensor, Tensor, Tensor> p2pl_solve_cuda(const Tensor& src, const Tensor& tgt,
                                                   const Tensor& normals,
                                                   const std::optional<Tensor>& weights,
                                                   std::optional<double> rtol) {
  check_p2pl_args(src, tgt, normals, weights, kOp);
  TORCH_CHECK_VALUE(src.size(1) >= 1, kOp, ": each system needs at least one row (N >= 1)");
  const double tol = resolve_p2pl_rtol(rtol, src.scalar_type());
  const int64_t B = src.size(0), N = src.size(1);
  const c10::cuda::CUDAGuard guard(src.device());
  const Tensor s = src.contiguous(), t = tgt.contiguous(), n = normals.contiguous();
  Tensor w;
  if (weights.has_value()) w = weights->contiguous();
  Tensor x = at::empty({B, 6}, s.options());
  Tensor eigvals = at::empty({B, 6}, s.options());
  Tensor normal_eqs = at::empty({B, kAcc}, s.options().dtype(at::kDouble));
  if (B == 0) return {x, eigvals, normal_eqs};
  const int64_t S = ceil_div(N, kRowsPerBlock);
  Tensor partial = at::empty({B * S, kAcc}, s.options().dtype(at::kDouble));
  // Device workspace, one memset to 0xff: the two check slots (all ones: "none", above any
  // row or system index for atomicMin), then the finished-warps counter (32-bit, starting at
  // 0xffffffff: see report_done).
  Tensor ws = at::empty({3}, s.options().dtype(at::kLong));
  int64_t* wp = ws.data_ptr<int64_t>();
  unsigned* done = reinterpret_cast<unsigned*>(wp + 2);
  C10_CUDA_CHECK(cudaMemsetAsync(wp, 0xff, ws.numel() * sizeof(int64_t), current_stream()));
  // Pinned host slots for the check values and the token (see wait_flags); none when this
  // thread's data checks are off (the kernels then report nothing and nothing waits).
  static std::atomic<int64_t> next_token{1};
  const bool checking = data_checks();
  const int64_t token = checking ? next_token.fetch_add(1) : 0;
  Tensor hb;
  volatile int64_t* host = nullptr;
  void* dev_host = nullptr;
  if (checking) {
    hb = at::empty({3}, at::TensorOptions().dtype(at::kLong).pinned_memory(true));
    host = hb.data_ptr<int64_t>();
    host[2] = 0;
    if (cudaHostGetDevicePointer(&dev_host, hb.data_ptr(), 0) != cudaSuccess) {
      (void)cudaGetLastError();  // not mapped: the copy fallback
      dev_host = nullptr;
    }
  }
  volatile int64_t* kh = static_cast<volatile int64_t*>(dev_host);
  AT_DISPATCH_FLOATING_TYPES(s.scalar_type(), "p2pl_solve_cuda", [&] {
    using T = scalar_t;
    const T* wt = weights.has_value() ? w.const_data_ptr<T>() : nullptr;
    p2pl_rows_kernel<T><<<static_cast<unsigned>(B * S), kRowThreads, 0, current_stream()>>>(
        s.const_data_ptr<T>(), t.const_data_ptr<T>(), n.const_data_ptr<T>(), wt, N, S,
        partial.data_ptr<double>(), wp);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    p2pl_finish_kernel<T><<<static_cast<unsigned>(ceil_div(B, 4)), 32, 0, current_stream()>>>(
        partial.const_data_ptr<double>(), B, S, tol, x.data_ptr<T>(), eigvals.data_ptr<T>(),
        normal_eqs.data_ptr<double>(), wp, done, kh, token);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  int64_t bad[2];
  if (checking) {
    wait_flags(wp, host, kh != nullptr, token, bad);
  } else {
    bad[0] = bad[1] = kNoBad;
  }
  if (bad[0] != kNoBad) {
    const double v = w.view({-1})[bad[0]].item<double>();
    TORCH_CHECK_VALUE(false, kOp, ": weights must be non-negative and finite, got ", v,
                      " (system ", bad[0] / N, ", row ", bad[0] % N, ")");
  }
  TORCH_CHECK_VALUE(bad[1] == kNoBad, kOp, ": system ", bad[1],
                    " has non-finite values in src, tgt, normals or weights");
  return {x, eigvals, normal_eqs};
}

// Per system: m = Hbar + Hbar^T (36) and gbar (6) of the truncated pseudo-inverse.
template <typename T>
__global__ void __launch_bounds__(kSolveThreads)
    p2pl_backward_system_kernel(const T* __restrict__ gx, const double* __restrict__ normal_eqs,
                                int64_t B, double rtol, double* __restrict__ mats,
                                double* __restrict__ gbars) {
  const int64_t b = blockIdx.x * int64_t(blockDim.x) + threadIdx.x;
  if (b >= B) return;
  double h[6][6], g[6], wv[6], v[6][6], xbar[6], m[6][6], gb[6];
  unpack_dev(normal_eqs + b * kAcc, h, g);
  eigh6(h, wv, v);
  for (int i = 0; i < 6; ++i) xbar[i] = static_cast<double>(gx[b * 6 + i]);
  pinv_solve6_backward(wv, v, g, xbar, rtol, gb, m);
  for (int i = 0; i < 6; ++i) {
    gbars[b * 6 + i] = gb[i];
    for (int j = 0; j < 6; ++j) mats[b * 36 + i * 6 + j] = m[i][j];
  }
}

template <typename T>
__global__ void __launch_bounds__(kRowThreads)
    p2pl_backward_rows_kernel(const T* __restrict__ s, const T* __restrict__ t,
                              const T* __restrict__ n, const T* __restrict__ w, int64_t N,
                              int64_t S, const double* __restrict__ mats,
                              const double* __restrict__ gbars, T* __restrict__ gs,
                              T* __restrict__ gt, T* __restrict__ gn, T* __restrict__ gw) {
  const int64_t b = blockIdx.x / S, seg = blockIdx.x % S;
  __shared__ double m[6][6];
  __shared__ double gbar[6];
  if (threadIdx.x < 36) m[threadIdx.x / 6][threadIdx.x % 6] = mats[b * 36 + threadIdx.x];
  if (threadIdx.x < 6) gbar[threadIdx.x] = gbars[b * 6 + threadIdx.x];
  __syncthreads();
  const int64_t r0 = b * N + seg * kRowsPerBlock;
  const int64_t r1 = min(r0 + kRowsPerBlock, (b + 1) * N);
  for (int64_t r = r0 + threadIdx.x; r < r1; r += kRowThreads) {
    p2pl_row_backward(s + 3 * r, t + 3 * r, n + 3 * r, w == nullptr ? T(1) : w[r], m, gbar,
                      gs + 3 * r, gt + 3 * r, gn + 3 * r, gw == nullptr ? nullptr : gw + r);
  }
}

std::tuple<Tensor, Tensor, Tensor, std::optional<Tensor>> p2pl_solve_backward_cuda(
    const Tensor& grad_x, const Tensor& src, const Tensor& tgt, const Tensor& normals,
    const std::optional<Tensor>& weights, const Tensor& normal_eqs, std::optional<double> rtol) {
  check_p2pl_backward_args(grad_x, src, tgt, normals, weights, normal_eqs);
  const int64_t B = src.size(0), N = src.size(1);
  const double tol = resolve_p2pl_rtol(rtol, src.scalar_type());
  const c10::cuda::CUDAGuard guard(src.device());
  const Tensor s = src.contiguous(), t = tgt.contiguous(), n = normals.contiguous();
  const Tensor gx = grad_x.contiguous().to(s.scalar_type());
  const Tensor ne = normal_eqs.contiguous();
  Tensor w, gw;
  if (weights.has_value()) {
    w = weights->contiguous();
    gw = at::empty_like(w);
  }
  Tensor gs = at::empty_like(s), gt = at::empty_like(t), gn = at::empty_like(n);
  std::optional<Tensor> gw_out;
  if (weights.has_value()) gw_out = gw;
  if (B == 0 || N == 0) return {gs, gt, gn, gw_out};
  const int64_t S = ceil_div(N, kRowsPerBlock);
  Tensor mats = at::empty({B, 36}, s.options().dtype(at::kDouble));
  Tensor gbars = at::empty({B, 6}, s.options().dtype(at::kDouble));
  AT_DISPATCH_FLOATING_TYPES(s.scalar_type(), "p2pl_solve_backward_cuda", [&] {
    using T = scalar_t;
    p2pl_backward_system_kernel<T><<<static_cast<unsigned>(ceil_div(B, kSolveThreads)),
                                     kSolveThreads, 0, current_stream()>>>(
        gx.const_data_ptr<T>(), ne.const_data_ptr<double>(), B, tol, mats.data_ptr<double>(),
        gbars.data_ptr<double>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    p2pl_backward_rows_kernel<T><<<static_cast<unsigned>(B * S), kRowThreads, 0,
                                   current_stream()>>>(
        s.const_data_ptr<T>(), t.const_data_ptr<T>(), n.const_data_ptr<T>(),
        weights.has_value() ? w.const_data_ptr<T>() : nullptr, N, S,
        mats.const_data_ptr<double>(), gbars.const_data_ptr<double>(), gs.data_ptr<T>(),
        gt.data_ptr<T>(), gn.data_ptr<T>(), weights.has_value() ? gw.data_ptr<T>() : nullptr);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {gs, gt, gn, gw_out};
}

}  // namespace

TORCH_LIBRARY_IMPL(unpwc_svdlo, CUDA, m) {
  m.impl("p2pl_solve", &p2pl_solve_cuda);
  m.impl("p2pl_solve_backward", &p2pl_solve_backward_cuda);
}

}  // namespace unpwc_svdlo
