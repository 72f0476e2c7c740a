// The argument contract of every op, checked identically by its CPU and CUDA kernels (host
// code; data-dependent checks stay in the kernels). ValueError / TypeError as in common.h.
#pragma once

#include <optional>

#include "common.h"

namespace unpwc_svdlo {

inline void check_fps_args(const Tensor& points, int64_t m) {
  constexpr const char* op = "farthest_point_sample";
  check_points(points, op, "points");
  const int64_t N = points.size(1);
  TORCH_CHECK_VALUE(N >= 1, op, ": points must hold at least one point per cloud");
  TORCH_CHECK_VALUE(m >= 1 && m <= N, op, ": m must be in [1, N=", N, "], got ", m);
}

inline void check_knn_args(const Tensor& query, const Tensor& ref, int64_t k) {
  constexpr const char* op = "knn";
  check_points(query, op, "query");
  check_points(ref, op, "ref");
  check_same_device(query, ref, op, "query", "ref");
  check_same_dtype(query, ref, op, "query", "ref");
  const int64_t B = query.size(0), N = ref.size(1);
  TORCH_CHECK_VALUE(ref.size(0) == B, op, ": query and ref batch sizes differ (", B, " vs ",
                    ref.size(0), ")");
  TORCH_CHECK_VALUE(N >= 1, op, ": ref must hold at least one point per cloud");
  TORCH_CHECK_VALUE(k >= 1 && k <= N, op, ": k must be in [1, N=", N, "], got ", k);
  TORCH_CHECK_VALUE(N < (int64_t(1) << 32), op, ": ref clouds are limited to 2^32 points");
}

inline void check_knn_backward_args(const Tensor& grad_dist, const Tensor& query,
                                    const Tensor& ref, const Tensor& idx) {
  constexpr const char* op = "knn_backward";
  check_points(query, op, "query");
  check_points(ref, op, "ref");
  check_index(idx, op, "idx");
  check_same_device(query, ref, op, "query", "ref");
  check_same_device(query, idx, op, "query", "idx");
  check_same_device(query, grad_dist, op, "query", "grad_dist");
  TORCH_CHECK_VALUE(idx.dim() == 3 && idx.size(0) == query.size(0) &&
                        idx.size(1) == query.size(1),
                    op, ": idx must have shape (B, M, k) matching query, got ", idx.sizes());
  TORCH_CHECK_VALUE(grad_dist.sizes() == idx.sizes(), op, ": grad_dist shape ",
                    grad_dist.sizes(), " does not match idx ", idx.sizes());
}

inline void check_group_args(const Tensor& features, const Tensor& idx) {
  constexpr const char* op = "group";
  check_float(features, op, "features");
  check_index(idx, op, "idx");
  check_same_device(features, idx, op, "features", "idx");
  TORCH_CHECK_VALUE(features.dim() == 3, op, ": features must have shape (B, N, C), got ",
                    features.sizes());
  TORCH_CHECK_VALUE(idx.dim() == 3 && idx.size(0) == features.size(0), op,
                    ": idx must have shape (B, M, k) with the batch size of features, got ",
                    idx.sizes());
}

inline void check_group_backward_args(const Tensor& grad, const Tensor& idx) {
  constexpr const char* op = "group_backward";
  check_index(idx, op, "idx");
  TORCH_CHECK_VALUE(grad.dim() == 4 && idx.dim() == 3 && grad.size(0) == idx.size(0) &&
                        grad.size(1) == idx.size(1) && grad.size(2) == idx.size(2),
                    op, ": grad must have shape (B, M, k, C) matching idx, got ", grad.sizes());
  check_float(grad, op, "grad");
  check_same_device(grad, idx, op, "grad", "idx");
}

// The radius index's search: query (N, 3), points (M >= 1, 3) of one float dtype and device
// with keys, order (M,) int64, origin (3,) of the points' dtype and dims (3,) int64.
inline void check_radius_args(const Tensor& query, const Tensor& points, const Tensor& keys,
                              const Tensor& order, const Tensor& origin, const Tensor& dims,
                              double radius) {
  constexpr const char* op = "radius_nearest";
  check_float(query, op, "query");
  check_same_dtype(query, points, op, "query", "points");
  check_same_dtype(query, origin, op, "query", "origin");
  check_index(keys, op, "keys");
  check_index(order, op, "order");
  check_index(dims, op, "dims");
  const Tensor* ts[] = {&points, &keys, &order, &origin, &dims};
  const char* names[] = {"points", "keys", "order", "origin", "dims"};
  for (int i = 0; i < 5; ++i) check_same_device(query, *ts[i], op, "query", names[i]);
  TORCH_CHECK_VALUE(query.dim() == 2 && query.size(1) == 3, op,
                    ": query must have shape (N, 3), got ", query.sizes());
  TORCH_CHECK_VALUE(points.dim() == 2 && points.size(1) == 3 && points.size(0) >= 1, op,
                    ": points must have shape (M, 3) with M >= 1, got ", points.sizes());
  const int64_t M = points.size(0);
  TORCH_CHECK_VALUE(keys.dim() == 1 && keys.size(0) == M && order.dim() == 1 &&
                        order.size(0) == M, op, ": keys and order must have shape (M,) = (", M,
                    ",), got ", keys.sizes(), " and ", order.sizes());
  TORCH_CHECK_VALUE(origin.dim() == 1 && origin.size(0) == 3 && dims.dim() == 1 &&
                        dims.size(0) == 3, op, ": origin and dims must have shape (3,), got ",
                    origin.sizes(), " and ", dims.sizes());
  TORCH_CHECK_VALUE(std::isfinite(radius) && radius > 0, op,
                    ": radius must be a positive finite number, got ", radius);
}

inline void check_voxel_args(const Tensor& points, double voxel_size) {
  constexpr const char* op = "voxel_mean";
  check_float(points, op, "points");
  TORCH_CHECK_VALUE(points.dim() == 2 && points.size(1) >= 3, op,
                    ": points must have shape (N, C) with C >= 3, got ", points.sizes());
  TORCH_CHECK_VALUE(points.size(0) >= 1, op, ": points is empty");
  TORCH_CHECK_VALUE(points.size(0) < (int64_t(1) << 32), op, ": at most 2^32 points");
  TORCH_CHECK_VALUE(std::isfinite(voxel_size) && voxel_size > 0, op,
                    ": voxel_size must be a positive finite number, got ", voxel_size);
}

inline void check_normals_args(const Tensor& points, int64_t k) {
  constexpr const char* op = "estimate_normals";
  check_points(points, op, "points");
  const int64_t N = points.size(1);
  TORCH_CHECK_VALUE(N >= 1, op, ": points must hold at least one point per cloud");
  TORCH_CHECK_VALUE(k >= 3 && k <= N, op, ": k must be in [3, N=", N,
                    "] (a plane needs 3 points), got ", k);
  TORCH_CHECK_VALUE(N < (int64_t(1) << 32), op, ": clouds are limited to 2^32 points");
}

// Default eigenvalue threshold of p2pl_solve: A^T A formed from inputs of relative precision
// eps carries errors of about eps * lambda_max, so smaller eigenvalues are noise.
inline double resolve_p2pl_rtol(std::optional<double> rtol, at::ScalarType dtype) {
  if (rtol.has_value()) {
    TORCH_CHECK_VALUE(std::isfinite(*rtol) && *rtol >= 0.0 && *rtol < 1.0,
                      "p2pl_solve: rtol must be in [0, 1), got ", *rtol);
    return *rtol;
  }
  return dtype == at::kDouble ? 1e-12 : 1e-6;
}

inline void check_p2pl_args(const Tensor& src, const Tensor& tgt, const Tensor& normals,
                            const std::optional<Tensor>& weights, const char* op) {
  check_points(src, op, "src");
  check_points(tgt, op, "tgt");
  check_points(normals, op, "normals");
  TORCH_CHECK_VALUE(tgt.sizes() == src.sizes() && normals.sizes() == src.sizes(), op,
                    ": src, tgt and normals must have the same shape (B, N, 3), got ",
                    src.sizes(), ", ", tgt.sizes(), " and ", normals.sizes());
  check_same_dtype(src, tgt, op, "src", "tgt");
  check_same_dtype(src, normals, op, "src", "normals");
  check_same_device(src, tgt, op, "src", "tgt");
  check_same_device(src, normals, op, "src", "normals");
  if (weights.has_value()) {
    check_float(*weights, op, "weights");
    check_same_dtype(src, *weights, op, "src", "weights");
    check_same_device(src, *weights, op, "src", "weights");
    TORCH_CHECK_VALUE(weights->dim() == 2 && weights->size(0) == src.size(0) &&
                          weights->size(1) == src.size(1),
                      op, ": weights must have shape (B, N) = (", src.size(0), ", ",
                      src.size(1), "), got ", weights->sizes());
  }
}

inline void check_p2pl_backward_args(const Tensor& grad_x, const Tensor& src,
                                     const Tensor& tgt, const Tensor& normals,
                                     const std::optional<Tensor>& weights,
                                     const Tensor& normal_eqs) {
  constexpr const char* op = "p2pl_solve_backward";
  check_p2pl_args(src, tgt, normals, weights, op);
  const int64_t B = src.size(0);
  TORCH_CHECK_VALUE(grad_x.dim() == 2 && grad_x.size(0) == B && grad_x.size(1) == 6, op,
                    ": grad_x must have shape (B, 6), got ", grad_x.sizes());
  TORCH_CHECK_VALUE(normal_eqs.dim() == 2 && normal_eqs.size(0) == B &&
                        normal_eqs.size(1) == 27 && normal_eqs.scalar_type() == at::kDouble,
                    op, ": normal_eqs must be float64 of shape (B, 27), got ",
                    normal_eqs.sizes());
  check_same_device(src, grad_x, op, "src", "grad_x");
  check_same_device(src, normal_eqs, op, "src", "normal_eqs");
}

}  // namespace unpwc_svdlo
