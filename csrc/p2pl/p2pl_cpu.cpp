// Batched linearised point-to-plane solve on the CPU and its backward.
//
// Forward: one pass over the rows accumulates A^T W A (21 entries) and A^T W b (6) per
// system in double, in fixed chunks of rows reduced in a fixed order (deterministic for any
// thread count); then a 6x6 Jacobi eigen-decomposition and the pseudo-inverse solve that
// drops eigenvalues under rtol * the largest. Backward: the truncated-inverse derivative per
// system, then one pass over the rows.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/empty_like.h>
#include <torch/library.h>

#include <optional>
#include <tuple>
#include <vector>

#include "common.h"
#include "cpu_pool.h"
#include "op_args.h"
#include "p2pl/eigh6.h"
#include "p2pl/p2pl_math.h"
#include "p2pl/p2pl_rows_cpu.h"

namespace unpwc_svdlo {
namespace {

constexpr const char* kOp = "p2pl_solve";
constexpr int64_t kChunk = 2048;  // rows per partial sum

// Unpack the accumulated sums of one system into H (6x6) and g.
inline void unpack(const double* acc, double h[6][6], double* g) {
  for (int i = 0; i < 6; ++i)
    for (int j = i; j < 6; ++j) h[i][j] = h[j][i] = acc[tri_index(i, j)];
  for (int i = 0; i < 6; ++i) g[i] = acc[21 + i];
}

template <typename T>
void p2pl_forward_impl(const Tensor& src, const Tensor& tgt, const Tensor& nrm, const Tensor* wt,
                       double rtol, Tensor& x, Tensor& eigvals, Tensor& normal_eqs) {
  const int64_t B = src.size(0), N = src.size(1);
  const int64_t chunks = (N + kChunk - 1) / kChunk;
  const T* s = src.const_data_ptr<T>();
  const T* t = tgt.const_data_ptr<T>();
  const T* n = nrm.const_data_ptr<T>();
  const T* w = wt == nullptr ? nullptr : wt->const_data_ptr<T>();
  if (w != nullptr) {
    for (int64_t i = 0; i < B * N; ++i) {
      TORCH_CHECK_VALUE(w[i] >= T(0), kOp, ": weights must be non-negative and finite, got ",
                        w[i], " (system ", i / N, ", row ", i % N, ")");
    }
  }
  std::vector<double> partial(static_cast<size_t>(B * chunks * kAcc), 0.0);
  at::parallel_for(0, B * chunks, 1, [&](int64_t c0, int64_t c1) {
    for (int64_t c = c0; c < c1; ++c) {
      const int64_t b = c / chunks, r0 = b * N + (c % chunks) * kChunk;
      const int64_t r1 = std::min(r0 + kChunk, (b + 1) * N);
      p2pl_accumulate_rows(s, t, n, w, r0, r1, partial.data() + c * kAcc);
    }
  });
  T* xp = x.data_ptr<T>();
  T* ep = eigvals.data_ptr<T>();
  double* ne = normal_eqs.data_ptr<double>();
  // Per system (parallel): reduce the chunks in order, check, eigen-decompose, solve.
  std::vector<int64_t> bad(B, 0);
  at::parallel_for(0, B, 8, [&](int64_t b0, int64_t b1) {
    for (int64_t b = b0; b < b1; ++b) {
      double* acc = ne + b * kAcc;
      for (int e = 0; e < kAcc; ++e) acc[e] = 0.0;
      for (int64_t c = 0; c < chunks; ++c)
        for (int e = 0; e < kAcc; ++e) acc[e] += partial[(b * chunks + c) * kAcc + e];
      for (int e = 0; e < kAcc; ++e) bad[b] |= !std::isfinite(acc[e]);
      double h[6][6], g[6], wv[6], v[6][6], xs[6];
      unpack(acc, h, g);
      eigh6(h, wv, v);
      pinv_solve6(wv, v, g, rtol, xs);
      for (int i = 0; i < 6; ++i) {
        xp[b * 6 + i] = static_cast<T>(xs[i]);
        ep[b * 6 + i] = static_cast<T>(wv[i]);
      }
    }
  });
  for (int64_t b = 0; b < B; ++b) {
    TORCH_CHECK_VALUE(!bad[b], kOp, ": system ", b,
                      " has non-finite values in src, tgt, normals or weights");
  }
}

std::tuple<Tensor, Tensor, Tensor> p2pl_solve_cpu(const Tensor& src, const Tensor& tgt,
                                                  const Tensor& normals,
                                                  const std::optional<Tensor>& weights,
                                                  std::optional<double> rtol) {
  check_p2pl_args(src, tgt, normals, weights, kOp);
  TORCH_CHECK_VALUE(src.size(1) >= 1, kOp, ": each system needs at least one row (N >= 1)");
  const double tol = resolve_p2pl_rtol(rtol, src.scalar_type());
  const int64_t B = src.size(0);
  const Tensor s = src.contiguous(), t = tgt.contiguous(), n = normals.contiguous();
  Tensor w;
  if (weights.has_value()) w = weights->contiguous();
  Tensor x = at::empty({B, 6}, s.options());
  Tensor eigvals = at::empty({B, 6}, s.options());
  Tensor normal_eqs = at::empty({B, kAcc}, s.options().dtype(at::kDouble));
  AT_DISPATCH_FLOATING_TYPES(s.scalar_type(), "p2pl_solve_cpu", [&] {
    p2pl_forward_impl<scalar_t>(s, t, n, weights.has_value() ? &w : nullptr, tol, x, eigvals,
                                normal_eqs);
  });
  return {x, eigvals, normal_eqs};
}

template <typename T>
void p2pl_backward_impl(const Tensor& gx, const Tensor& src, const Tensor& tgt, const Tensor& nrm,
                        const Tensor* wt, const Tensor& normal_eqs, double rtol, Tensor& gs,
                        Tensor& gt, Tensor& gn, Tensor* gw) {
  const int64_t B = src.size(0), N = src.size(1);
  const T* s = src.const_data_ptr<T>();
  const T* t = tgt.const_data_ptr<T>();
  const T* n = nrm.const_data_ptr<T>();
  const T* w = wt == nullptr ? nullptr : wt->const_data_ptr<T>();
  const int64_t chunks = (N + kChunk - 1) / kChunk;
  const T* gxp = gx.const_data_ptr<T>();
  const double* ne = normal_eqs.const_data_ptr<double>();
  // Per system: the same eigen-decomposition as the forward (from the saved sums), then the
  // truncated-inverse derivative m = Hbar + Hbar^T and gbar.
  std::vector<double> mats(static_cast<size_t>(B) * 36), gbars(static_cast<size_t>(B) * 6);
  at::parallel_for(0, B, 8, [&](int64_t b0, int64_t b1) {
    for (int64_t b = b0; b < b1; ++b) {
      double h[6][6], g[6], wv[6], v[6][6], xbar[6], m[6][6];
      unpack(ne + b * kAcc, h, g);
      eigh6(h, wv, v);
      for (int i = 0; i < 6; ++i) xbar[i] = gxp[b * 6 + i];
      pinv_solve6_backward(wv, v, g, xbar, rtol, gbars.data() + b * 6, m);
      for (int i = 0; i < 6; ++i)
        for (int j = 0; j < 6; ++j) mats[b * 36 + i * 6 + j] = m[i][j];
    }
  });
  T* gsp = gs.data_ptr<T>();
  T* gtp = gt.data_ptr<T>();
  T* gnp = gn.data_ptr<T>();
  T* gwp = gw == nullptr ? nullptr : gw->data_ptr<T>();
  at::parallel_for(0, B * chunks, 1, [&](int64_t c0, int64_t c1) {
    for (int64_t c = c0; c < c1; ++c) {
      const int64_t b = c / chunks, r0 = b * N + (c % chunks) * kChunk;
      const int64_t r1 = std::min(r0 + kChunk, (b + 1) * N);
      p2pl_backward_rows(s, t, n, w, mats.data() + b * 36, gbars.data() + b * 6, r0, r1, gsp, gtp,
                         gnp, gwp);
    }
  });
}

std::tuple<Tensor, Tensor, Tensor, std::optional<Tensor>> p2pl_solve_backward_cpu(
    const Tensor& grad_x, const Tensor& src, const Tensor& tgt, const Tensor& normals,
    const std::optional<Tensor>& weights, const Tensor& normal_eqs, std::optional<double> rtol) {
  check_p2pl_backward_args(grad_x, src, tgt, normals, weights, normal_eqs);
  const double tol = resolve_p2pl_rtol(rtol, src.scalar_type());
  const Tensor s = src.contiguous(), t = tgt.contiguous(), n = normals.contiguous();
  const Tensor gx = grad_x.contiguous().to(s.scalar_type());
  const Tensor ne = normal_eqs.contiguous();
  Tensor w, gw;
  if (weights.has_value()) {
    w = weights->contiguous();
    gw = at::empty_like(w);
  }
  // From the block cache: fresh pages for three (B, N, 3) gradients cost more than the row
  // pass when glibc has returned the last call's memory to the kernel (cpu_pool.h).
  Tensor gs = pooled_empty(s.sizes(), s.options()), gt = pooled_empty(t.sizes(), t.options()),
         gn = pooled_empty(n.sizes(), n.options());
  AT_DISPATCH_FLOATING_TYPES(s.scalar_type(), "p2pl_solve_backward_cpu", [&] {
    p2pl_backward_impl<scalar_t>(gx, s, t, n, weights.has_value() ? &w : nullptr, ne, tol, gs, gt,
                                 gn, weights.has_value() ? &gw : nullptr);
  });
  std::optional<Tensor> gw_out;
  if (weights.has_value()) gw_out = gw;
  return {gs, gt, gn, gw_out};
}

}  // namespace

TORCH_LIBRARY_IMPL(unpwc_svdlo, CPU, m) {
  m.impl("p2pl_solve", &p2pl_solve_cpu);
  m.impl("p2pl_solve_backward", &p2pl_solve_backward_cpu);
}

}  // namespace unpwc_svdlo
