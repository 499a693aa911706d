// The `c` backend's physics calls as XLA FFI handlers straight into MuJoCo's C batch API
// (mujoco/mjbatch.h, shipped in the mujoco wheel), so no Python runs per step. mjx_race/ffi.py
// builds this file once per machine and registers the handlers; mjx_race/cphysics.py calls them.
// Each call does what the pure_callback path (c_host._batch_step, host_kinematics) does with
// mujoco.batch, bit for bit (tests/test_cbackend.py checks it):
//   mjx_race_step:    state rows [.., 2 * nstate] uint32 (float64 bits), ctrl [.., nu] float32
//                     -> next state rows, float32 [.., nq + nv + fields] (qpos, qvel, then the
//                     derived fields), fault [..] (raised, warned, or reset by MuJoCo)
//   mjx_race_step_exact: the same, each simulation stepped as Gymnasium does (mj_step, then
//                     mj_rnePostConstraint: cfrc_ext after the step; c_host._Loop in Python)
//   mjx_race_forward: state rows -> float32 [.., fields] at the velocity stage (a reset's fields)
// Attributes: `model` (a key of the model, registered by mjx_race_register: the hash of its
// contents, so that a program from XLA's persistent cache names the same model in a new process),
// `threads` (MuJoCo threads unless mjx_race_set_threads overrides), `fields` (a bit mask over
// kFields), `frame_skip` (substeps of a step).
#include <algorithm>
#include <atomic>
#include <cfenv>
#include <cstdint>
#include <cstring>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <tuple>
#include <vector>

#include <mujoco/mjbatch.h>
#include <mujoco/mujoco.h>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// c_host.DERIVED, in its order: bit k of `fields` selects kFields[k]
constexpr const char* kFields[] = {"xpos", "xipos", "cinert", "cvel", "cfrc_ext", "qfrc_actuator"};
constexpr int kNumFields = 6;
constexpr int kMaxThreads = 256;
constexpr int64_t kExactBit = int64_t{1} << 62;  // in a pool key's fields: an exact-step batch

struct Stepper {
  mjBatch* batch = nullptr;
  std::vector<std::pair<const mjtNum*, int>> outputs;  // each selected field's storage and size
};

using Key = std::tuple<int64_t, int64_t, int64_t, int64_t>;  // model, simulations, threads, fields
std::mutex pool_mutex;
std::map<int64_t, mjModel*> models;  // our copies, by key: few per process, kept for its life
std::map<Key, std::vector<Stepper>> pool;  // free steppers: XLA may run several calls at once
std::atomic<int> thread_override{0};
std::atomic<int64_t> calls_by_threads[kMaxThreads + 1];

// XLA runs a program with denormals flushed to zero (FTZ and DAZ on x86); MuJoCo (and Gymnasium)
// compute with them, so each call runs under the default floating-point environment and restores
// the caller's (fenv.default_float_mode does the same for the pure_callback path).
class DefaultFloatMode {
 public:
  DefaultFloatMode() { std::fegetenv(&saved_); std::fesetenv(FE_DFL_ENV); }
  ~DefaultFloatMode() { std::fesetenv(&saved_); }
 private:
  std::fenv_t saved_;
};

ffi::Error Take(const Key& key, Stepper* out) {
  const mjModel* m = nullptr;
  {
    std::lock_guard<std::mutex> lock(pool_mutex);
    auto& free = pool[key];
    if (!free.empty()) {
      *out = free.back();
      free.pop_back();
      return ffi::Error::Success();
    }
    auto it = models.find(std::get<0>(key));
    if (it != models.end()) m = it->second;
  }
  if (!m) return ffi::Error(ffi::ErrorCode::kFailedPrecondition,
                            "model " + std::to_string(std::get<0>(key)) + " is not registered in this process");
  mjBatchConfig config;
  mjb_defaultConfig(&config);
  config.nthread = static_cast<int>(std::get<2>(key));
  char error[512] = "";
  out->batch = mjb_makeBatch(m, static_cast<int>(std::get<1>(key)), &config, error, sizeof(error));
  if (!out->batch) return ffi::Error(ffi::ErrorCode::kInternal, std::string("mjb_makeBatch: ") + error);
  for (int k = 0; k < kNumFields; ++k) {
    if (!(std::get<3>(key) >> k & 1)) continue;
    int size = 0, elemsize = 0;
    void* data = mjb_output(out->batch, kFields[k], &size, &elemsize);
    if (!data || elemsize != sizeof(mjtNum)) {
      mjb_deleteBatch(out->batch);
      return ffi::Error(ffi::ErrorCode::kInvalidArgument, std::string("mjb_output: ") + kFields[k]);
    }
    out->outputs.emplace_back(static_cast<const mjtNum*>(data), size);
  }
  return ffi::Error::Success();
}

