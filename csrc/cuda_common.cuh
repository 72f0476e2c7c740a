// Shared helpers of the CUDA kernels: the launch context, rounding-explicit arithmetic, and
// the device-side "first bad element" flags behind the data-dependent input checks.
//
// Data-dependent checks (non-finite coordinates, indices out of range, negative weights) run
// on the device: each records the lowest offending position with atomicMin into one slot of
// a small int64 tensor, and the host reads all slots of a call back with one copy (one
// synchronisation per call), then raises the same ValueError as the CPU twin.
#pragma once

#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/full.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <cuda_runtime.h>

#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

#include "common.h"

namespace unpwc_svdlo {

constexpr int64_t kNoBad = std::numeric_limits<int64_t>::max();

inline cudaStream_t current_stream() { return c10::cuda::getCurrentCUDAStream().stream(); }

inline int64_t ceil_div(int64_t a, int64_t b) { return (a + b - 1) / b; }

// Grid size for a grid-stride loop over n items.
inline unsigned grid_for(int64_t n, int threads, int64_t cap = 65535LL * 16) {
  const int64_t g = ceil_div(n, threads);
  return static_cast<unsigned>(g < 1 ? 1 : (g > cap ? cap : g));
}

// Correctly rounded operations without contraction (the build also passes --fmad=false);
// ((dx*dx + dy*dy) + dz*dz) as common.h's sqdist3, so selections agree bit for bit with the
// CPU twins.
__device__ __forceinline__ float mul_rn(float a, float b) { return __fmul_rn(a, b); }
__device__ __forceinline__ double mul_rn(double a, double b) { return __dmul_rn(a, b); }
__device__ __forceinline__ float add_rn(float a, float b) { return __fadd_rn(a, b); }
__device__ __forceinline__ double add_rn(double a, double b) { return __dadd_rn(a, b); }
__device__ __forceinline__ float sub_rn(float a, float b) { return __fsub_rn(a, b); }
__device__ __forceinline__ double sub_rn(double a, double b) { return __dsub_rn(a, b); }

template <typename T>
__device__ __forceinline__ T sqdist3_dev(T ax, T ay, T az, T bx, T by, T bz) {
  const T dx = sub_rn(ax, bx), dy = sub_rn(ay, by), dz = sub_rn(az, bz);
  return add_rn(add_rn(mul_rn(dx, dx), mul_rn(dy, dy)), mul_rn(dz, dz));
}

// +infinity on the device (std::numeric_limits is host-only without --expt-relaxed-constexpr).
template <typename T>
__device__ __forceinline__ T dev_inf();
template <>
__device__ __forceinline__ float dev_inf<float>() {
  return __int_as_float(0x7f800000);
}
template <>
__device__ __forceinline__ double dev_inf<double>() {
  return __longlong_as_double(0x7ff0000000000000LL);
}

__device__ __forceinline__ void flag_min(int64_t* slot, int64_t v) {
  atomicMin(reinterpret_cast<unsigned long long*>(slot), static_cast<unsigned long long>(v));
}

// slot <- min(slot, i / group) over the elements i of p[0, n) that are not finite.
template <typename T>
__global__ void first_nonfinite_kernel(const T* __restrict__ p, int64_t n, int64_t group,
                                       int64_t* slot) {
  int64_t found = kNoBad;
  for (int64_t i = blockIdx.x * int64_t(blockDim.x) + threadIdx.x; i < n;
       i += int64_t(gridDim.x) * blockDim.x) {
    if (!isfinite(p[i])) {
      found = i / group;
      break;  // later elements of this thread have larger indices
    }
  }
  if (found != kNoBad) flag_min(slot, found);
}

// Device flags of one call: `count` int64 slots initialised to kNoBad.
class DeviceFlags {
 public:
  // Unchecked (data_checks() off on this thread): the slots are left uninitialised (the
  // kernels may still write them), the scans for non-finite values are not launched, and
  // read() reports no bad element without copying: the call synchronises nothing.
  DeviceFlags(const at::Tensor& like, int count)
      : checking_(data_checks()),
        flags_(checking_ ? at::full({count}, kNoBad, like.options().dtype(at::kLong))
                         : at::empty({count}, like.options().dtype(at::kLong))) {}

  bool checking() const { return checking_; }

  int64_t* slot(int i) { return flags_.data_ptr<int64_t>() + i; }

  // Marks slot i with the first non-finite element of t (contiguous) by element groups.
  template <typename T>
  void first_nonfinite(int i, const at::Tensor& t, int64_t group) {
    const int64_t n = t.numel();
    if (n == 0 || !checking_) return;
    constexpr int kThreads = 256;
    first_nonfinite_kernel<T><<<grid_for(n, kThreads, 4096), kThreads, 0, current_stream()>>>(
        t.const_data_ptr<T>(), n, group, slot(i));
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }

  // One device-to-host copy (the call's only synchronisation for its checks).
  std::vector<int64_t> read() const {
    if (!checking_) return std::vector<int64_t>(flags_.numel(), kNoBad);
    const at::Tensor h = flags_.cpu();
    const int64_t* p = h.const_data_ptr<int64_t>();
    return std::vector<int64_t>(p, p + h.numel());
  }

 private:
  bool checking_;
  at::Tensor flags_;
};

}  // namespace unpwc_svdlo
