#pragma once
#include <chrono>

namespace gloo {
// ProcessGroupGloo::setTimeout (inline in its header) calls this; the object is libtorch's.
class Context {
 public:
  void setTimeout(std::chrono::milliseconds timeout);
};
}  // namespace gloo