void Give(const Key& key, const Stepper& stepper) {
  std::lock_guard<std::mutex> lock(pool_mutex);
  pool[key].push_back(stepper);
}

int64_t Simulations(const ffi::Buffer<ffi::U32>& state) {
  int64_t n = 1;
  auto dims = state.dimensions();
  for (size_t i = 0; i + 1 < dims.size(); ++i) n *= dims[i];
  return n;
}

Key MakeKey(int64_t model, int64_t n, int64_t threads, int64_t fields) {
  const int override_count = thread_override.load();
  const int64_t nthread = override_count > 0 ? override_count : threads;
  calls_by_threads[std::clamp<int64_t>(nthread, 0, kMaxThreads)].fetch_add(1);
  return Key(model, n, nthread, fields);
}

int OutputSize(const Stepper& s) {
  int size = 0;
  for (const auto& output : s.outputs) size += output.second;
  return size;
}

// the buffers' shapes are what the batch's model and outputs make (else a copy would overrun)
ffi::Error CheckShapes(const Stepper& s, int64_t n, int64_t state_width, int64_t ctrl_size,
                       int64_t floats_width, int64_t floats_expected) {
  const mjModel* m = mjb_model(s.batch);
  if (state_width != 2 * mjb_nstate(s.batch) || ctrl_size != n * m->nu || floats_width != floats_expected)
    return ffi::Error(ffi::ErrorCode::kInvalidArgument,
                      "buffer shapes do not fit the model: state width " + std::to_string(state_width) +
                      ", controls " + std::to_string(ctrl_size) + ", fields width " + std::to_string(floats_width));
  return ffi::Error::Success();
}

// float32 [n, width]: from column `start`, each output's values of every simulation
void PackOutputs(const Stepper& s, int64_t n, int64_t width, int64_t start, float* out) {
  for (const auto& [data, size] : s.outputs) {
    for (int64_t i = 0; i < n; ++i)
      for (int j = 0; j < size; ++j) out[i * width + start + j] = static_cast<float>(data[i * size + j]);
    start += size;
  }
}

// with exact contact forces: one simulation's step as Gymnasium takes it (frame_skip calls of
// mj_step, then mj_rnePostConstraint for cfrc_ext), run by mjb_apply on the batch's threads
struct ExactStepArgs {
  int frame_skip;
  int64_t fields, width, start;  // the selected fields, written from column `start` of floats
  float* floats;
  bool* warned;
};

void ExactStep(const mjModel* m, mjData* d, int sim, void* arg) {
  const auto* a = static_cast<const ExactStepArgs*>(arg);
  for (int k = 0; k < mjNWARNING; ++k) d->warning[k].number = 0;  // this thread's MjData serves many
  for (int i = 0; i < a->frame_skip; ++i) mj_step(m, d);
  mj_rnePostConstraint(m, d);
  bool warned = false;
  for (int k = 0; k < mjNWARNING; ++k) warned |= d->warning[k].number > 0;
  a->warned[sim] = warned;
  const mjtNum* sources[kNumFields] = {d->xpos, d->xipos, d->cinert, d->cvel, d->cfrc_ext, d->qfrc_actuator};
  const int sizes[kNumFields] = {3 * m->nbody, 3 * m->nbody, 10 * m->nbody, 6 * m->nbody, 6 * m->nbody, m->nv};
  float* out = a->floats + sim * a->width + a->start;
  for (int k = 0; k < kNumFields; ++k) {
    if (!(a->fields >> k & 1)) continue;
    for (int j = 0; j < sizes[k]; ++j) *out++ = static_cast<float>(sources[k][j]);
  }
}

