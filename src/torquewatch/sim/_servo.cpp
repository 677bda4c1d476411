// The simulated arm's servo at the physics rate, compiled: n MuJoCo steps per call, with the controller of
// torquewatch.sim.simulator.ArmSimulator (its Python `step` is the reference this loop is tested against,
// sample for sample):
//   setpoint    s_k = setpoints[min(index, M - 1)], index += 1 per step
//   integral    i += ki_dt (s_k - q), clamped to +-integral_limit (anti-windup), in every mode
//   position    ctrl[:nq] = s_k (MuJoCo's position actuators: PD), ctrl[nq:] = g_nominal(q) - spring_model(q) + i
//   torque      ctrl[nq:] = g_nominal(q) - spring_model(q) + torque_command (PD gains are zeroed by Python)
//   disabled    ctrl[:] = 0
//   forces      qfrc_applied = the arm's own spring on its spring joints + point forces (pushes: constant, world
//               frame; holds: a spring-damper to an anchor with slack, saturating), until each one's end time
// MuJoCo is the one linked by the `mujoco` Python package (its headers and library); the model and data are the
// Python objects' own (their `_address`), which must outlive this object.
#include <mujoco/mujoco.h>

#include <mutex>
#include <string>

#include "../_chain.hpp"

namespace {

// MuJoCo calls its timer callback mjcb_time at every stage of a step (the profiler's mjData.timer), and the Python
// bindings install one (a clock_gettime) when an MjData is created and none is set: about 7 % of this loop's step
// went to reading a clock no one reads. While any servo loop runs the callback is suspended (the first loop in
// saves it, the last one out restores it, unless another callback was installed meanwhile); mjData.timer then
// counts these steps without their durations. The callback is one pointer for the process: other threads'
// MuJoCo steps are not timed meanwhile either (a step straddling the switch gets a meaningless duration).
std::mutex timer_mutex;            // guards the three below
int timer_suspensions = 0;         // servo loops running
mjfTime timer_saved = nullptr;     // the callback they suspended

class TimerSuspended {
 public:
  TimerSuspended() {
    std::lock_guard<std::mutex> lock(timer_mutex);
    if (timer_suspensions++ == 0) {
      timer_saved = mjcb_time;
      mjcb_time = nullptr;
    }
  }
  ~TimerSuspended() {
    std::lock_guard<std::mutex> lock(timer_mutex);
    if (--timer_suspensions == 0 && mjcb_time == nullptr) mjcb_time = timer_saved;
  }
  TimerSuspended(const TimerSuspended&) = delete;
  TimerSuspended& operator=(const TimerSuspended&) = delete;
};

using In1i = Array<const int32_t, 1>;
using Out1u8 = Array<uint8_t, 1>;

constexpr double kContactOnN = 1.0;  // sim.simulator.CONTACT_ON_N

struct Spring {  // sim.simulator.GeometricSpring
  double stiffness, lever_a, lever_b, free_length, angle_offset;
  double torque(double angle) const {
    const double psi = angle - angle_offset;
    const double a = lever_a, b = lever_b;
    const double length = std::sqrt(a * a + b * b - 2.0 * a * b * std::cos(psi));
    return -stiffness * (length - free_length) * a * b * std::sin(psi) / length;
  }
};

Spring make_spring(const In1& p) {
  if (p.shape(0) != 5) throw std::invalid_argument("spring: expected 5 parameters");
  return Spring{p(0), p(1), p(2), p(3), p(4)};
}

enum Mode : int { kPosition = 0, kTorque = 1, kDisabled = 2 };

class ServoLoop {
 public:
  ServoLoop(uintptr_t model, uintptr_t data, double dt, In3 R, In2 p, In1 mass, In2 com, In3 inertia, In1 armature,
            In1 gravity, In1 ki_dt, In1 integral_limit, bool integral_on, In1i spring_joints, In1 true_spring,
            In1 model_spring)
      : m_(reinterpret_cast<const mjModel*>(model)),
        d_(reinterpret_cast<mjData*>(data)),
        ch_(make_chain(R, p, mass, com, inertia, armature, gravity)),
        integral_on_(integral_on),
        dt_(dt) {
    nq_ = ch_.nq;
    if (m_->nq != nq_ || m_->nv != nq_ || m_->nu != 2 * nq_)
      throw std::invalid_argument("model: expected nq = nv = nq of the chain and nu = 2 nq (servo + torque)");
    if (ki_dt.shape(0) != static_cast<size_t>(nq_) || integral_limit.shape(0) != static_cast<size_t>(nq_))
      throw std::invalid_argument("ki_dt, integral_limit: expected nq values");
    for (int j = 0; j < nq_; ++j) {
      ki_dt_[j] = ki_dt(j);
      integral_limit_[j] = integral_limit(j);
    }
    for (size_t k = 0; k < spring_joints.shape(0); ++k) {
      const int j = spring_joints(k);
      if (j < 0 || j >= nq_) throw std::invalid_argument("spring_joints: joint index out of range");
      spring_joints_.push_back(j);
    }
    if (!spring_joints_.empty()) {
      true_spring_ = make_spring(true_spring);
      model_spring_ = make_spring(model_spring);
    }
    jacp_.assign(3 * static_cast<size_t>(m_->nv), 0.0);
  }

