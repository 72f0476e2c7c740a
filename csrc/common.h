// Shared input checks and helpers for every unpwc_svdlo kernel (CPU and CUDA).
//
// The Python wrappers in unpwc_svdlo.ops check shapes and dtypes first with friendlier
// messages; these checks guard the kernels themselves (direct torch.ops calls included) so
// that bad input raises ValueError/TypeError and never reads out of bounds.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/util/Exception.h>

#include <cmath>
#include <string>

namespace unpwc_svdlo {

using at::Tensor;

// Whether this thread's CUDA kernels run their data-dependent input checks (non-finite
// coordinates, indices out of range, negative weights). Each such check costs the call a
// device-to-host synchronisation. On by default; unpwc_svdlo.ops.unchecked() turns them off
// for a block of work on trusted tensors (Odometry's network forward on prepared clouds), so
// that the host queues the kernels without waiting for each one. Unchecked, the kernels stay
// memory-safe (an index out of range gathers zeros; a non-finite coordinate gives non-finite
// results, and knn indices stay in range) but raise nothing. The CPU kernels always check:
// there, the checks cost no synchronisation. Thread-local: autograd's backward threads check.
bool data_checks();
void set_data_checks(bool on);

// Float32 or float64 only: integer, half and complex tensors raise TypeError.
inline void check_float(const Tensor& t, const char* op, const char* name) {
  TORCH_CHECK_TYPE(t.scalar_type() == at::kFloat || t.scalar_type() == at::kDouble, op, ": ",
                   name, " must be float32 or float64, got ", t.scalar_type());
}

inline void check_index(const Tensor& t, const char* op, const char* name) {
  TORCH_CHECK_TYPE(t.scalar_type() == at::kLong, op, ": ", name, " must be int64, got ",
                   t.scalar_type());
}

// (B, N, 3) float points.
inline void check_points(const Tensor& t, const char* op, const char* name) {
  check_float(t, op, name);
  TORCH_CHECK_VALUE(t.dim() == 3 && t.size(2) == 3, op, ": ", name,
                    " must have shape (B, N, 3), got ", t.sizes());
}

inline void check_same_device(const Tensor& a, const Tensor& b, const char* op,
                              const char* na, const char* nb) {
  TORCH_CHECK_VALUE(a.device() == b.device(), op, ": ", na, " is on ", a.device(), " but ", nb,
                    " is on ", b.device());
}

inline void check_same_dtype(const Tensor& a, const Tensor& b, const char* op, const char* na,
                             const char* nb) {
  TORCH_CHECK_TYPE(a.scalar_type() == b.scalar_type(), op, ": ", na, " is ", a.scalar_type(),
                   " but ", nb, " is ", b.scalar_type());
}

template <typename T>
inline bool finite3(const T* p) {
  return std::isfinite(p[0]) && std::isfinite(p[1]) && std::isfinite(p[2]);
}

// Squared distance in one fixed evaluation order ((dx*dx + dy*dy) + dz*dz), shared by every
// kernel and the pure-torch reference so that selections (FPS, knn) agree bit for bit.
template <typename T>
inline T sqdist3(const T* a, const T* b) {
  const T dx = a[0] - b[0];
  const T dy = a[1] - b[1];
  const T dz = a[2] - b[2];
  return (dx * dx + dy * dy) + dz * dz;
}

}  // namespace unpwc_svdlo
