// See cpu_pool.h.
#include "cpu_pool.h"

#include <ATen/ops/empty.h>
#include <ATen/ops/from_blob.h>
#include <c10/core/impl/alloc_cpu.h>

#include <cstdlib>
#include <cstring>
#include <deque>
#include <mutex>
#include <utility>

namespace unpwc_svdlo {
namespace {

constexpr size_t kMinBytes = size_t(1) << 20;
constexpr size_t kMaxBytes = size_t(64) << 20;
constexpr size_t kMaxBlocks = 8;

class BlockPool {
 public:
  void* take(size_t nbytes) {
    {
      std::lock_guard<std::mutex> lock(mu_);
      for (auto it = free_.rbegin(); it != free_.rend(); ++it) {
        if (it->first == nbytes) {
          void* p = it->second;
          free_.erase(std::next(it).base());
          held_ -= nbytes;
          return p;
        }
      }
    }
    return c10::alloc_cpu(nbytes);
  }

  void give(size_t nbytes, void* p) {
    void* drop[kMaxBlocks + 1];
    size_t ndrop = 0;
    {
      std::lock_guard<std::mutex> lock(mu_);
      if (nbytes > kMaxBytes) {
        drop[ndrop++] = p;
      } else {
        while (!free_.empty() && (free_.size() >= kMaxBlocks || held_ + nbytes > kMaxBytes)) {
          drop[ndrop++] = free_.front().second;
          held_ -= free_.front().first;
          free_.pop_front();
        }
        free_.emplace_back(nbytes, p);
        held_ += nbytes;
      }
    }
    for (size_t i = 0; i < ndrop; ++i) c10::free_cpu(drop[i]);
  }

  int64_t held() {
    std::lock_guard<std::mutex> lock(mu_);
    return static_cast<int64_t>(held_);
  }

 private:
  std::mutex mu_;
  std::deque<std::pair<size_t, void*>> free_;  // oldest first
  size_t held_ = 0;
};

// Never destroyed: tensors freed during interpreter exit still find it.
BlockPool& pool() {
  static BlockPool* p = new BlockPool;
  return *p;
}

}  // namespace

at::Tensor pooled_empty(at::IntArrayRef sizes, const at::TensorOptions& options) {
  int64_t numel = 1;
  for (int64_t s : sizes) numel *= s;
  const size_t nbytes = static_cast<size_t>(numel) * options.dtype().itemsize();
  if (nbytes < kMinBytes || !options.device().is_cpu()) {
    return at::empty(sizes, options);
  }
  void* p = pool().take(nbytes);
  return at::from_blob(p, sizes, [nbytes](void* q) { pool().give(nbytes, q); }, options);
}

int64_t pooled_cached_bytes() { return pool().held(); }

}  // namespace unpwc_svdlo
