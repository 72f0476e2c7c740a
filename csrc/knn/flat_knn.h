// Exact k nearest neighbours for float32 clouds of the network's sizes, with SIMD: the CPU
// knn and estimate_normals use it where it applies (flat_knn_usable) and nanoflann otherwise.
//
// The reference cloud is cut by median splits into leaves of kFlatLeaf points (a kd-tree
// whose leaves alone are kept, in tree order, every leaf full but the last), stored as
// structure-of-arrays with each leaf's bounding box. Queries are cut the same way (for self
// queries the reference's own leaves) and answered a query leaf Q at a time:
//   1. a bound R on the k-th neighbour distance of every query in Q: the farthest-corner
//      distance between Q's box and the box of a run of reference leaves holding >= k points
//      (every query in Q has those k points within R);
//   2. the reference leaves whose box lies within R of Q's box, sorted by that distance: no
//      other leaf can hold a neighbour of any query in Q;
//   3. per query, those leaves in order until one is farther than the query's running k-th
//      distance r, skipping those whose box is farther than r from the query itself; the
//      leaf's kFlatLeaf distances at once, and each one <= r enters a sorted top-K list held
//      in vector registers (K >= k, one compare-and-shift across the vector per insertion).
// The top-K order is (distance, index) lexicographic, so the result is exactly the k smallest
// by that order: the reference's stable sort, ties at the k-th distance included. Distances
// are sqdist3's ((dx*dx + dy*dy) + dz*dz); every box distance uses the same rounded
// operations on bounds that are at least as close (rounding is monotonic), so no pruning
// step can drop a point that belongs to the answer.
#pragma once

#include <ATen/Parallel.h>

#include <algorithm>
#include <cstdint>
#include <utility>
#include <vector>

namespace unpwc_svdlo {

constexpr int kFlatLeaf = 32;
constexpr int64_t kFlatMaxK = 64;
// Above this many reference points the per-leaf scan of all leaves (step 2) stops paying.
constexpr int64_t kFlatMaxPoints = 65536;

struct FlatCloud {
  int64_t n = 0, nleaf = 0;
  std::vector<float> x, y, z;       // nleaf * kFlatLeaf slots; unused slots hold +inf
  std::vector<uint32_t> id;         // slot -> index of the point in the input (unused: ~0u)
  std::vector<float> lo[3], hi[3];  // per leaf: its points' bounding box
  // p: (n, 3) float32, n >= 1, finite (the callers check).
  void build(const float* p, int64_t n);
};

// Per-thread working memory of flat_query_leaf.
struct FlatScratch {
  std::vector<float> box;
  std::vector<std::pair<float, uint32_t>> leaves;
};

// Which vector code the CPU runs: the widest the CPU has (AVX-512, else AVX2), unless a test
// or benchmark named the knn_cpu variant "avx2" or "kdtree" (nanoflann everywhere; see
// variants.h) to check that every path returns the same neighbours. Read once per op call:
// a variant this CPU cannot run raises ValueError.
enum class FlatIsa { kNone, kAvx2, kAvx512 };
FlatIsa flat_isa();

inline bool flat_knn_usable(FlatIsa isa, int64_t n_ref, int64_t k) {
  return isa != FlatIsa::kNone && k >= 1 && k <= kFlatMaxK && n_ref >= k &&
         n_ref <= kFlatMaxPoints;
}

// The k nearest reference points of each query of query leaf jq: for its i-th slot (i <
// the returned count, slot jq * kFlatLeaf + i of qry), k ascending squared distances at
// dist[i * k] and reference indices at idx[i * k]. self: qry is ref (queries are the
// reference's own points). want: nullptr, or per input point of qry whether to answer it
// (slots not wanted are left unwritten). Needs flat_knn_usable(isa, ref.n, k).
int flat_query_leaf(FlatIsa isa, const FlatCloud& ref, const FlatCloud& qry, int64_t jq,
                    bool self, const uint8_t* want, int64_t k, FlatScratch& scratch,
                    float* dist, uint32_t* idx);

// One cloud's queries for flat_knn_batch: m points (m, 3); self: they are the reference
// cloud itself (pts is its pointer and m its size), and then want (nullptr: all) may pick
// the reference points to answer, per point.
struct FlatQueries {
  const float* pts;
  int64_t m;
  bool self;
  const uint8_t* want = nullptr;
};

// The k nearest of every query of B clouds, in parallel over clouds (builds) and query
// leaves (searches): fn(b, i, dist, idx) for query i of cloud b, its k ascending distances
// and reference indices. ref: B clouds of n points (n, 3) each, contiguous.
template <typename Fn>
void flat_knn_batch(FlatIsa isa, const float* ref, int64_t B, int64_t n,
                    const std::vector<FlatQueries>& queries, int64_t k, Fn fn) {
  std::vector<FlatCloud> refs(B), qrys(B);
  at::parallel_for(0, 2 * B, 1, [&](int64_t t0, int64_t t1) {
    for (int64_t t = t0; t < t1; ++t) {
      const int64_t b = t / 2;
      if (t % 2 == 0) {
        refs[b].build(ref + 3 * n * b, n);
      } else if (!queries[b].self && queries[b].m > 0) {
        qrys[b].build(queries[b].pts, queries[b].m);
      }
    }
  });
  // Query leaf t of the whole batch: cloud b with first[b] <= t < first[b + 1].
  std::vector<int64_t> first(B + 1, 0);
  for (int64_t b = 0; b < B; ++b) {
    first[b + 1] = first[b] + (queries[b].self ? refs[b].nleaf : qrys[b].nleaf);
  }
  at::parallel_for(0, first[B], 4, [&](int64_t t0, int64_t t1) {
    FlatScratch scratch;
    std::vector<float> dist(kFlatLeaf * k);
    std::vector<uint32_t> idx(kFlatLeaf * k);
    for (int64_t t = t0; t < t1; ++t) {
      const int64_t b = std::upper_bound(first.begin(), first.end(), t) - first.begin() - 1;
      const bool self = queries[b].self;
      const FlatCloud& q = self ? refs[b] : qrys[b];
      const int64_t jq = t - first[b];
      const uint8_t* want = queries[b].want;
      const int cnt = flat_query_leaf(isa, refs[b], q, jq, self, want, k, scratch, dist.data(),
                                      idx.data());
      for (int i = 0; i < cnt; ++i) {
        const uint32_t id = q.id[jq * kFlatLeaf + i];
        if (want == nullptr || want[id]) fn(b, static_cast<int64_t>(id), dist.data() + i * k,
                                            idx.data() + i * k);
      }
    }
  });
}

}  // namespace unpwc_svdlo