  // What the loop runs on, kept (the arrays are Python's own, referenced here) until the next call: the setpoints
  // (M, nq) rad, the torque command (nq,) N·m, the integral (nq,) N·m updated in place, and the point forces (K
  // of them): body (K,), point_local, push_force, anchor (K, 3), until, is_hold, stiffness, damping, max_force,
  // slack (K,); last_force, last_point (K, 3) and touching (K,) are written as they are applied.
  void configure(In2 setpoints, In1 torque_command, Out1 integral, In1i body, In2 point_local, In2 push_force,
                 In2 anchor, In1 until, In1i is_hold, In1 stiffness, In1 damping, In1 max_force, In1 slack,
                 Out2 last_force, Out2 last_point, Out1u8 touching) {
    refuse_while_running("configure");
    const size_t nq = static_cast<size_t>(nq_), k = body.shape(0);
    if (setpoints.shape(0) < 1 || setpoints.shape(1) != nq) throw std::invalid_argument("setpoints: expected (M >= 1, nq)");
    if (torque_command.shape(0) != nq || integral.shape(0) != nq)
      throw std::invalid_argument("torque_command, integral: expected nq values");
    for (size_t n : {point_local.shape(0), push_force.shape(0), anchor.shape(0), until.shape(0), is_hold.shape(0),
                     stiffness.shape(0), damping.shape(0), max_force.shape(0), slack.shape(0), last_force.shape(0),
                     last_point.shape(0), touching.shape(0)})
      if (n != k) throw std::invalid_argument("point forces: expected K entries in every array");
    for (size_t n : {point_local.shape(1), push_force.shape(1), anchor.shape(1), last_force.shape(1),
                     last_point.shape(1)})
      if (n != 3) throw std::invalid_argument("point forces: expected (K, 3) vectors");
    for (size_t i = 0; i < k; ++i)
      if (body(i) < 0 || body(i) >= m_->nbody) throw std::invalid_argument("body: index out of range");
    setpoints_ = std::move(setpoints);
    torque_command_ = std::move(torque_command);
    integral_ = std::move(integral);
    forces_ = Forces{std::move(body), std::move(point_local), std::move(push_force), std::move(anchor),
                     std::move(until), std::move(is_hold), std::move(stiffness), std::move(damping),
                     std::move(max_force), std::move(slack), std::move(last_force), std::move(last_point),
                     std::move(touching)};
    configured_ = true;
  }

