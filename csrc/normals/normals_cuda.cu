// Normal estimation on CUDA: the knn kernel's register top-k (knn/knn_core.cuh) fused with
// the plane fit, one thread per point. The k nearest neighbours (the point itself included)
// are found among the point's own cloud, their mean-centred covariance is accumulated in
// double in ascending-distance order (as the CPU twin), and smallest_eigvec3 (eig3.h, the
// same host/device code as the CPU) gives the normal, flipped so that n . p <= 0. k above 64
// takes the knn op's large-k kernel into a scratch buffer, then the same fit.
#include <ATen/Dispatch.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/empty_like.h>
#include <torch/library.h>

#include "cuda_common.cuh"
#include "op_args.h"
#include "knn/knn_core.cuh"
#include "normals/plane_fit.h"

namespace unpwc_svdlo {
namespace {

constexpr const char* kOp = "estimate_normals";

template <typename T, int K>
__global__ void __launch_bounds__(kKnnThreads)
    normals_kernel(const T* __restrict__ points, int64_t N, int64_t blocks_per_cloud, int k,
                   T* __restrict__ out) {
  __shared__ Point4<T> tile[kKnnTile];
  const int64_t b = blockIdx.x / blocks_per_cloud;
  const int64_t i = (blockIdx.x % blocks_per_cloud) * int64_t(blockDim.x) + threadIdx.x;
  const bool live = i < N;
  const T* cloud = points + 3 * N * b;
  const T* p = cloud + 3 * (live ? i : 0);
  TopK<T, K> top;
  top.init();
  knn_scan<T, K>(cloud, N, live, p[0], p[1], p[2], tile, top);
  if (!live) return;
  // The list is indexed with compile-time positions only (it stays in registers).
  // A non-finite cloud (reported after the kernel) can leave slots unfilled: use the point.
  uint32_t nb[K];
#pragma unroll
  for (int j = 0; j < K; ++j) nb[j] = top.i[j] < N ? top.i[j] : static_cast<uint32_t>(i);
  double mean[3] = {0.0, 0.0, 0.0};
#pragma unroll
  for (int j = 0; j < K; ++j) {
    if (j < k) {
      const T* q = cloud + 3 * static_cast<int64_t>(nb[j]);
      for (int a = 0; a < 3; ++a) mean[a] += static_cast<double>(q[a]);
    }
  }
  for (int a = 0; a < 3; ++a) mean[a] /= static_cast<double>(k);
  double cov[3][3] = {{0.0, 0.0, 0.0}, {0.0, 0.0, 0.0}, {0.0, 0.0, 0.0}};
#pragma unroll
  for (int j = 0; j < K; ++j) {
    if (j < k) {
      const T* q = cloud + 3 * static_cast<int64_t>(nb[j]);
      double d[3];
      for (int a = 0; a < 3; ++a) d[a] = static_cast<double>(q[a]) - mean[a];
      for (int a = 0; a < 3; ++a)
        for (int c = a; c < 3; ++c) cov[a][c] += d[a] * d[c];
    }
  }
  normal_from_covariance(cov, p, out + 3 * (b * N + i));
}

// k > 64: neighbours from a (B, N, k) index buffer.
template <typename T>
__global__ void normals_from_idx_kernel(const T* __restrict__ points, const int64_t* __restrict__ idx,
                                        int64_t B, int64_t N, int64_t k, T* __restrict__ out) {
  for (int64_t r = blockIdx.x * int64_t(blockDim.x) + threadIdx.x; r < B * N;
       r += int64_t(gridDim.x) * blockDim.x) {
    const T* cloud = points + 3 * N * (r / N);
    const int64_t* nb = idx + r * k;
    fit_normal(cloud, k, [nb](int64_t j) { return nb[j]; }, points + 3 * r, out + 3 * r);
  }
}

template <typename T, int K>
void launch_normals(const Tensor& pts, int64_t B, int64_t N, int64_t k, Tensor& out) {
  const int64_t per = ceil_div(N, kKnnThreads);
  normals_kernel<T, K><<<static_cast<unsigned>(B * per), kKnnThreads, 0, current_stream()>>>(
      pts.const_data_ptr<T>(), N, per, static_cast<int>(k), out.data_ptr<T>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

Tensor estimate_normals_cuda(const Tensor& points, int64_t k) {
  check_normals_args(points, k);
  const int64_t B = points.size(0), N = points.size(1);
  const c10::cuda::CUDAGuard guard(points.device());
  const Tensor pts = points.contiguous();
  Tensor normals = at::empty_like(pts);
  if (B == 0) return normals;
  DeviceFlags flags(pts, 1);
  const auto raise_if_bad = [&] {
    const int64_t bad = flags.read()[0];
    if (bad != kNoBad) {
      TORCH_CHECK_VALUE(false, kOp, ": points has a non-finite coordinate (cloud ", bad / 3 / N,
                        ", point ", bad / 3 % N, ")");
    }
  };
  AT_DISPATCH_FLOATING_TYPES(pts.scalar_type(), "estimate_normals_cuda", [&] {
    using T = scalar_t;
    flags.first_nonfinite<T>(0, pts, 1);
    if (k <= 4) {
      launch_normals<T, 4>(pts, B, N, k, normals);
    } else if (k <= 8) {
      launch_normals<T, 8>(pts, B, N, k, normals);
    } else if (k <= 16) {
      launch_normals<T, 16>(pts, B, N, k, normals);
    } else if (k <= 32) {
      launch_normals<T, 32>(pts, B, N, k, normals);
    } else if (k <= 64) {
      launch_normals<T, 64>(pts, B, N, k, normals);
    } else {
      raise_if_bad();  // before knn, which would raise under its own name
      // The knn op's large-k path (dispatcher call: same device, same stream).
      static auto knn = c10::Dispatcher::singleton()
                            .findSchemaOrThrow("unpwc_svdlo::knn", "")
                            .typed<std::tuple<Tensor, Tensor>(const Tensor&, const Tensor&,
                                                              int64_t)>();
      const Tensor idx = std::get<1>(knn.call(pts, pts, k));
      constexpr int kThreads = 128;
      normals_from_idx_kernel<T><<<grid_for(B * N, kThreads), kThreads, 0, current_stream()>>>(
          pts.const_data_ptr<T>(), idx.const_data_ptr<int64_t>(), B, N, k,
          normals.data_ptr<T>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
  });
  raise_if_bad();
  return normals;
}

}  // namespace

TORCH_LIBRARY_IMPL(unpwc_svdlo, CUDA, m) { m.impl("estimate_normals", &estimate_normals_cuda); }

}  // namespace unpwc_svdlo
