// Large CPU output buffers kept for reuse (the p2pl backward's gradients).
//
// A freshly allocated block of many MB costs one page fault per 4 KB page when glibc has
// returned it to the kernel in between (it does so for freed blocks above its trim and mmap
// thresholds): for the p2pl backward at 100 x 8192 rows, three 9.8 MB gradients, that was
// 7000 faults and 3-4x the row pass itself (docs/benchmarks.md). pooled_empty() hands out
// blocks of 1 MiB and more from a small cache of recently freed blocks of the same byte size
// (at most kMaxBlocks blocks and kMaxBytes bytes held, oldest dropped first), as CUDA's
// caching allocator does on the device. Smaller tensors come from at::empty as usual.
// UNPWC_SVDLO_CPU_POOL=0 turns the cache off.
#pragma once

#include <ATen/core/Tensor.h>

namespace unpwc_svdlo {

// A contiguous CPU tensor of these sizes, uninitialised, like at::empty(sizes, options).
at::Tensor pooled_empty(at::IntArrayRef sizes, const at::TensorOptions& options);

// Bytes currently held by the cache (for the tests).
int64_t pooled_cached_bytes();

}  // namespace unpwc_svdlo