  // The sensors (sim.simulator.ArmSimulator.measure): encoder resolution (rad, 0: exact), the torque sensors'
  // offset (nq,) N·m and drift (nq,) N·m (advanced in place: drift = decay drift + gain z), and the arrays the
  // readings are written to, q_out (rad), qd_out (rad/s), tau_out (N·m), (nq,) each.
  void sensors(double resolution, In1 offset, Out1 drift, double drift_decay, double drift_gain, bool has_drift,
               Out1 q_out, Out1 qd_out, Out1 tau_out) {
    refuse_while_running("sensors");
    const size_t nq = static_cast<size_t>(nq_);
    for (size_t n : {offset.shape(0), drift.shape(0), q_out.shape(0), qd_out.shape(0), tau_out.shape(0)})
      if (n != nq) throw std::invalid_argument("sensors: expected nq values in every array");
    sensors_ = Sensors{resolution,   std::move(offset), std::move(drift), drift_decay, drift_gain,
                       has_drift,    std::move(q_out),  std::move(qd_out), std::move(tau_out)};
    sensors_set_ = true;
  }

  // n physics steps from step counter `step` (time step * dt) and setpoint `index` in `mode`; then, when `noise`
  // has rows (velocity rad/s, [the drift's unit innovation,] torque N·m; (2 or 3, nq)), the sensors' reading of
  // the final state. Returns the number of steps run.
  int64_t run(int64_t n, int64_t step, int64_t index, int mode, In2 noise) {
    if (!configured_) throw std::runtime_error("configure() first");
    const bool read = noise.shape(0) > 0;
    if (read && (!sensors_set_ || noise.shape(1) != static_cast<size_t>(nq_) ||
                 noise.shape(0) != (sensors_.has_drift ? 3u : 2u)))
      throw std::invalid_argument("noise: expected (3 with a drift, else 2, nq) after sensors()");
    if (mode < kPosition || mode > kDisabled) throw std::invalid_argument("mode: expected 0, 1 or 2");
    const int nq = nq_;
    const int64_t n_setpoints = static_cast<int64_t>(setpoints_.shape(0));
    const double* sp_all = setpoints_.data();
    double* integ = integral_.data();
    const double* tcmd = torque_command_.data();
    double* qpos = d_->qpos;
    double* ctrl = d_->ctrl;
    refuse_while_running("run");
    running_ = true;  // set and cleared with the GIL held (the guard outlives the release below)
    const struct Clear {
      bool& flag;
      ~Clear() { flag = false; }
    } clear{running_};
    nb::gil_scoped_release release;
    const TimerSuspended no_timer;
    double qb[kMaxJoints][1] = {}, cs[kMaxJoints][1], sn[kMaxJoints][1], tb[kMaxJoints][1];  // one configuration
    for (int64_t s = 0; s < n; ++s, ++step, ++index) {
      const double* sp = sp_all + std::min(index, n_setpoints - 1) * nq;
      if (integral_on_) {
        for (int j = 0; j < nq; ++j) {
          const double v = integ[j] + ki_dt_[j] * (sp[j] - qpos[j]);
          integ[j] = std::max(std::min(v, integral_limit_[j]), -integral_limit_[j]);
        }
      }
      if (mode == kDisabled) {
        for (int a = 0; a < m_->nu; ++a) ctrl[a] = 0.0;
      } else {
        // feed-forward: the nominal model's gravity (one lane) less the controller's spring model
        for (int j = 0; j < nq; ++j) qb[j][0] = qpos[j];
        sincos_block<1>(nq, qb, cs, sn);
        gravity_block<1>(ch_, cs, sn, tb);
        for (int j : spring_joints_) tb[j][0] -= model_spring_.torque(qpos[j]);
        const double* extra = mode == kPosition ? integ : tcmd;
        if (mode == kPosition)
          for (int j = 0; j < nq; ++j) ctrl[j] = sp[j];
        for (int j = 0; j < nq; ++j) ctrl[nq + j] = tb[j][0] + extra[j];
      }
      apply_forces(static_cast<double>(step) * dt_);
      // right after sense() on this very state the position and velocity stages are done: only the rest of it
      if (s == 0 && sensed_state_unchanged())
        mj_step2(m_, d_);
      else
        mj_step(m_, d_);
      sensed_ = false;
    }
    if (read) {
      sense();
      read_sensors(noise.data());
    }
    return n;
  }

