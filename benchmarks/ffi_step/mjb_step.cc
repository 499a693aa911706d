// A prototype of the `c` backend's step as an XLA FFI custom call straight into MuJoCo's C batch
// API (mjbatch.h, shipped in the mujoco wheel): no Python per step. benchmarks/ffi_step.py
// builds it with g++ and times it beside raw mujoco.batch and the pure_callback backend. It
// returns the state rows, qpos and qvel packed as float32, and the faults (the fields Hopper,
// Walker2d and HalfCheetah read); not yet the backend.
#include <atomic>
#include <cstring>
#include <map>
#include <mutex>
#include <tuple>
#include <vector>
#include <mujoco/mujoco.h>
#include <mujoco/mjbatch.h>
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
static std::mutex mu;
static std::map<std::tuple<intptr_t, int64_t, int64_t>, std::vector<mjBatch*>> pool;
static std::atomic<int> override_threads{0};
extern "C" void mjffi_set_threads(int n) { override_threads.store(n); }

static mjBatch* take(const mjModel* m, int64_t n, int64_t nthread) {
  auto key = std::make_tuple((intptr_t)m, n, nthread);
  {
    std::lock_guard<std::mutex> lock(mu);
    auto& v = pool[key];
    if (!v.empty()) { mjBatch* b = v.back(); v.pop_back(); return b; }
  }
  mjBatchConfig cfg; mjb_defaultConfig(&cfg); cfg.nthread = (int)nthread;
  char err[512];
  return mjb_makeBatch(m, (int)n, &cfg, err, sizeof(err));
}
static void give(const mjModel* m, int64_t n, int64_t nthread, mjBatch* b) {
  std::lock_guard<std::mutex> lock(mu);
  pool[std::make_tuple((intptr_t)m, n, nthread)].push_back(b);
}

static ffi::Error Step(int64_t model, int64_t frame_skip, int64_t threads,
                       ffi::Buffer<ffi::U32> state, ffi::Buffer<ffi::F32> ctrl,
                       ffi::ResultBuffer<ffi::U32> state_out, ffi::ResultBuffer<ffi::F32> floats,
                       ffi::ResultBuffer<ffi::PRED> fault) {
  const mjModel* m = reinterpret_cast<const mjModel*>(model);
  auto dims = state.dimensions();
  int64_t n = 1;
  for (size_t i = 0; i + 1 < dims.size(); ++i) n *= dims[i];
  int ov = override_threads.load();
  int64_t nthread = ov > 0 ? ov : threads;
  mjBatch* b = take(m, n, nthread);
  if (!b) return ffi::Error(ffi::ErrorCode::kInternal, "mjb_makeBatch failed");
  const int nstate = mjb_nstate(b), nu = m->nu, nq = m->nq, nv = m->nv;
  mjtNum* rows = mjb_state(b);
  std::memcpy(rows, state.typed_data(), sizeof(mjtNum) * n * nstate);
  mjtNum* c0 = mjb_stateComponent(b, mjSTATE_CTRL, nullptr);
  mjtNum* q0 = mjb_stateComponent(b, mjSTATE_QPOS, nullptr);
  mjtNum* v0 = mjb_stateComponent(b, mjSTATE_QVEL, nullptr);
  const size_t coff = c0 - rows, qoff = q0 - rows, voff = v0 - rows;
  const float* u = ctrl.typed_data();
  std::vector<mjtNum> t0(n);
  for (int64_t i = 0; i < n; ++i) {
    t0[i] = rows[i * nstate];
    for (int j = 0; j < nu; ++j) rows[i * nstate + coff + j] = u[i * nu + j];
  }
  mjWarningStat* w = mjb_warning(b);
  std::memset(w, 0, sizeof(mjWarningStat) * n * mjNWARNING);
  mjb_step(b, nullptr, 0, (int)frame_skip, 0);
  const int* status = mjb_status(b);
  std::memcpy(state_out->typed_data(), rows, sizeof(mjtNum) * n * nstate);
  float* f = floats->typed_data();
  bool* fl = fault->typed_data();
  for (int64_t i = 0; i < n; ++i) {
    const mjtNum* r = rows + i * nstate;
    for (int j = 0; j < nq; ++j) f[i * (nq + nv) + j] = (float)r[qoff + j];
    for (int j = 0; j < nv; ++j) f[i * (nq + nv) + nq + j] = (float)r[voff + j];
    bool bad = status[i] != 0 || r[0] <= t0[i];
    for (int k = 0; k < mjNWARNING; ++k) bad |= w[i * mjNWARNING + k].number > 0;
    fl[i] = bad;
  }
  give(m, n, nthread, b);
  return ffi::Error::Success();
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(MjbStep, Step,
    ffi::Ffi::Bind().Attr<int64_t>("model").Attr<int64_t>("frame_skip").Attr<int64_t>("threads")
        .Arg<ffi::Buffer<ffi::U32>>().Arg<ffi::Buffer<ffi::F32>>()
        .Ret<ffi::Buffer<ffi::U32>>().Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::PRED>>());
