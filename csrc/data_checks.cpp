// The per-thread switch of the CUDA kernels' data-dependent input checks (common.h).
#include "common.h"

namespace unpwc_svdlo {

namespace {
thread_local bool t_data_checks = true;
}  // namespace

bool data_checks() { return t_data_checks; }

void set_data_checks(bool on) { t_data_checks = on; }

}  // namespace unpwc_svdlo