 private:
  // MuJoCo's forward dynamics of this state as far as the sensors and the truth need them: positions, velocities
  // and the actuators (qfrc_actuator: the measured torque); all of mj_forward when there is a contact (its force
  // comes from the constraint solver). The next mj_step computes everything again from the state, which this
  // leaves unchanged (the solver's warm start is set by integration only).
  void sense() {
    mj_fwdPosition(m_, d_);
    if (d_->ncon > 0) {
      mj_forward(m_, d_);
    } else {
      mj_fwdVelocity(m_, d_);
      mj_fwdActuation(m_, d_);
    }
    std::memcpy(sensed_qpos_, d_->qpos, sizeof(double) * nq_);
    std::memcpy(sensed_qvel_, d_->qvel, sizeof(double) * nq_);
    sensed_ = true;
  }

  bool sensed_state_unchanged() const {
    return sensed_ && std::memcmp(sensed_qpos_, d_->qpos, sizeof(double) * nq_) == 0 &&
           std::memcmp(sensed_qvel_, d_->qvel, sizeof(double) * nq_) == 0;
  }

  // the reading (the order of operations of the Python it replaced: the same values to the last bit)
  void read_sensors(const double* noise) {
    Sensors& z = sensors_;
    const int nq = nq_;
    double* drift = z.drift.data();
    const double* torque_noise = noise + (z.has_drift ? 2 : 1) * nq;
    for (int j = 0; j < nq; ++j) {
      const double q = d_->qpos[j];
      z.q_out(j) = z.resolution > 0 ? std::nearbyint(q / z.resolution) * z.resolution : q;  // half to even
      z.qd_out(j) = d_->qvel[j] + noise[j];
      if (z.has_drift) drift[j] = z.drift_decay * drift[j] + z.drift_gain * noise[nq + j];
      z.tau_out(j) = d_->qfrc_actuator[j] + z.offset(j) + drift[j] + torque_noise[j];
    }
  }

  void apply_forces(double t) {
    Forces& f = forces_;
    const size_t k_forces = f.body.shape(0);
    double* qfrc = d_->qfrc_applied;
    for (int i = 0; i < m_->nv; ++i) qfrc[i] = 0.0;
    for (int j : spring_joints_) qfrc[j] = true_spring_.torque(d_->qpos[j]);
    const mjtNum zero[3] = {0.0, 0.0, 0.0};
    for (size_t k = 0; k < k_forces; ++k) {
      if (!(t < f.until(k))) continue;  // ended
      const int b = f.body(k);
      const double* xpos = d_->xpos + 3 * b;
      const double* xmat = d_->xmat + 9 * b;
      double point[3], force[3];
      for (int r = 0; r < 3; ++r)
        point[r] = xpos[r] + (xmat[3 * r] * f.point_local(k, 0) + xmat[3 * r + 1] * f.point_local(k, 1) +
                              xmat[3 * r + 2] * f.point_local(k, 2));
      if (f.is_hold(k)) {
        mj_jac(m_, d_, jacp_.data(), nullptr, point, b);
        double velocity[3], offset[3];
        for (int r = 0; r < 3; ++r) {
          double v = 0.0;
          for (int i = 0; i < m_->nv; ++i) v += jacp_[r * m_->nv + i] * d_->qvel[i];
          velocity[r] = v;
          offset[r] = point[r] - f.anchor(k, r);
        }
        const double distance = std::sqrt(offset[0] * offset[0] + offset[1] * offset[1] + offset[2] * offset[2]);
        if (distance <= f.slack(k)) {
          force[0] = force[1] = force[2] = 0.0;
        } else {
          for (int r = 0; r < 3; ++r)
            force[r] = -f.stiffness(k) * (distance - f.slack(k)) * offset[r] / distance - f.damping(k) * velocity[r];
        }
        const double magnitude = std::sqrt(force[0] * force[0] + force[1] * force[1] + force[2] * force[2]);
        if (magnitude > f.max_force(k)) {
          const double scale = f.max_force(k) / magnitude;
          for (double& component : force) component *= scale;
        }
      } else {
        for (int r = 0; r < 3; ++r) force[r] = f.push_force(k, r);
      }
      for (int r = 0; r < 3; ++r) {
        f.last_force(k, r) = force[r];
        f.last_point(k, r) = point[r];
      }
      if (std::sqrt(force[0] * force[0] + force[1] * force[1] + force[2] * force[2]) > kContactOnN) f.touching(k) = 1;
      mj_applyFT(m_, d_, force, zero, point, b, qfrc);
    }
  }

