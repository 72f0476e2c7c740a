// k nearest neighbours on CUDA and the backward of the squared distances.
//
// Forward: brute force with a register top-k per query thread (knn/knn_core.cuh); k is
// rounded up to a compile-time bucket of 4, 8, 16, 32 or 64. Larger k keeps each query's
// sorted list in its rows of the output tensors instead (global memory, insertion sort), so
// every k <= N works as on the CPU. No B x M x N matrix, no range cap. Backward: one thread
// per query sums its k terms in order (grad_query is deterministic); grad_ref is scattered
// with atomicAdd, so its float rounding may vary between runs.
#include <ATen/Dispatch.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros_like.h>
#include <torch/library.h>

#include <tuple>

#include "cuda_common.cuh"
#include "op_args.h"
#include "knn/knn_core.cuh"

namespace unpwc_svdlo {
namespace {

constexpr const char* kOp = "knn";

template <typename T, int K>
__global__ void __launch_bounds__(kKnnThreads)
    knn_kernel(const T* __restrict__ query, const T* __restrict__ ref, int64_t M, int64_t N,
               int64_t blocks_per_cloud, int k, T* __restrict__ dist, int64_t* __restrict__ idx) {
  __shared__ Point4<T> tile[kKnnTile];
  const int64_t b = blockIdx.x / blocks_per_cloud;
  const int64_t qi = (blockIdx.x % blocks_per_cloud) * int64_t(blockDim.x) + threadIdx.x;
  const bool live = qi < M;
  const T* qp = query + 3 * (b * M + (live ? qi : 0));
  TopK<T, K> top;
  top.init();
  knn_scan<T, K>(ref + 3 * N * b, N, live, qp[0], qp[1], qp[2], tile, top);
  if (!live) return;
  const int64_t o = (b * M + qi) * k;
#pragma unroll
  for (int j = 0; j < K; ++j) {
    if (j < k) {
      dist[o + j] = top.d[j];
      // A slot no candidate entered (only a non-finite distance can leave one: an unchecked
      // call on a non-finite cloud, or squared distances that overflow) gets index 0, so that
      // every index the op returns is in range.
      idx[o + j] = top.i[j] < N ? top.i[j] : 0;
    }
  }
}

// Any k: the sorted list lives in the query's output rows.
template <typename T>
__global__ void __launch_bounds__(kKnnThreads)
    knn_large_k_kernel(const T* __restrict__ query, const T* __restrict__ ref, int64_t M,
                       int64_t N, int64_t blocks_per_cloud, int64_t k, T* __restrict__ dist,
                       int64_t* __restrict__ idx) {
  __shared__ Point4<T> tile[kKnnTile];
  const int64_t b = blockIdx.x / blocks_per_cloud;
  const int64_t qi = (blockIdx.x % blocks_per_cloud) * int64_t(blockDim.x) + threadIdx.x;
  const bool live = qi < M;
  const T* qp = query + 3 * (b * M + (live ? qi : 0));
  const T qx = qp[0], qy = qp[1], qz = qp[2];
  T* d = dist + (b * M + (live ? qi : 0)) * k;
  int64_t* ix = idx + (b * M + (live ? qi : 0)) * k;
  if (live) {
    for (int64_t j = 0; j < k; ++j) {
      d[j] = dev_inf<T>();
      ix[j] = -1;
    }
  }
  const T* r = ref + 3 * N * b;
  for (int64_t base = 0; base < N; base += kKnnTile) {
    const int count = static_cast<int>(N - base < kKnnTile ? N - base : kKnnTile);
    __syncthreads();
    for (int j = threadIdx.x; j < count; j += blockDim.x) {
      const T* p = r + 3 * (base + j);
      tile[j] = {p[0], p[1], p[2], T(0)};
    }
    __syncthreads();
    if (!live) continue;
    T last = d[k - 1];
    for (int j = 0; j < count; ++j) {
      const T v = sqdist3_dev(qx, qy, qz, tile[j].x, tile[j].y, tile[j].z);
      if (!(v < last)) continue;
      int64_t p = k - 1;
      while (p > 0 && d[p - 1] > v) {
        d[p] = d[p - 1];
        ix[p] = ix[p - 1];
        --p;
      }
      d[p] = v;
      ix[p] = base + j;
      last = d[k - 1];
    }
  }
  if (live) {
    for (int64_t j = 0; j < k; ++j) ix[j] = ix[j] < 0 ? 0 : ix[j];  // as knn_kernel's empty slots
  }
}

template <typename T, int K>
void launch_knn(const Tensor& q, const Tensor& r, int64_t B, int64_t M, int64_t N, int64_t k,
                Tensor& dist, Tensor& idx) {
  const int64_t per = ceil_div(M, kKnnThreads);
  knn_kernel<T, K><<<static_cast<unsigned>(B * per), kKnnThreads, 0, current_stream()>>>(
      q.const_data_ptr<T>(), r.const_data_ptr<T>(), M, N, per, static_cast<int>(k),
      dist.data_ptr<T>(), idx.data_ptr<int64_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

std::tuple<Tensor, Tensor> knn_cuda(const Tensor& query, const Tensor& ref, int64_t k) {
  check_knn_args(query, ref, k);
  const int64_t B = query.size(0), M = query.size(1), N = ref.size(1);
  const c10::cuda::CUDAGuard guard(query.device());
  const Tensor q = query.contiguous(), r = ref.contiguous();
  Tensor dist = at::empty({B, M, k}, q.options());
  Tensor idx = at::empty({B, M, k}, q.options().dtype(at::kLong));
  if (B == 0 || M == 0) return {dist, idx};
  DeviceFlags flags(q, 2);
  AT_DISPATCH_FLOATING_TYPES(q.scalar_type(), "knn_cuda", [&] {
    using T = scalar_t;
    flags.first_nonfinite<T>(0, q, 1);
    flags.first_nonfinite<T>(1, r, 1);
    if (k <= 4) {
      launch_knn<T, 4>(q, r, B, M, N, k, dist, idx);
    } else if (k <= 8) {
      launch_knn<T, 8>(q, r, B, M, N, k, dist, idx);
    } else if (k <= 16) {
      launch_knn<T, 16>(q, r, B, M, N, k, dist, idx);
    } else if (k <= 32) {
      launch_knn<T, 32>(q, r, B, M, N, k, dist, idx);
    } else if (k <= 64) {
      launch_knn<T, 64>(q, r, B, M, N, k, dist, idx);
    } else {
      const int64_t per = ceil_div(M, kKnnThreads);
      knn_large_k_kernel<T><<<static_cast<unsigned>(B * per), kKnnThreads, 0,
                              current_stream()>>>(q.const_data_ptr<T>(), r.const_data_ptr<T>(),
                                                  M, N, per, k, dist.data_ptr<T>(),
                                                  idx.data_ptr<int64_t>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
  });
  const std::vector<int64_t> bad = flags.read();
  if (bad[0] != kNoBad) {
    TORCH_CHECK_VALUE(false, kOp, ": query has a non-finite coordinate (cloud ", bad[0] / 3 / M,
                      ", point ", bad[0] / 3 % M, ")");
  }
  if (bad[1] != kNoBad) {
    TORCH_CHECK_VALUE(false, kOp, ": ref has a non-finite coordinate (cloud ", bad[1] / 3 / N,
                      ", point ", bad[1] / 3 % N, ")");
  }
  return {dist, idx};
}

template <typename T>
__global__ void knn_backward_kernel(const T* __restrict__ g, const T* __restrict__ q,
                                    const T* __restrict__ r, const int64_t* __restrict__ idx,
                                    int64_t rows, int64_t M, int64_t N, int64_t k,
                                    T* __restrict__ gq, T* __restrict__ gr, int64_t* bad) {
  for (int64_t row = blockIdx.x * int64_t(blockDim.x) + threadIdx.x; row < rows;
       row += int64_t(gridDim.x) * blockDim.x) {
    const int64_t b = row / M;
    const T* qi = q + 3 * row;
    T acc[3] = {T(0), T(0), T(0)};
    for (int64_t j = 0; j < k; ++j) {
      const int64_t e = row * k + j;
      const int64_t n = idx[e];
      if (n < 0 || n >= N) {
        flag_min(bad, e);
        continue;
      }
      const T* rn = r + 3 * (b * N + n);
      T* grn = gr + 3 * (b * N + n);
      const T two_g = mul_rn(T(2), g[e]);
      for (int a = 0; a < 3; ++a) {
        const T v = mul_rn(two_g, sub_rn(qi[a], rn[a]));
        acc[a] = add_rn(acc[a], v);
        atomicAdd(grn + a, -v);
      }
    }
    for (int a = 0; a < 3; ++a) gq[3 * row + a] = acc[a];
  }
}

std::tuple<Tensor, Tensor> knn_backward_cuda(const Tensor& grad_dist, const Tensor& query,
                                             const Tensor& ref, const Tensor& idx) {
  constexpr const char* op = "knn_backward";
  check_knn_backward_args(grad_dist, query, ref, idx);
  const int64_t B = query.size(0), M = query.size(1), N = ref.size(1);
  const int64_t k = idx.size(2);
  const c10::cuda::CUDAGuard guard(query.device());
  const Tensor g = grad_dist.contiguous().to(query.scalar_type());
  const Tensor q = query.contiguous(), r = ref.contiguous(), ix = idx.contiguous();
  Tensor gq = at::zeros_like(q);
  Tensor gr = at::zeros_like(r);
  if (B * M * k == 0) return {gq, gr};
  DeviceFlags flags(q, 1);
  AT_DISPATCH_FLOATING_TYPES(q.scalar_type(), "knn_backward_cuda", [&] {
    constexpr int kThreads = 256;
    knn_backward_kernel<scalar_t><<<grid_for(B * M, kThreads), kThreads, 0, current_stream()>>>(
        g.const_data_ptr<scalar_t>(), q.const_data_ptr<scalar_t>(), r.const_data_ptr<scalar_t>(),
        ix.const_data_ptr<int64_t>(), B * M, M, N, k, gq.data_ptr<scalar_t>(),
        gr.data_ptr<scalar_t>(), flags.slot(0));
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  const int64_t bad = flags.read()[0];
  if (bad != kNoBad) {
    const int64_t n = ix.view({-1})[bad].item<int64_t>();
    TORCH_CHECK_VALUE(false, op, ": idx holds ", n, ", outside [0, ", N, ")");
  }
  return {gq, gr};
}

}  // namespace

TORCH_LIBRARY_IMPL(unpwc_svdlo, CUDA, m) {
  m.impl("knn", &knn_cuda);
  m.impl("knn_backward", &knn_backward_cuda);
}

}  // namespace unpwc_svdlo
