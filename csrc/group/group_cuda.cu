// Grouping (gather of neighbour features) on CUDA and its backward (scatter-add).
//
// Forward: one thread per output element, consecutive threads along the channels (coalesced
// reads of a neighbour's feature row and coalesced writes); an element is 16 bytes (4 floats,
// 2 doubles) where the channel count and the pointers allow it, and the index arithmetic is
// 32-bit where the sizes fit (a 64-bit division per element cost more than the copy).
// Backward: atomicAdd into the zeroed gradient (its float rounding may vary between runs,
// unlike the CPU's fixed order). Indices out of range are recorded on the device and raise
// ValueError after the kernel.
#include <ATen/Dispatch.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include "cuda_common.cuh"
#include "op_args.h"

namespace unpwc_svdlo {
namespace {

// V channels moved as one load and one store.
template <typename T, int V>
struct alignas(sizeof(T) * V) Pack {
  T v[V];
};

// I: the index type (int32_t where every offset fits, else int64_t). Sizes in packs.
template <typename T, int V, typename I>
__global__ void group_kernel(const T* __restrict__ f, const int64_t* __restrict__ idx, I total,
                             I N, I C, I rows_per_cloud, T* __restrict__ out, int64_t* bad) {
  using P = Pack<T, V>;
  const P* fp = reinterpret_cast<const P*>(f);
  P* op = reinterpret_cast<P*>(out);
  for (I e = blockIdx.x * I(blockDim.x) + threadIdx.x; e < total;
       e += I(gridDim.x) * I(blockDim.x)) {
    const I r = e / C, c = e - r * C;
    const int64_t n = idx[r];
    if (n < 0 || n >= N) {
      flag_min(bad, r);
      op[e] = P{};
      continue;
    }
    op[e] = fp[((r / rows_per_cloud) * N + static_cast<I>(n)) * C + c];
  }
}

// The widest pack (16 bytes, or 1 channel) that divides C and both pointers' alignment.
template <typename T>
int pack_width(int64_t C, const void* a, const void* b) {
  constexpr int kWide = 16 / sizeof(T);
  const bool aligned = reinterpret_cast<uintptr_t>(a) % 16 == 0 &&
                       reinterpret_cast<uintptr_t>(b) % 16 == 0;
  return (kWide > 1 && C % kWide == 0 && aligned) ? kWide : 1;
}

// Whether 32-bit offsets cover `total` elements (with a grid's stride of headroom) and the
// `span` elements of the largest array.
inline bool fits_int32(int64_t total, int64_t span) {
  constexpr int64_t kLimit = (int64_t(1) << 31) - (int64_t(1) << 29);
  return total < kLimit && span < kLimit;
}

template <typename T, int V, typename I>
void launch_group(const T* f, const int64_t* ix, int64_t total, int64_t N, int64_t C,
                  int64_t rows_per_cloud, T* out, int64_t* bad) {
  constexpr int kThreads = 256;
  group_kernel<T, V, I><<<grid_for(total / V, kThreads), kThreads, 0, current_stream()>>>(
      f, ix, static_cast<I>(total / V), static_cast<I>(N), static_cast<I>(C / V),
      static_cast<I>(rows_per_cloud), out, bad);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <typename T, typename I>
__global__ void group_backward_kernel(const T* __restrict__ g, const int64_t* __restrict__ idx,
                                      I total, I n, I C, I rows_per_cloud, T* __restrict__ out,
                                      int64_t* bad) {
  for (I e = blockIdx.x * I(blockDim.x) + threadIdx.x; e < total;
       e += I(gridDim.x) * I(blockDim.x)) {
    const I r = e / C, c = e - r * C;
    const int64_t src = idx[r];
    if (src < 0 || src >= n) {
      flag_min(bad, r);
      continue;
    }
    atomicAdd(out + ((r / rows_per_cloud) * n + static_cast<I>(src)) * C + c, g[e]);
  }
}

Tensor group_cuda(const Tensor& features, const Tensor& idx) {
  constexpr const char* op = "group";
  check_group_args(features, idx);
  const int64_t B = features.size(0), N = features.size(1), C = features.size(2);
  const int64_t M = idx.size(1), k = idx.size(2);
  const c10::cuda::CUDAGuard guard(features.device());
  const Tensor f = features.contiguous(), ix = idx.contiguous();
  Tensor out = at::empty({B, M, k, C}, f.options());
  const int64_t total = B * M * k * C;
  if (total == 0) return out;
  DeviceFlags flags(f, 1);
  AT_DISPATCH_FLOATING_TYPES(f.scalar_type(), "group_cuda", [&] {
    using T = scalar_t;
    constexpr int kWide = 16 / sizeof(T);
    const T* fp = f.const_data_ptr<T>();
    T* op = out.data_ptr<T>();
    const int64_t* ip = ix.const_data_ptr<int64_t>();
    const bool wide = pack_width<T>(C, fp, op) == kWide;
    const bool narrow = fits_int32(total, f.numel());
    if (wide && narrow) {
      launch_group<T, kWide, int32_t>(fp, ip, total, N, C, M * k, op, flags.slot(0));
    } else if (narrow) {
      launch_group<T, 1, int32_t>(fp, ip, total, N, C, M * k, op, flags.slot(0));
    } else if (wide) {
      launch_group<T, kWide, int64_t>(fp, ip, total, N, C, M * k, op, flags.slot(0));
    } else {
      launch_group<T, 1, int64_t>(fp, ip, total, N, C, M * k, op, flags.slot(0));
    }
  });
  const int64_t bad = flags.read()[0];
  if (bad != kNoBad) {
    const int64_t n = ix.view({-1})[bad].item<int64_t>();
    TORCH_CHECK_VALUE(false, op, ": idx holds ", n, ", outside [0, N=", N, ")");
  }
  return out;
}

Tensor group_backward_cuda(const Tensor& grad, const Tensor& idx, int64_t n) {
  constexpr const char* op = "group_backward";
  check_group_backward_args(grad, idx);
  const int64_t B = grad.size(0), M = grad.size(1), k = grad.size(2), C = grad.size(3);
  const c10::cuda::CUDAGuard guard(grad.device());
  const Tensor g = grad.contiguous(), ix = idx.contiguous();
  Tensor out = at::zeros({B, n, C}, g.options());
  const int64_t total = B * M * k * C;
  if (total == 0) return out;
  DeviceFlags flags(g, 1);
  AT_DISPATCH_FLOATING_TYPES(g.scalar_type(), "group_backward_cuda", [&] {
    constexpr int kThreads = 256;
    const unsigned grid = grid_for(total, kThreads);
    if (fits_int32(total, out.numel())) {
      group_backward_kernel<scalar_t, int32_t><<<grid, kThreads, 0, current_stream()>>>(
          g.const_data_ptr<scalar_t>(), ix.const_data_ptr<int64_t>(), int32_t(total),
          int32_t(n), int32_t(C), int32_t(M * k), out.data_ptr<scalar_t>(), flags.slot(0));
    } else {
      group_backward_kernel<scalar_t, int64_t><<<grid, kThreads, 0, current_stream()>>>(
          g.const_data_ptr<scalar_t>(), ix.const_data_ptr<int64_t>(), total, n, C, M * k,
          out.data_ptr<scalar_t>(), flags.slot(0));
    }
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  const int64_t bad = flags.read()[0];
  if (bad != kNoBad) {
    const int64_t src = ix.view({-1})[bad].item<int64_t>();
    TORCH_CHECK_VALUE(false, op, ": idx holds ", src, ", outside [0, ", n, ")");
  }
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(unpwc_svdlo, CUDA, m) {
  m.impl("group", &group_cuda);
  m.impl("group_backward", &group_backward_cuda);
}

}  // namespace unpwc_svdlo
