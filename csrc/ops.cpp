// Every op's schema, in one place (namespace torch.ops.unpwc_svdlo), and the Python module
// `unpwc_svdlo._C`. Kernels register per backend in csrc/<op>/<op>_{cpu.cpp,cuda.cu}; the
// fake (meta) kernels and autograd formulas are registered in Python
// (src/unpwc_svdlo/ops/_registrations.py) so that torch.compile can trace every op.
#include <pybind11/pybind11.h>
#include <torch/library.h>

#include <nanoflann.hpp>
#include "common.h"
#include "cpu_pool.h"
#include "variants.h"

TORCH_LIBRARY(unpwc_svdlo, m) {
  // points (B, N, 3) -> idx (B, m) int64, starting at point 0, ties to the lowest index.
  m.def("farthest_point_sample(Tensor points, int m) -> Tensor");
  // query (B, M, 3), ref (B, N, 3) -> sq_dist (B, M, k) ascending, idx (B, M, k) int64.
  m.def("knn(Tensor query, Tensor ref, int k) -> (Tensor, Tensor)");
  m.def("knn_backward(Tensor grad_dist, Tensor query, Tensor ref, Tensor idx) -> (Tensor, Tensor)");
  // features (B, N, C), idx (B, M, k) -> (B, M, k, C).
  m.def("group(Tensor features, Tensor idx) -> Tensor");
  m.def("group_backward(Tensor grad, Tensor idx, SymInt n) -> Tensor");
  // points (N, C>=3) -> centres (V, C), counts (V,) int64, inverse (N,) int64.
  m.def("voxel_mean(Tensor points, float voxel_size) -> (Tensor, Tensor, Tensor)");
  // points (N, C>=3), drop -> the xyz (N - drop, 3) of the rows left after dropping the
  // `drop` lowest by z (stable: ties drop the lower index first). CPU only: the
  // preprocessing's U-drop (data/preprocess.py uses torch ops on other devices).
  m.def("drop_lowest(Tensor points, int drop) -> Tensor");
  // The radius index's search (csrc/radius/radius_core.h; registration.RadiusIndex):
  // query (N, 3), the index's points (M, 3) sorted by cell key, keys (M,) ascending, order
  // (M,) their original indices, origin (3,), dims (3,) -> sq_dist (N,) (+inf: none
  // closer than radius), idx (N,) int64 (0 where none).
  m.def(
      "radius_nearest(Tensor query, Tensor points, Tensor keys, Tensor order, Tensor origin, "
      "Tensor dims, float radius) -> (Tensor, Tensor)");
  // points (B, N, 3) -> unit normals (B, N, 3) oriented toward the origin.
  m.def("estimate_normals(Tensor points, int k) -> Tensor");
  // The same for the rows idx (B, M) only -> (B, M, 3): estimate_normals(points)[b, idx[b]].
  // CPU kernel; other devices index the full result (ops.estimate_normals_at).
  m.def("estimate_normals_at(Tensor points, Tensor idx, int k) -> Tensor");
  // src, tgt, normals (B, N, 3), weights (B, N)? -> x (B, 6), eigvals (B, 6) ascending,
  // normal_eqs (B, 27) float64: the upper triangle of A^T W A and A^T W b, for the backward.
  m.def(
      "p2pl_solve(Tensor src, Tensor tgt, Tensor normals, Tensor? weights, float? rtol) "
      "-> (Tensor, Tensor, Tensor)");
  m.def(
      "p2pl_solve_backward(Tensor grad_x, Tensor src, Tensor tgt, Tensor normals, "
      "Tensor? weights, Tensor normal_eqs, float? rtol) -> (Tensor, Tensor, Tensor, Tensor?)");
}

namespace {

pybind11::dict build_info() {
  pybind11::dict info;
#ifdef UNPWC_WITH_CUDA
  info["cuda"] = true;
  info["cuda_version"] = UNPWC_CUDA_VERSION;
  info["cuda_archs"] = UNPWC_CUDA_ARCHS;
#else
  info["cuda"] = false;
  info["cuda_version"] = pybind11::none();
  info["cuda_archs"] = "";
#endif
  info["torch_version"] = UNPWC_TORCH_VERSION;
  info["nanoflann_version"] = NANOFLANN_VERSION;
#if defined(__clang__)
  info["compiler"] = "clang " __clang_version__;
#elif defined(__GNUC__)
  info["compiler"] = "gcc " __VERSION__;
#else
  info["compiler"] = "unknown";
#endif
  return info;
}

}  // namespace

PYBIND11_MODULE(_C, m) {
  m.doc() = "unpwc_svdlo compiled kernels (private: use unpwc_svdlo.ops)";
  m.def("build_info", &build_info, "What this extension was compiled with.");
  m.def("_cpu_pool_bytes", &unpwc_svdlo::pooled_cached_bytes,
        "Bytes the CPU output-block cache holds now (cpu_pool.h; for the tests).");
  m.def("_set_variant", &unpwc_svdlo::set_variant, pybind11::arg("op"), pybind11::arg("name"),
        "Name the kernel variant an op runs (variants.h; for the tests and benchmarks).");
  m.def("_variant", &unpwc_svdlo::variant_named, pybind11::arg("op"),
        "The kernel variant named for an op (auto: the op's own choice; variants.h).");
  m.def("_data_checks", &unpwc_svdlo::data_checks,
        "Whether this thread's CUDA kernels check their inputs' values (common.h).");
  m.def("_set_data_checks", &unpwc_svdlo::set_data_checks, pybind11::arg("on"),
        "Turn this thread's CUDA data checks on or off (use unpwc_svdlo.ops.unchecked()).");
}