// the step of every simulation: mjb_step, or with `exact` ExactStep through mjb_apply
ffi::Error StepAll(bool exact, int64_t model, int64_t threads, int64_t fields, int64_t frame_skip,
                   ffi::Buffer<ffi::U32> state, ffi::Buffer<ffi::F32> ctrl,
                   ffi::ResultBuffer<ffi::U32> state_out, ffi::ResultBuffer<ffi::F32> floats,
                   ffi::ResultBuffer<ffi::PRED> fault) {
  DefaultFloatMode float_mode;
  const int64_t n = Simulations(state);
  if (n == 0) return ffi::Error::Success();
  const Key key = MakeKey(model, n, threads, fields | (exact ? kExactBit : 0));
  Stepper s;
  if (ffi::Error e = Take(key, &s); e.failure()) return e;
  const mjModel* m = mjb_model(s.batch);
  const int nstate = mjb_nstate(s.batch), nu = m->nu, nq = m->nq, nv = m->nv;
  const int64_t width = floats->dimensions().back();
  const bool results_fit = floats->element_count() == n * width && fault->element_count() == n &&
                           state_out->element_count() == state.element_count();
  if (ffi::Error e = CheckShapes(s, n, state.dimensions().back(), ctrl.element_count(),
                                 results_fit ? width : -1, nq + nv + OutputSize(s)); e.failure()) {
    Give(key, s);
    return e;
  }
  mjtNum* rows = mjb_state(s.batch);
  std::memcpy(rows, state.typed_data(), sizeof(mjtNum) * n * nstate);
  const size_t c0 = mjb_stateComponent(s.batch, mjSTATE_CTRL, nullptr) - rows;
  const size_t q0 = mjb_stateComponent(s.batch, mjSTATE_QPOS, nullptr) - rows;
  const size_t v0 = mjb_stateComponent(s.batch, mjSTATE_QVEL, nullptr) - rows;
  const float* u = ctrl.typed_data();
  std::vector<mjtNum> time_before(n);
  for (int64_t i = 0; i < n; ++i) {
    time_before[i] = rows[i * nstate];
    for (int j = 0; j < nu; ++j) rows[i * nstate + c0 + j] = u[i * nu + j];
  }
  // the counters persist per slot and MuJoCo's auto-reset sets them to 1: count this call's only
  mjWarningStat* warning = mjb_warning(s.batch);
  std::memset(warning, 0, sizeof(mjWarningStat) * n * mjNWARNING);
  float* f = floats->typed_data();
  std::unique_ptr<bool[]> warned(new bool[n]());
  if (exact) {
    ExactStepArgs args{static_cast<int>(frame_skip), fields, width, nq + nv, f, warned.get()};
    mjb_apply(s.batch, nullptr, 0, ExactStep, &args, 1);
  } else {
    mjb_step(s.batch, nullptr, 0, static_cast<int>(frame_skip), mjSTAGE_NONE);
  }
  const int* status = mjb_status(s.batch);
  std::memcpy(state_out->typed_data(), rows, sizeof(mjtNum) * n * nstate);
  bool* out = fault->typed_data();
  for (int64_t i = 0; i < n; ++i) {
    const mjtNum* r = rows + i * nstate;
    for (int j = 0; j < nq; ++j) f[i * width + j] = static_cast<float>(r[q0 + j]);
    for (int j = 0; j < nv; ++j) f[i * width + nq + j] = static_cast<float>(r[v0 + j]);
    bool bad = status[i] != 0 || r[0] <= time_before[i] || warned[i];  // raised, reset, warned
    for (int k = 0; k < mjNWARNING; ++k) bad |= warning[i * mjNWARNING + k].number > 0;
    out[i] = bad;
  }
  if (!exact) PackOutputs(s, n, width, nq + nv, f);
  Give(key, s);
  return ffi::Error::Success();
}

ffi::Error Step(int64_t model, int64_t threads, int64_t fields, int64_t frame_skip,
                ffi::Buffer<ffi::U32> state, ffi::Buffer<ffi::F32> ctrl,
                ffi::ResultBuffer<ffi::U32> state_out, ffi::ResultBuffer<ffi::F32> floats,
                ffi::ResultBuffer<ffi::PRED> fault) {
  return StepAll(false, model, threads, fields, frame_skip, state, ctrl, state_out, floats, fault);
}

ffi::Error StepExact(int64_t model, int64_t threads, int64_t fields, int64_t frame_skip,
                     ffi::Buffer<ffi::U32> state, ffi::Buffer<ffi::F32> ctrl,
                     ffi::ResultBuffer<ffi::U32> state_out, ffi::ResultBuffer<ffi::F32> floats,
                     ffi::ResultBuffer<ffi::PRED> fault) {
  return StepAll(true, model, threads, fields, frame_skip, state, ctrl, state_out, floats, fault);
}

