// Activation checkpointing as a libtorch autograd function: the forward runs a segment (a Rust
// closure) with autograd off and saves only its inputs; the backward reruns the segment with
// autograd on, from the saved inputs and the random-generator states of the forward, and
// backpropagates the incoming gradients through that fresh graph. The segment's weights are
// leaves of the inner graph, so their gradients accumulate as in an ordinary backward; the
// inputs' gradients are handed on to the outer graph. This is what torch.utils.checkpoint's
// reentrant variant does.
//
// Tensors cross the boundary as tch's `torch::Tensor*` (at::Tensor*). Every pointer this file
// hands to Rust is a new heap copy that Rust owns and frees; the pointers Rust hands in are
// borrowed and copied here. No C++ exception leaves an `extern "C"` function.

#include <ATen/ATen.h>
#include <torch/csrc/autograd/autograd.h>
#include <torch/csrc/autograd/custom_function.h>

#include <cstring>
#include <mutex>
#include <stdexcept>
#include <string>
#include <vector>

extern "C" {
// Runs the segment on `inputs` (n heap tensors, now owned by the callee) and pushes its outputs
// with dc_outputs_push. Returns 0, or nonzero with a message in `err`.
typedef int (*dc_run_fn)(void* closure, at::Tensor** inputs, size_t n, void* outputs, char* err,
                         size_t err_len);
// Frees the closure.
typedef void (*dc_drop_fn)(void* closure);
}

namespace {

void write_error(const std::string& msg, char* err, size_t err_len) {
  if (err_len == 0) return;
  size_t n = std::min(msg.size(), err_len - 1);
  std::memcpy(err, msg.data(), n);
  err[n] = '\0';
}

// The generator states a segment's forward ran with: the CPU generator and, when an input lives
// on a CUDA device, that device's.
struct RngStates {
  std::vector<std::pair<at::Generator, at::Tensor>> states;

  static RngStates capture(const std::vector<at::Tensor>& inputs) {
    RngStates out;
    out.add(at::globalContext().defaultGenerator(c10::DeviceType::CPU));
    for (const auto& t : inputs) {
      if (t.defined() && t.is_cuda()) {
        out.add(at::globalContext().defaultGenerator(t.device()));
        break;
      }
    }
    return out;
  }

  void add(at::Generator g) {
    std::lock_guard<std::mutex> lock(g.mutex());
    states.emplace_back(g, g.get_state());
  }

  // Sets every generator to its saved state and returns the states they had.
  RngStates swap_in() const {
    RngStates previous;
    for (const auto& [saved_gen, state] : states) {
      at::Generator g = saved_gen;  // a handle to the same generator
      std::lock_guard<std::mutex> lock(g.mutex());
      previous.states.emplace_back(g, g.get_state());
      g.set_state(state);
    }
    return previous;
  }
};

// The Rust closure and what the backward needs besides the saved inputs.
struct Segment : torch::CustomClassHolder {
  void* closure;
  dc_run_fn run;
  dc_drop_fn drop;
  std::vector<bool> requires_grad;
  RngStates rng;

  Segment(void* c, dc_run_fn r, dc_drop_fn d) : closure(c), run(r), drop(d) {}
  ~Segment() override {
    if (drop) drop(closure);
  }

  std::vector<at::Tensor> call(const std::vector<at::Tensor>& inputs) const {
    std::vector<at::Tensor*> owned;
    owned.reserve(inputs.size());
    for (const auto& t : inputs) owned.push_back(new at::Tensor(t));
    std::vector<at::Tensor> outputs;
    char err[2048] = {0};
    int rc = run(closure, owned.data(), owned.size(), &outputs, err, sizeof err);
    if (rc != 0) throw std::runtime_error(std::string("checkpointed segment failed: ") + err);
    return outputs;
  }
};

struct Checkpoint : public torch::autograd::Function<Checkpoint> {
  static torch::autograd::variable_list forward(torch::autograd::AutogradContext* ctx,
                                                c10::intrusive_ptr<Segment> segment,
                                                at::TensorList input_list) {
    auto inputs = input_list.vec();
    for (const auto& t : inputs) segment->requires_grad.push_back(t.requires_grad());
    segment->rng = RngStates::capture(inputs);
    auto outputs = segment->call(inputs);
    ctx->save_for_backward(inputs);
    ctx->saved_data["segment"] = c10::IValue::make_capsule(segment);
    return outputs;
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grad_outputs) {
    auto holder = ctx->saved_data["segment"].toCapsule();
    const auto* segment = static_cast<const Segment*>(holder.get());
    auto saved = ctx->get_saved_variables();
    std::vector<at::Tensor> inputs;
    inputs.reserve(saved.size());
    for (size_t i = 0; i < saved.size(); ++i) {
      auto x = saved[i].detach();
      x.requires_grad_(segment->requires_grad[i]);
      inputs.push_back(x);
    }
    std::vector<at::Tensor> outputs;
    {
      at::AutoGradMode grad_on(true);
      RngStates after_forward = segment->rng.swap_in();
      try {
        outputs = segment->call(inputs);
      } catch (...) {
        after_forward.swap_in();
        throw;
      }
      after_forward.swap_in();
    }
    if (outputs.size() != grad_outputs.size()) {
      throw std::runtime_error("checkpointed segment returned " + std::to_string(outputs.size()) +
                               " tensors on recompute, " + std::to_string(grad_outputs.size()) +
                               " in the forward");
    }
    torch::autograd::variable_list roots, grads;
    for (size_t j = 0; j < outputs.size(); ++j) {
      if (outputs[j].requires_grad()) {
        roots.push_back(outputs[j]);
        grads.push_back(grad_outputs[j]);
      }
    }
    if (!roots.empty()) torch::autograd::backward(roots, grads);
    torch::autograd::variable_list result;
    result.reserve(inputs.size() + 1);
    result.emplace_back();  // the segment itself
    for (auto& x : inputs) result.push_back(x.requires_grad() ? x.grad() : at::Tensor());
    return result;
  }
};

}  // namespace

extern "C" {

void dc_outputs_push(void* outputs, const at::Tensor* t) {
  static_cast<std::vector<at::Tensor>*>(outputs)->push_back(*t);
}

bool dc_grad_enabled() { return at::GradMode::is_enabled(); }

// Runs the segment `closure` on `inputs` as one checkpointed autograd node and writes its
// `n_out` outputs as new heap tensors to `outputs`. The closure is freed when the node is (or
// here, on failure). Returns 0, or nonzero with a message in `err`.
int dc_checkpoint(void* closure, dc_run_fn run, dc_drop_fn drop, const at::Tensor* const* inputs,
                  size_t n_in, at::Tensor** outputs, size_t n_out, char* err, size_t err_len) {
  try {
    auto segment = c10::make_intrusive<Segment>(closure, run, drop);
    torch::autograd::variable_list in;
    in.reserve(n_in);
    for (size_t i = 0; i < n_in; ++i) in.push_back(*inputs[i]);
    // as a TensorList: a std::vector would be taken for a non-tensor argument
    auto out = Checkpoint::apply(segment, at::TensorList(in));
    if (out.size() != n_out) {
      write_error("checkpointed segment returned " + std::to_string(out.size()) +
                      " tensors, the caller expects " + std::to_string(n_out),
                  err, err_len);
      return 1;
    }
    for (size_t j = 0; j < n_out; ++j) outputs[j] = new at::Tensor(out[j]);
    return 0;
  } catch (const std::exception& e) {
    write_error(e.what(), err, err_len);
    return 1;
  } catch (...) {
    write_error("unknown C++ exception", err, err_len);
    return 1;
  }
}

}  // extern "C"
