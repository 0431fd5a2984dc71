// PyTorch's distributed engine (c10d) for dualcot's Rust code: the TCPStore rendezvous, a Gloo
// process group, and the collectives training uses, as `extern "C"` functions.
//
// Tensors cross the boundary as tch's `torch::Tensor*` (at::Tensor*), borrowed: the collectives
// work in place on the caller's storage. Every call waits for its work to finish, so no tensor
// is used after the call returns. No C++ exception leaves an `extern "C"` function: each returns
// 0, or 1 with the message in `err`.

#include "group.h"

#include <torch/csrc/distributed/c10d/ProcessGroupGloo.hpp>
#include <torch/csrc/distributed/c10d/TCPStore.hpp>

#include <chrono>
#include <cstdlib>
#include <vector>

namespace {

std::vector<at::Tensor> borrow(at::Tensor* const* tensors, size_t n) {
  std::vector<at::Tensor> out;
  out.reserve(n);
  for (size_t i = 0; i < n; ++i) out.push_back(*tensors[i]);
  return out;
}

c10d::ReduceOp reduce_op(int op) {
  switch (op) {
    case 0: return c10d::ReduceOp(c10d::ReduceOp::SUM);
    case 1: return c10d::ReduceOp(c10d::ReduceOp::AVG);
    case 2: return c10d::ReduceOp(c10d::ReduceOp::MAX);
    case 3: return c10d::ReduceOp(c10d::ReduceOp::MIN);
    default: throw std::invalid_argument("unknown reduce op " + std::to_string(op));
  }
}

// Gloo binds to the interface GLOO_SOCKET_IFNAME names (the first of a comma list), as torch's
// Python front end does; otherwise to the address this host's name resolves to.
std::shared_ptr<gloo::transport::Device> gloo_device() {
  const char* ifname = std::getenv("GLOO_SOCKET_IFNAME");
  if (ifname != nullptr && ifname[0] != '\0') {
    std::string first(ifname);
    first = first.substr(0, first.find(','));
    return c10d::ProcessGroupGloo::createDeviceForInterface(first);
  }
  return c10d::ProcessGroupGloo::createDefaultDevice();
}

void wait(const c10::intrusive_ptr<c10d::Work>& work) {
  if (!work->wait()) throw std::runtime_error("the collective did not complete");
}

}  // namespace