ffi::Error Forward(int64_t model, int64_t threads, int64_t fields,
                   ffi::Buffer<ffi::U32> state, ffi::ResultBuffer<ffi::F32> floats) {
  DefaultFloatMode float_mode;
  const int64_t n = Simulations(state);
  if (n == 0) return ffi::Error::Success();
  const Key key = MakeKey(model, n, threads, fields);
  Stepper s;
  if (ffi::Error e = Take(key, &s); e.failure()) return e;
  const int64_t width = floats->dimensions().back();
  const bool results_fit = floats->element_count() == n * width;
  if (ffi::Error e = CheckShapes(s, n, state.dimensions().back(), n * mjb_model(s.batch)->nu,
                                 results_fit ? width : -1, OutputSize(s)); e.failure()) {
    Give(key, s);
    return e;
  }
  std::memcpy(mjb_state(s.batch), state.typed_data(), sizeof(mjtNum) * n * mjb_nstate(s.batch));
  const int failed = mjb_forward(s.batch, nullptr, 0, mjSTAGE_VEL);
  std::string error;
  for (int64_t i = 0; failed && i < n && error.empty(); ++i)
    if (mjb_status(s.batch)[i]) error = "mjb_forward, simulation " + std::to_string(i) + ": " + mjb_error(s.batch, i);
  PackOutputs(s, n, width, 0, floats->typed_data());
  Give(key, s);
  if (!error.empty()) return ffi::Error(ffi::ErrorCode::kInternal, error);
  return ffi::Error::Success();
}

}  // namespace

extern "C" {

// MuJoCo threads of every call from now on (0: each call's `threads` attribute)
void mjx_race_set_threads(int n) { thread_override.store(n); }

// calls so far that ran on n MuJoCo threads (n >= kMaxThreads counted together)
int64_t mjx_race_calls(int n) { return calls_by_threads[std::clamp(n, 0, kMaxThreads)].load(); }

// free batches of a model key (for tests)
int64_t mjx_race_batches(int64_t key) {
  std::lock_guard<std::mutex> lock(pool_mutex);
  int64_t count = 0;
  for (const auto& [k, free] : pool) count += std::get<0>(k) == key ? free.size() : 0;
  return count;
}

// frees the batches of a model key (when no CPhysics of it is left, so none of its calls runs)
void mjx_race_release(int64_t key) {
  std::lock_guard<std::mutex> lock(pool_mutex);
  for (auto it = pool.begin(); it != pool.end();) {
    if (std::get<0>(it->first) != key) { ++it; continue; }
    for (auto& s : it->second) mjb_deleteBatch(s.batch);
    it = pool.erase(it);
  }
}

// makes `key` name a copy of m in this process (the first model registered under a key stays)
void mjx_race_register(int64_t key, const mjModel* m) {
  std::lock_guard<std::mutex> lock(pool_mutex);
  if (!models.count(key)) models[key] = mj_copyModel(nullptr, m);
}

}  // extern "C"

XLA_FFI_DEFINE_HANDLER_SYMBOL(MjxRaceStep, Step,
    ffi::Ffi::Bind().Attr<int64_t>("model").Attr<int64_t>("threads")
        .Attr<int64_t>("fields").Attr<int64_t>("frame_skip")
        .Arg<ffi::Buffer<ffi::U32>>().Arg<ffi::Buffer<ffi::F32>>()
        .Ret<ffi::Buffer<ffi::U32>>().Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::PRED>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(MjxRaceStepExact, StepExact,
    ffi::Ffi::Bind().Attr<int64_t>("model").Attr<int64_t>("threads")
        .Attr<int64_t>("fields").Attr<int64_t>("frame_skip")
        .Arg<ffi::Buffer<ffi::U32>>().Arg<ffi::Buffer<ffi::F32>>()
        .Ret<ffi::Buffer<ffi::U32>>().Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::PRED>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(MjxRaceForward, Forward,
    ffi::Ffi::Bind().Attr<int64_t>("model").Attr<int64_t>("threads")
        .Attr<int64_t>("fields")
        .Arg<ffi::Buffer<ffi::U32>>().Ret<ffi::Buffer<ffi::F32>>());
