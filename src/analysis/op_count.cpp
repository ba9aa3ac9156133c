// Counts the libtorch operators the calling thread dispatches, through libtorch's own
// RecordFunction observer hooks (the mechanism its profiler uses), for `tap bench learner`.
// Top-level operators (those not called from inside another observed operator, autograd's
// backward nodes included) are also timed by name, so their sum can be set against the update's
// wall time.
#include <ATen/record_function.h>

#include <chrono>
#include <cstdint>
#include <memory>
#include <string>
#include <unordered_map>
#include <vector>

namespace {

struct Timed {
  std::string name;
  uint64_t calls = 0;
  double seconds = 0.0;
};

struct State {
  at::CallbackHandle handle = at::INVALID_CALLBACK_HANDLE;
  int depth = 0;
  uint64_t all_calls = 0;
  std::unordered_map<std::string, size_t> index;
  std::vector<Timed> top;
};

thread_local State state;

struct Started : at::ObserverContext {
  std::chrono::steady_clock::time_point at;
  bool top = false;
};

std::unique_ptr<at::ObserverContext> on_start(const at::RecordFunction&) {
  auto started = std::make_unique<Started>();
  started->top = state.depth == 0;
  state.depth += 1;
  started->at = std::chrono::steady_clock::now();
  return started;
}

void on_end(const at::RecordFunction& fn, at::ObserverContext* ctx) {
  auto* started = static_cast<Started*>(ctx);
  state.depth -= 1;
  state.all_calls += 1;
  if (started == nullptr || !started->top) {
    return;
  }
  double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - started->at).count();
  std::string name = fn.name();
  auto found = state.index.find(name);
  size_t i;
  if (found == state.index.end()) {
    i = state.top.size();
    state.index.emplace(name, i);
    state.top.push_back(Timed{name, 0, 0.0});
  } else {
    i = found->second;
  }
  state.top[i].calls += 1;
  state.top[i].seconds += seconds;
}

}  // namespace

extern "C" {

// Starts counting on this thread, from zero. Returns 0, or -1 when libtorch refused the hook.
int tap_op_count_start() {
  try {
    state = State{};
    state.handle = at::addThreadLocalCallback(
        at::RecordFunctionCallback(on_start, on_end)
            .needsInputs(false)
            .scopes({at::RecordScope::FUNCTION, at::RecordScope::BACKWARD_FUNCTION}));
    return 0;
  } catch (...) {
    return -1;
  }
}

// Stops counting on this thread; the counts stay readable until the next start.
void tap_op_count_stop() {
  if (state.handle != at::INVALID_CALLBACK_HANDLE) {
    at::removeCallback(state.handle);
    state.handle = at::INVALID_CALLBACK_HANDLE;
  }
}

// Every observed operator call, nested ones included.
uint64_t tap_op_count_all() { return state.all_calls; }

// Distinct names of top-level operators.
size_t tap_op_count_len() { return state.top.size(); }

// The i-th top-level operator: its name (valid until the next start), calls and seconds.
const char* tap_op_count_name(size_t i) { return i < state.top.size() ? state.top[i].name.c_str() : ""; }
uint64_t tap_op_count_calls(size_t i) { return i < state.top.size() ? state.top[i].calls : 0; }
double tap_op_count_seconds(size_t i) { return i < state.top.size() ? state.top[i].seconds : 0.0; }

}  // extern "C"
