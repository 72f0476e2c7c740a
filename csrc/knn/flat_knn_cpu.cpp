// The flat-leaf exact knn of flat_knn.h: the build, and the query compiled for AVX-512 and
// for AVX2 (GCC/Clang vector extensions inside functions with a target attribute, picked at
// run time). Every variant computes the same function bit for bit: the same rounded
// operations on the same values, no contraction (-ffp-contract=off), only the work differs.
#include "knn/flat_knn.h"

#include <ATen/Parallel.h>
#include <c10/util/Exception.h>

#include <algorithm>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <string>

#include "variants.h"

namespace unpwc_svdlo {

namespace {

constexpr int L = kFlatLeaf;
constexpr float kInf = std::numeric_limits<float>::infinity();

inline float sq(float a) { return a * a; }

// Box-to-box distance per axis: the gap between [alo, ahi] and [blo, bhi], 0 when they meet.
inline float gap(float alo, float ahi, float blo, float bhi) {
  return std::max(std::max(blo - ahi, alo - bhi), 0.0f);
}

}  // namespace

void FlatCloud::build(const float* p, int64_t count) {
  n = count;
  nleaf = (n + L - 1) / L;
  struct P4 {
    float c[3];
    uint32_t id;
  };
  std::vector<P4> v(n);
  for (int64_t i = 0; i < n; ++i) {
    v[i] = {{p[3 * i], p[3 * i + 1], p[3 * i + 2]}, static_cast<uint32_t>(i)};
  }
  // Median splits on the widest axis; the left part always gets whole leaves, so every leaf
  // but the last is full. The first two levels split serially, then the four parts go on in
  // parallel (inline when the caller already runs in parallel: one cloud per thread).
  struct Range {
    int64_t b, e;
  };
  auto split = [&v](Range r) {
    float blo[3], bhi[3];
    for (int a = 0; a < 3; ++a) blo[a] = bhi[a] = v[r.b].c[a];
    for (int64_t i = r.b + 1; i < r.e; ++i) {
      for (int a = 0; a < 3; ++a) {
        blo[a] = std::min(blo[a], v[i].c[a]);
        bhi[a] = std::max(bhi[a], v[i].c[a]);
      }
    }
    int ax = 0;
    for (int a = 1; a < 3; ++a) {
      if (bhi[a] - blo[a] > bhi[ax] - blo[ax]) ax = a;
    }
    const int64_t mid = r.b + ((r.e - r.b + L - 1) / L / 2) * L;
    std::nth_element(v.begin() + r.b, v.begin() + mid, v.begin() + r.e,
                     [ax](const P4& a, const P4& b) { return a.c[ax] < b.c[ax]; });
    return mid;
  };
  std::vector<Range> parts{{0, n}};
  for (int level = 0; level < 2; ++level) {
    std::vector<Range> next;
    for (const Range r : parts) {
      if (r.e - r.b <= L) {
        next.push_back(r);
        continue;
      }
      const int64_t mid = split(r);
      next.push_back({r.b, mid});
      next.push_back({mid, r.e});
    }
    parts.swap(next);
  }
  at::parallel_for(0, static_cast<int64_t>(parts.size()), 1, [&](int64_t p0, int64_t p1) {
    std::vector<Range> stack(parts.begin() + p0, parts.begin() + p1);
    while (!stack.empty()) {  // depth <= 2 log2(n / L) + 1
      const Range r = stack.back();
      stack.pop_back();
      if (r.e - r.b <= L) continue;
      const int64_t mid = split(r);
      stack.push_back({mid, r.e});
      stack.push_back({r.b, mid});
    }
  });
  const int64_t slots = nleaf * L;
  x.assign(slots, kInf);
  y.assign(slots, kInf);
  z.assign(slots, kInf);
  id.assign(slots, ~0u);
  for (int64_t s = 0; s < n; ++s) {
    x[s] = v[s].c[0];
    y[s] = v[s].c[1];
    z[s] = v[s].c[2];
    id[s] = v[s].id;
  }
  for (int a = 0; a < 3; ++a) {
    lo[a].resize(nleaf);
    hi[a].resize(nleaf);
  }
  const float* c[3] = {x.data(), y.data(), z.data()};
  for (int64_t j = 0; j < nleaf; ++j) {
    const int64_t b = j * L, e = std::min(n, b + L);
    for (int a = 0; a < 3; ++a) {
      float l = c[a][b], h = c[a][b];
      for (int64_t s = b + 1; s < e; ++s) {
        l = std::min(l, c[a][s]);
        h = std::max(h, c[a][s]);
      }
      lo[a][j] = l;
      hi[a][j] = h;
    }
  }
}

namespace {

// Steps 1 and 2 of flat_knn.h for query leaf jq: the candidate reference leaves, sorted by
// their box distance from the query leaf's box.
void candidate_leaves(const FlatCloud& ref, const FlatCloud& qry, int64_t jq, bool self,
                      int64_t k, FlatScratch& s) {
  const float qlx = qry.lo[0][jq], qly = qry.lo[1][jq], qlz = qry.lo[2][jq];
  const float qhx = qry.hi[0][jq], qhy = qry.hi[1][jq], qhz = qry.hi[2][jq];
  const int64_t nl = ref.nleaf;
  s.box.resize(nl);
  float* bb = s.box.data();
  const float *lx = ref.lo[0].data(), *ly = ref.lo[1].data(), *lz = ref.lo[2].data();
  const float *hx = ref.hi[0].data(), *hy = ref.hi[1].data(), *hz = ref.hi[2].data();
  for (int64_t j = 0; j < nl; ++j) {
    const float dx = gap(qlx, qhx, lx[j], hx[j]);
    const float dy = gap(qly, qhy, ly[j], hy[j]);
    const float dz = gap(qlz, qhz, lz[j], hz[j]);
    bb[j] = (dx * dx + dy * dy) + dz * dz;
  }
  // A run of reference leaves around the nearest one (the query leaf itself for self
  // queries) holding at least k points; R: the farthest any of its points can be from any
  // point of the query box.
  const int64_t j0 = self ? jq : std::min_element(bb, bb + nl) - bb;
  int64_t a = j0, b = j0 + 1;
  while (std::min(b * L, ref.n) - a * L < k) {
    if (a > 0) --a;
    if (b < nl) ++b;
  }
  float ul[3] = {lx[a], ly[a], lz[a]}, uh[3] = {hx[a], hy[a], hz[a]};
  for (int64_t j = a + 1; j < b; ++j) {
    ul[0] = std::min(ul[0], lx[j]);
    ul[1] = std::min(ul[1], ly[j]);
    ul[2] = std::min(ul[2], lz[j]);
    uh[0] = std::max(uh[0], hx[j]);
    uh[1] = std::max(uh[1], hy[j]);
    uh[2] = std::max(uh[2], hz[j]);
  }
  const float R = (sq(std::max(uh[0] - qlx, qhx - ul[0])) +
                   sq(std::max(uh[1] - qly, qhy - ul[1]))) +
                  sq(std::max(uh[2] - qlz, qhz - ul[2]));
  s.leaves.clear();
  for (int64_t j = 0; j < nl; ++j) {
    if (bb[j] <= R) s.leaves.push_back({bb[j], static_cast<uint32_t>(j)});
  }
  std::sort(s.leaves.begin(), s.leaves.end());
}

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define UNPWC_FLAT_X86 1

#pragma GCC push_options
#pragma GCC target("avx512f,avx512vl,avx512bw,avx512dq")
namespace avx512 {
#define UNPWC_FLAT_W 16
#include "knn/flat_knn_query.inc"
#undef UNPWC_FLAT_W
}  // namespace avx512
#pragma GCC pop_options

#pragma GCC push_options
#pragma GCC target("avx2")
namespace avx2 {
#define UNPWC_FLAT_W 8
#include "knn/flat_knn_query.inc"
#undef UNPWC_FLAT_W
}  // namespace avx2
#pragma GCC pop_options

#else
#define UNPWC_FLAT_X86 0
#endif

}  // namespace

FlatIsa flat_isa() {
  const std::string want = variant(VariantOp::kKnnCpu);
#if UNPWC_FLAT_X86
  __builtin_cpu_init();
  const bool avx512 = __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512vl") &&
                      __builtin_cpu_supports("avx512bw") && __builtin_cpu_supports("avx512dq");
  const bool avx2 = __builtin_cpu_supports("avx2");
#else
  const bool avx512 = false, avx2 = false;
#endif
  if (want == "kdtree") return FlatIsa::kNone;
  if (want == "avx512") {
    TORCH_CHECK_VALUE(avx512, "the knn_cpu variant avx512 was named, but this CPU has no "
                              "AVX-512");
    return FlatIsa::kAvx512;
  }
  if (want == "avx2") {
    TORCH_CHECK_VALUE(avx2, "the knn_cpu variant avx2 was named, but this CPU has no AVX2");
    return FlatIsa::kAvx2;
  }
  return avx512 ? FlatIsa::kAvx512 : avx2 ? FlatIsa::kAvx2 : FlatIsa::kNone;
}

int flat_query_leaf(FlatIsa isa, const FlatCloud& ref, const FlatCloud& qry, int64_t jq,
                    bool self, const uint8_t* want, int64_t k, FlatScratch& scratch,
                    float* dist, uint32_t* idx) {
  const int64_t s0 = jq * L, s1 = std::min(qry.n, s0 + L);
  if (want != nullptr) {
    bool any = false;
    for (int64_t s = s0; s < s1 && !any; ++s) any = want[qry.id[s]] != 0;
    if (!any) return static_cast<int>(s1 - s0);
  }
  candidate_leaves(ref, qry, jq, self, k, scratch);
#if UNPWC_FLAT_X86
  if (isa == FlatIsa::kAvx512) {
    return avx512::query_leaf_k(ref, qry, jq, want, k, scratch, dist, idx);
  }
  return avx2::query_leaf_k(ref, qry, jq, want, k, scratch, dist, idx);
#else
  (void)isa, (void)dist, (void)idx;
  TORCH_CHECK(false, "flat_query_leaf: no vector code on this platform");
#endif
}

}  // namespace unpwc_svdlo
