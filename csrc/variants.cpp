#include "variants.h"

#include <atomic>
#include <stdexcept>

namespace unpwc_svdlo {
namespace {

struct OpVariants {
  const char* op;
  const char* names[5];  // "auto" first, then the variants by name; nullptr ends the list
};

// In VariantOp's order.
constexpr OpVariants kOps[] = {
    {"knn_cpu", {"auto", "avx512", "avx2", "kdtree", nullptr}},
    {"p2pl_cpu", {"auto", "baseline", nullptr}},
    {"fps_cuda", {"auto", "pruned2", "pruned", nullptr}},
};
constexpr int kNumOps = sizeof(kOps) / sizeof(kOps[0]);

std::atomic<int> g_chosen[kNumOps] = {};

}  // namespace

const char* variant(VariantOp op) {
  const int i = static_cast<int>(op);
  return kOps[i].names[g_chosen[i].load(std::memory_order_relaxed)];
}

std::string variant_named(const std::string& op) {
  for (int i = 0; i < kNumOps; ++i) {
    if (op == kOps[i].op) return kOps[i].names[g_chosen[i].load(std::memory_order_relaxed)];
  }
  throw std::invalid_argument("_variant: unknown op " + op);
}

void set_variant(const std::string& op, const std::string& name) {
  for (int i = 0; i < kNumOps; ++i) {
    if (op != kOps[i].op) continue;
    std::string names;
    for (int j = 0; kOps[i].names[j] != nullptr; ++j) {
      if (name == kOps[i].names[j]) {
        g_chosen[i].store(j, std::memory_order_relaxed);
        return;
      }
      names += (j ? ", " : "") + std::string(kOps[i].names[j]);
    }
    throw std::invalid_argument("_set_variant: " + op + " takes " + names + "; got " + name);
  }
  throw std::invalid_argument("_set_variant: unknown op " + op);
}

}  // namespace unpwc_svdlo