extern "C" {

// Connects to (or, with is_server, hosts) the TCPStore at host:port shared by `world` ranks.
void* dc_store_connect(const char* host, uint16_t port, bool is_server, int world,
                       int64_t timeout_ms, char* err, size_t err_len) {
  void* out = nullptr;
  dc_guard(err, err_len, [&] {
    c10d::TCPStoreOptions opts;
    opts.port = port;
    opts.isServer = is_server;
    opts.numWorkers = static_cast<size_t>(world);
    opts.waitWorkers = false;
    opts.timeout = std::chrono::milliseconds(timeout_ms);
    auto store = c10::make_intrusive<c10d::TCPStore>(std::string(host), opts);
    out = store.release();
  });
  return out;
}

// Sets `key` to `value` (`len` bytes) in the store.
int dc_store_set(void* store, const char* key, const uint8_t* value, size_t len, char* err,
                 size_t err_len) {
  return dc_guard(err, err_len, [&] {
    std::vector<uint8_t> v(value, value + len);
    static_cast<c10d::Store*>(store)->set(std::string(key), v);
  });
}

// The value of `key` into `out` (at most `cap` bytes; its length in `len`); `len` = SIZE_MAX
// when the key is not set. Never waits for the key.
int dc_store_get(void* store, const char* key, uint8_t* out, size_t cap, size_t* len, char* err,
                 size_t err_len) {
  return dc_guard(err, err_len, [&] {
    auto s = static_cast<c10d::Store*>(store);
    std::string k(key);
    if (!s->check({k})) {
      *len = SIZE_MAX;
      return;
    }
    auto v = s->get(k);
    *len = v.size() < cap ? v.size() : cap;
    std::memcpy(out, v.data(), *len);
  });
}

void dc_store_free(void* store) {
  if (store != nullptr) c10::intrusive_ptr<c10d::Store>::reclaim(static_cast<c10d::Store*>(store));
}

// A Gloo process group of rank `rank` among `world`, meeting under `prefix` in the store.
void* dc_gloo_new(void* store, const char* prefix, int rank, int world, int64_t timeout_ms,
                  char* err, size_t err_len) {
  void* out = nullptr;
  dc_guard(err, err_len, [&] {
    auto prefixed = dc_prefixed(store, prefix);
    auto options = c10d::ProcessGroupGloo::Options::create(std::chrono::milliseconds(timeout_ms));
    options->devices.push_back(gloo_device());
    auto* group = new dc_group();
    group->store = prefixed;
    group->backend = c10::make_intrusive<c10d::ProcessGroupGloo>(prefixed, rank, world, options);
    out = group;
  });
  return out;
}

void dc_group_free(void* group) { delete static_cast<dc_group*>(group); }

// All-reduce in place: one tensor, or several of one dtype coalesced into one operation.
int dc_all_reduce(void* group, at::Tensor* const* tensors, size_t n, int op, char* err,
                  size_t err_len) {
  return dc_guard(err, err_len, [&] {
    auto g = static_cast<dc_group*>(group);
    auto ts = borrow(tensors, n);
    if (n == 1) {
      c10d::AllreduceOptions o;
      o.reduceOp = reduce_op(op);
      wait(g->backend->allreduce(ts, o));
    } else {
      c10d::AllreduceCoalescedOptions o;
      o.reduceOp = reduce_op(op);
      wait(g->backend->allreduce_coalesced(ts, o));
    }
  });
}

int dc_broadcast(void* group, at::Tensor* const* tensors, size_t n, int root, char* err,
                 size_t err_len) {
  return dc_guard(err, err_len, [&] {
    auto g = static_cast<dc_group*>(group);
    for (size_t i = 0; i < n; ++i) {
      std::vector<at::Tensor> one{*tensors[i]};
      c10d::BroadcastOptions o;
      o.rootRank = root;
      wait(g->backend->broadcast(one, o));
    }
  });
}

// Reduces `tensor` into rank `root`'s copy (other ranks' copies are left unspecified).
int dc_reduce(void* group, at::Tensor* tensor, int root, int op, char* err, size_t err_len) {
  return dc_guard(err, err_len, [&] {
    auto g = static_cast<dc_group*>(group);
    std::vector<at::Tensor> one{*tensor};
    c10d::ReduceOptions o;
    o.rootRank = root;
    o.reduceOp = reduce_op(op);
    wait(g->backend->reduce(one, o));
  });
}

// outputs[r] receives rank r's `input`; `outputs` holds `world` tensors shaped like it.
int dc_all_gather(void* group, at::Tensor* const* outputs, size_t world, at::Tensor* input,
                  char* err, size_t err_len) {
  return dc_guard(err, err_len, [&] {
    auto g = static_cast<dc_group*>(group);
    std::vector<std::vector<at::Tensor>> outs{borrow(outputs, world)};
    std::vector<at::Tensor> in{*input};
    wait(g->backend->allgather(outs, in));
  });
}

// output = the reduction over ranks of their inputs[rank]; `inputs` holds `world` tensors.
int dc_reduce_scatter(void* group, at::Tensor* output, at::Tensor* const* inputs, size_t world,
                      int op, char* err, size_t err_len) {
  return dc_guard(err, err_len, [&] {
    auto g = static_cast<dc_group*>(group);
    std::vector<at::Tensor> out{*output};
    std::vector<std::vector<at::Tensor>> ins{borrow(inputs, world)};
    c10d::ReduceScatterOptions o;
    o.reduceOp = reduce_op(op);
    wait(g->backend->reduce_scatter(out, ins, o));
  });
}

// `cuda_device` >= 0: the GPU an NCCL barrier runs on (NCCL would otherwise guess it from the
// rank); -1 for Gloo.
int dc_barrier(void* group, int cuda_device, char* err, size_t err_len) {
  return dc_guard(err, err_len, [&] {
    auto g = static_cast<dc_group*>(group);
    c10d::BarrierOptions o;
    if (cuda_device >= 0) {
      o.device = at::Device(at::kCUDA, static_cast<c10::DeviceIndex>(cuda_device));
      o.device_ids = {cuda_device};
    }
    wait(g->backend->barrier(o));
  });
}

}  // extern "C"