  struct Forces {
    In1i body;
    In2 point_local, push_force, anchor;
    In1 until;
    In1i is_hold;
    In1 stiffness, damping, max_force, slack;
    Out2 last_force, last_point;
    Out1u8 touching;
  };

  struct Sensors {
    double resolution;
    In1 offset;
    Out1 drift;
    double drift_decay, drift_gain;
    bool has_drift;
    Out1 q_out, qd_out, tau_out;
  };

  // run() steps without the GIL, on these arrays and this MjData: another thread's configure(), sensors() or run()
  // on the same loop meanwhile is refused, not raced
  void refuse_while_running(const char* call) const {
    if (running_) throw std::runtime_error(std::string(call) + "(): this servo loop is running on another thread");
  }

  const mjModel* m_;
  mjData* d_;
  bool running_ = false;
  Chain ch_;
  int nq_ = 0;
  bool integral_on_;
  double ki_dt_[kMaxJoints] = {}, integral_limit_[kMaxJoints] = {};
  std::vector<int> spring_joints_;
  Spring true_spring_{}, model_spring_{};
  std::vector<double> jacp_;
  double dt_;
  bool configured_ = false;
  In2 setpoints_;
  In1 torque_command_;
  Out1 integral_;
  Forces forces_;
  Sensors sensors_{};
  bool sensors_set_ = false;
  bool sensed_ = false;
  double sensed_qpos_[kMaxJoints] = {}, sensed_qvel_[kMaxJoints] = {};
};

}  // namespace

NB_MODULE(_servo, m) {
  m.doc() = "The simulated arm's servo loop, compiled (use torquewatch.sim.ArmSimulator).";
  nb::class_<ServoLoop>(m, "ServoLoop")
      .def(nb::init<uintptr_t, uintptr_t, double, In3, In2, In1, In2, In3, In1, In1, In1, In1, bool, In1i, In1, In1>(),
           nb::arg("model"), nb::arg("data"), nb::arg("dt"), nb::arg("placement_rotation"), nb::arg("placement_translation"),
           nb::arg("mass"), nb::arg("com"), nb::arg("inertia_origin"), nb::arg("armature"), nb::arg("gravity"),
           nb::arg("ki_dt"), nb::arg("integral_limit"), nb::arg("integral_on"), nb::arg("spring_joints"),
           nb::arg("true_spring"), nb::arg("model_spring"))
      .def("configure", &ServoLoop::configure, nb::arg("setpoints"), nb::arg("torque_command"),
           nb::arg("integral"), nb::arg("body"), nb::arg("point_local"), nb::arg("push_force"), nb::arg("anchor"),
           nb::arg("until"), nb::arg("is_hold"), nb::arg("stiffness"), nb::arg("damping"), nb::arg("max_force"),
           nb::arg("slack"), nb::arg("last_force"), nb::arg("last_point"), nb::arg("touching"))
      .def("sensors", &ServoLoop::sensors, nb::arg("resolution"), nb::arg("offset"), nb::arg("drift"),
           nb::arg("drift_decay"), nb::arg("drift_gain"), nb::arg("has_drift"), nb::arg("q_out"), nb::arg("qd_out"),
           nb::arg("tau_out"))
      .def("run", &ServoLoop::run, nb::arg("n"), nb::arg("step"), nb::arg("index"), nb::arg("mode"),
           nb::arg("noise"));
  nb::set_leak_warnings(false);  // objects alive at interpreter exit (module globals) are not leaks
}
