// What the two translation units share: a process group is a c10d backend (Gloo or NCCL) plus
// the store its ranks met through.
#pragma once

#include <ATen/ATen.h>
#include <torch/csrc/distributed/c10d/Backend.hpp>
#include <torch/csrc/distributed/c10d/PrefixStore.hpp>
#include <torch/csrc/distributed/c10d/Store.hpp>

#include <cstring>
#include <string>

struct dc_group {
  c10::intrusive_ptr<c10d::Store> store;
  c10::intrusive_ptr<c10d::Backend> backend;
};

// The caller's store (borrowed: the caller keeps it alive) under `prefix`, where a process
// group's ranks meet.
inline c10::intrusive_ptr<c10d::Store> dc_prefixed(void* store, const char* prefix) {
  auto base = c10::intrusive_ptr<c10d::Store>::unsafe_reclaim_from_nonowning(
      static_cast<c10d::Store*>(store));
  return c10::make_intrusive<c10d::PrefixStore>(std::string(prefix), base);
}

// Copies `msg` into the caller's buffer, always NUL-terminated.
inline void dc_set_error(char* err, size_t err_len, const std::string& msg) {
  if (err == nullptr || err_len == 0) return;
  size_t n = msg.size() < err_len - 1 ? msg.size() : err_len - 1;
  std::memcpy(err, msg.data(), n);
  err[n] = '\0';
}

// Runs `body`, turning any C++ exception into 1 + a message; 0 on success.
template <typename F>
int dc_guard(char* err, size_t err_len, F&& body) {
  try {
    body();
    return 0;
  } catch (const std::exception& e) {
    dc_set_error(err, err_len, e.what());
  } catch (...) {
    dc_set_error(err, err_len, "unknown C++ exception");
  }
  return 1;
}
