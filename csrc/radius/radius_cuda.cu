// The radius index's search on CUDA (radius_core.h): one thread a query, no host
// synchronisation (the index's arrays come from torch ops on the device), so that the hybrid
// mode's ICP iterations queue without waiting.
#include <ATen/Dispatch.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <tuple>

#include "cuda_common.cuh"
#include "op_args.h"
#include "radius/radius_core.h"

namespace unpwc_svdlo {
namespace {

constexpr int kThreads = 128;

template <typename T>
__global__ void radius_kernel(const T* __restrict__ q, int64_t N, const T* __restrict__ pts,
                              const int64_t* __restrict__ keys,
                              const int64_t* __restrict__ order, int64_t M,
                              const T* __restrict__ origin, const int64_t* __restrict__ dims,
                              T inv, T r2, T* __restrict__ dout, int64_t* __restrict__ iout) {
  for (int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x; i < N;
       i += static_cast<int64_t>(blockDim.x) * gridDim.x) {
    const T qi[3] = {q[3 * i], q[3 * i + 1], q[3 * i + 2]};
    RadiusBest<T> best{dev_inf<T>(), 0};
    radius_search(qi, pts, keys, order, M, origin, dims, inv, r2, best);
    dout[i] = best.d2;
    iout[i] = best.idx;
  }
}

std::tuple<Tensor, Tensor> radius_nearest_cuda(const Tensor& query, const Tensor& points,
                                               const Tensor& keys, const Tensor& order,
                                               const Tensor& origin, const Tensor& dims,
                                               double radius) {
  check_radius_args(query, points, keys, order, origin, dims, radius);
  const c10::cuda::CUDAGuard guard(query.device());
  const Tensor q = query.contiguous(), p = points.contiguous(), k = keys.contiguous(),
               o = order.contiguous(), org = origin.contiguous(), dm = dims.contiguous();
  const int64_t N = q.size(0), M = p.size(0);
  Tensor dist = at::empty({N}, q.options());
  Tensor idx = at::empty({N}, q.options().dtype(at::kLong));
  if (N == 0) return {dist, idx};
  AT_DISPATCH_FLOATING_TYPES(q.scalar_type(), "radius_nearest_cuda", [&] {
    using T = scalar_t;
    radius_kernel<T><<<grid_for(N, kThreads), kThreads, 0, current_stream()>>>(
        q.const_data_ptr<T>(), N, p.const_data_ptr<T>(), k.const_data_ptr<int64_t>(),
        o.const_data_ptr<int64_t>(), M, org.const_data_ptr<T>(), dm.const_data_ptr<int64_t>(),
        static_cast<T>(1.0 / radius), static_cast<T>(radius * radius), dist.data_ptr<T>(),
        idx.data_ptr<int64_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {dist, idx};
}

}  // namespace

TORCH_LIBRARY_IMPL(unpwc_svdlo, CUDA, m) { m.impl("radius_nearest", &radius_nearest_cuda); }

}  // namespace unpwc_svdlo
