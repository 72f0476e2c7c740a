// The kernel variant an op runs where several compute the same function.
//
// Each op decides in code which variant serves an input (by dtype, size, k and what the
// CPU or GPU has): that is variant 0, "auto". Tests and benchmarks can name another one to
// compare them on the same machine, through the private _C._set_variant(op, name)
// (process-wide; "auto" returns to the op's own choice). It is not a user setting: every
// variant computes the same function, which the tests check.
#pragma once

#include <string>

namespace unpwc_svdlo {

enum class VariantOp { kKnnCpu, kP2plCpu, kFpsCuda };

// The name of the variant named for ``op``: "auto" unless a test or benchmark named one.
// Cheap (one relaxed atomic load), callable inside parallel regions.
const char* variant(VariantOp op);

// The name of the variant named for the op called ``op`` (see variants.cpp).
std::string variant_named(const std::string& op);

// Name the variant of an op by the op's and the variant's names (see variants.cpp);
// std::invalid_argument (ValueError in Python) for an unknown op or name.
void set_variant(const std::string& op, const std::string& name);

}  // namespace unpwc_svdlo
