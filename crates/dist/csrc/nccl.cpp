// The NCCL process group for CUDA tensors, in its own translation unit: it needs the CUDA and
// NCCL headers (from the torch wheel's nvidia-* dependencies), which a CPU-only libtorch lacks.
// build.rs compiles it when they are there; dualcot then links libtorch_cuda for it.

#include "group.h"

#include <torch/csrc/distributed/c10d/ProcessGroupNCCL.hpp>

#include <chrono>

extern "C" {

// An NCCL process group of rank `rank` among `world` (the caller has set the CUDA device),
// meeting under `prefix` in the store.
void* dc_nccl_new(void* store, const char* prefix, int rank, int world, int64_t timeout_ms,
                  char* err, size_t err_len) {
  void* out = nullptr;
  dc_guard(err, err_len, [&] {
    auto prefixed = dc_prefixed(store, prefix);
    auto options = c10d::ProcessGroupNCCL::Options::create();
    options->timeout = std::chrono::milliseconds(timeout_ms);
    auto* group = new dc_group();
    group->store = prefixed;
    group->backend = c10::make_intrusive<c10d::ProcessGroupNCCL>(prefixed, rank, world, options);
    out = group;
  });
  return out;
}

}  // extern "C"
