// The radius index's search on the CPU (radius_core.h): one query at a time, in parallel
// over the queries.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <limits>
#include <tuple>

#include "common.h"
#include "op_args.h"
#include "radius/radius_core.h"

namespace unpwc_svdlo {
namespace {

std::tuple<Tensor, Tensor> radius_nearest_cpu(const Tensor& query, const Tensor& points,
                                              const Tensor& keys, const Tensor& order,
                                              const Tensor& origin, const Tensor& dims,
                                              double radius) {
  check_radius_args(query, points, keys, order, origin, dims, radius);
  const Tensor q = query.contiguous(), p = points.contiguous(), k = keys.contiguous(),
               o = order.contiguous(), org = origin.contiguous(), dm = dims.contiguous();
  const int64_t N = q.size(0), M = p.size(0);
  Tensor dist = at::empty({N}, q.options());
  Tensor idx = at::empty({N}, q.options().dtype(at::kLong));
  AT_DISPATCH_FLOATING_TYPES(q.scalar_type(), "radius_nearest_cpu", [&] {
    using T = scalar_t;
    const T* qp = q.const_data_ptr<T>();
    const T* pp = p.const_data_ptr<T>();
    const T* op = org.const_data_ptr<T>();
    const int64_t* kp = k.const_data_ptr<int64_t>();
    const int64_t* ordp = o.const_data_ptr<int64_t>();
    const int64_t* dp = dm.const_data_ptr<int64_t>();
    const T inv = static_cast<T>(1.0 / radius);
    const T r2 = static_cast<T>(radius * radius);
    T* dout = dist.data_ptr<T>();
    int64_t* iout = idx.data_ptr<int64_t>();
    at::parallel_for(0, N, 512, [&](int64_t a, int64_t b) {
      for (int64_t i = a; i < b; ++i) {
        RadiusBest<T> best{std::numeric_limits<T>::infinity(), 0};
        radius_search(qp + 3 * i, pp, kp, ordp, M, op, dp, inv, r2, best);
        dout[i] = best.d2;
        iout[i] = best.idx;
      }
    });
  });
  return {dist, idx};
}

}  // namespace

TORCH_LIBRARY_IMPL(unpwc_svdlo, CPU, m) { m.impl("radius_nearest", &radius_nearest_cpu); }

}  // namespace unpwc_svdlo
