// Batched rigid-body kernels for serial chains of revolute joints, vectorized over configurations.
//
// Layout: every joint axis is folded into its placement at model-build time (Python side), so each
// joint turns about its own local z. Configurations are processed in blocks of kBlock lanes held in
// structure-of-arrays form ([joint][lane]); every inner loop runs over lanes and is `omp simd`.
//
// Arguments are C-contiguous arrays of the declared dtype (_arrays.hpp: inputs converted, outputs refused); each
// entry point checks the shapes it reads, and gravity and RNEA report NaN or inf (tested on the exponent bits:
// fast-math code does not see NaN). torquewatch.kernels turns a refusal into an InputError that names the field.
#include "_chain.hpp"

namespace {

class ChainKernels {
 public:
  ChainKernels(In3 R, In2 p, In1 mass, In2 com, In3 inertia, In1 armature, In1 gravity)
      : ch_(make_chain(R, p, mass, com, inertia, armature, gravity)) {}

  int nq() const { return ch_.nq; }

  // The generalized-momentum observer's terms at one state (q, qd) (nq,) each:
  //   momentum_out = M(q) qd,   coriolis_gravity_out = C(q, qd)^T qd - g(q)
  // with C^T qd = dM/dt qd - C qd (M' = C + C^T for the Christoffel C, as Pinocchio's computeCoriolisMatrix):
  // M qd and its time derivative along qd are Newton-Euler without gravity at (q + eps qd, 0, qd), in dual numbers;
  // C qd is Newton-Euler without gravity at (q, qd, 0).
  void momentum_terms(In1 q, In1 qd, Out1 momentum_out, Out1 coriolis_gravity_out) const {
    const int nq = ch_.nq;
    for (const auto* a : {&q, &qd})
      if (a->shape(0) != static_cast<size_t>(nq)) throw std::invalid_argument("q, qd: expected nq values");
    if (momentum_out.shape(0) != static_cast<size_t>(nq) || coriolis_gravity_out.shape(0) != static_cast<size_t>(nq))
      throw std::invalid_argument("out: expected nq values");
    observer_terms(q.data(), qd.data(), momentum_out.data(), coriolis_gravity_out.data());
  }

  // ---- the joint-torque detectors' per-sample updates (torquewatch.detect.momentum_observer / residual) -----
  // Each is one sample of the detector's estimate of the external joint torque, then the shared tail of
  // JointTorqueDetector._step: the slowly drifting bias (when `adapting`), and the two levels' scores. The state
  // (rows of `state`) is updated in place; external_out = tau_ext estimate less the bias, predicted_out = the
  // model's torque less the bias (N·m). Returns (score, over_contact): max_j |external_j| / threshold_j of the
  // collision level, and whether some |external_j| exceeds the contact level's threshold; (NaN, False) with
  // nothing changed when q, qd, tau or q_cmd holds NaN or inf
  // (the caller names the field). `terms` (nq, 7): damping, Coulomb friction, sensor offset and the parallel
  // spring's four coefficients (Robot.sensor_torque_terms); `thresholds` (2, nq): collision, contact level.
  // settings: the detector's gains (below). The Python updates are these functions' reference (the tests).

  // Momentum observer. state rows: 0 p_{k-1} = M q̇, 1 beta_{k-1}, 2 r, 3 the q̇ used, 4 q_{k-1}, 5 the low-passed
  // drive (velocity_filter > 0), 6 bias.
  // settings: gain K_O (1/s), velocity_filter (s, 0: none), bias_time (s, 0: none), bias_limit (N·m).
  nb::tuple momentum_observer_step(In1 q, In1 qd, bool has_qd, In1 tau, In1 q_cmd, double dt, In2 terms,
                                   In2 thresholds, In1 settings, bool adapting, Out2 state, Out1 external_out,
                                   Out1 predicted_out) const {
    const int nq = check_step_shapes(q, qd, tau, q_cmd, terms, thresholds, settings, 4, state, 7, external_out,
                                     predicted_out);
    if (!finite_sample(nq, q, qd, tau, q_cmd)) return not_finite();
    double* st = state.data();
    double *p_prev = st, *beta_prev = st + nq, *r = st + 2 * nq, *qd_used = st + 3 * nq, *q_prev = st + 4 * nq;
    double* drive_f = st + 5 * nq;
    const double gain = settings(0), velocity_filter = settings(1);
    double velocity[kMaxJoints];
    for (int j = 0; j < nq; ++j) velocity[j] = qd_used[j] = has_qd ? qd(j) : (q(j) - q_prev[j]) / dt;
    double momentum[kMaxJoints], beta[kMaxJoints];
    momentum_and_beta(q, velocity, tau, terms, momentum, beta);
    const double a = 1.0 - std::exp(-gain * dt);
    const double a_drive = velocity_filter > 0.0 ? 1.0 - std::exp(-dt / velocity_filter) : 1.0;
    double* external = external_out.data();
    double* predicted = predicted_out.data();
    for (int j = 0; j < nq; ++j) {
      double drive = (momentum[j] - p_prev[j]) / dt - 0.5 * (beta[j] + beta_prev[j]);
      if (velocity_filter > 0.0) drive = drive_f[j] = drive_f[j] + a_drive * (drive - drive_f[j]);
      r[j] = r[j] + a * (drive - r[j]);
      p_prev[j] = momentum[j];
      beta_prev[j] = beta[j];
      q_prev[j] = q(j);
      external[j] = r[j];
      predicted[j] = tau(j) + r[j];  // tau = p' - C^T qd + g + friction - tau_ext, so the model expects tau + r
    }
    return joint_scores(nq, dt, settings(2), settings(3), adapting, st + 6 * nq, thresholds, external, predicted);
  }

  // Torque residual. state rows: 0 the filtered q̇, 1 the filtered q̈, 2 q_{k-1}, 3 the filtered tau, 4 bias.
  // settings: cutoff_hz (the low-passes' gain 1 - exp(-2 pi cutoff dt)), bias_time (s), bias_limit (N·m).
  nb::tuple residual_step(In1 q, In1 qd, bool has_qd, In1 tau, In1 q_cmd, double dt, In2 terms, In2 thresholds,
                          In1 settings, bool adapting, Out2 state, Out1 external_out, Out1 predicted_out) const {
    const int nq = check_step_shapes(q, qd, tau, q_cmd, terms, thresholds, settings, 3, state, 5, external_out,
                                     predicted_out);
    if (!finite_sample(nq, q, qd, tau, q_cmd)) return not_finite();
    double* st = state.data();
    double *qd_f = st, *qdd_f = st + nq, *q_prev = st + 2 * nq, *tau_f = st + 3 * nq;
    const double a = 1.0 - std::exp(-2.0 * kPi * settings(0) * dt);
    double c[kMaxJoints][1], s[kMaxJoints][1], v[kMaxJoints][1], acc[kMaxJoints][1], rnea[kMaxJoints][1];
    for (int j = 0; j < nq; ++j) {
      const double raw = has_qd ? qd(j) : (q(j) - q_prev[j]) / dt;
      const double qd_prev = qd_f[j];
      qd_f[j] = qd_prev + a * (raw - qd_prev);
      qdd_f[j] = qdd_f[j] + a * ((qd_f[j] - qd_prev) / dt - qdd_f[j]);
      q_prev[j] = q(j);
      tau_f[j] = tau_f[j] + a * (tau(j) - tau_f[j]);
      c[j][0] = std::cos(q(j));
      s[j][0] = std::sin(q(j));
      v[j][0] = qd_f[j];
      acc[j][0] = qdd_f[j];
    }
    rnea_block<double, 1>(ch_, c, s, v, acc, true, rnea);
    double* external = external_out.data();
    double* predicted = predicted_out.data();
    for (int j = 0; j < nq; ++j) {
      predicted[j] = rnea[j][0] + extra_joint_torque(terms, j, q(j), qd_f[j]);
      external[j] = predicted[j] - tau_f[j];
    }
    return joint_scores(nq, dt, settings(1), settings(2), adapting, st + 4 * nq, thresholds, external, predicted);
  }

  // Every link's placement (world-aligned) and frame Jacobian at one configuration q (nq,): link k is fixed to
  // joint k's frame at (offset_rotation[k], offset_translation[k]) (set at construction). rotation_out
  // (nq, 3, 3), origin_out (nq, 3) m, jacobian_out (nq, 6, nq): [linear; angular] rows, columns of the joints
  // after k zero (Pinocchio's getFrameJacobian, LOCAL_WORLD_ALIGNED).
  void link_frames(In1 q, Out3 rotation_out, Out2 origin_out, Out3 jacobian_out) const {
    const int nq = ch_.nq;
    const size_t n = static_cast<size_t>(nq);
    if (!has_link_offsets_) throw std::invalid_argument("link offsets: not set (set_link_offsets)");
    if (q.shape(0) != n || rotation_out.shape(0) != n || rotation_out.shape(1) != 3 || rotation_out.shape(2) != 3 ||
        origin_out.shape(0) != n || origin_out.shape(1) != 3 || jacobian_out.shape(0) != n ||
        jacobian_out.shape(1) != 6 || jacobian_out.shape(2) != n)
      throw std::invalid_argument("q, rotation_out, origin_out, jacobian_out: expected (nq,), (nq, 3, 3), (nq, 3), (nq, 6, nq)");
    double* Rout = rotation_out.data();
    double* oout = origin_out.data();
    double* Jout = jacobian_out.data();
    double Rw[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1}, ow[3] = {0.0, 0.0, 0.0};
    double z[kMaxJoints][3], o[kMaxJoints][3];
    for (int j = 0; j < nq; ++j) {
      const Joint& Jj = ch_.J[j];
      double M[9];  // Rw R_j
      for (int a = 0; a < 3; ++a) {
        o[j][a] = ow[a] + Rw[3 * a] * Jj.p[0] + Rw[3 * a + 1] * Jj.p[1] + Rw[3 * a + 2] * Jj.p[2];
        for (int b = 0; b < 3; ++b)
          M[3 * a + b] = Rw[3 * a] * Jj.R[b] + Rw[3 * a + 1] * Jj.R[3 + b] + Rw[3 * a + 2] * Jj.R[6 + b];
      }
      const double c = std::cos(q(j)), s = std::sin(q(j));
      for (int a = 0; a < 3; ++a) {  // Rw = M Rz(q_j); the joint axis is M's (and Rw's) third column
        z[j][a] = M[3 * a + 2];
        Rw[3 * a] = c * M[3 * a] + s * M[3 * a + 1];
        Rw[3 * a + 1] = -s * M[3 * a] + c * M[3 * a + 1];
        Rw[3 * a + 2] = M[3 * a + 2];
        ow[a] = o[j][a];
      }
      const double* oR = link_offset_R_[j];
      const double* op = link_offset_p_[j];
      double* Rf = Rout + 9 * j;
      double* of = oout + 3 * j;
      for (int a = 0; a < 3; ++a) {
        of[a] = ow[a] + Rw[3 * a] * op[0] + Rw[3 * a + 1] * op[1] + Rw[3 * a + 2] * op[2];
        for (int b = 0; b < 3; ++b)
          Rf[3 * a + b] = Rw[3 * a] * oR[b] + Rw[3 * a + 1] * oR[3 + b] + Rw[3 * a + 2] * oR[6 + b];
      }
      double* Jk = Jout + static_cast<size_t>(6 * nq) * j;
      for (int i = 0; i < nq; ++i) {
        if (i > j) {
          for (int r = 0; r < 6; ++r) Jk[r * nq + i] = 0.0;
          continue;
        }
        const double d[3] = {of[0] - o[i][0], of[1] - o[i][1], of[2] - o[i][2]};
        Jk[0 * nq + i] = z[i][1] * d[2] - z[i][2] * d[1];
        Jk[1 * nq + i] = z[i][2] * d[0] - z[i][0] * d[2];
        Jk[2 * nq + i] = z[i][0] * d[1] - z[i][1] * d[0];
        Jk[3 * nq + i] = z[i][0];
        Jk[4 * nq + i] = z[i][1];
        Jk[5 * nq + i] = z[i][2];
      }
    }
  }

  void set_link_offsets(In3 rotation, In2 translation) {
    const size_t n = static_cast<size_t>(ch_.nq);
    if (rotation.shape(0) != n || rotation.shape(1) != 3 || rotation.shape(2) != 3 || translation.shape(0) != n ||
        translation.shape(1) != 3)
      throw std::invalid_argument("rotation, translation: expected (nq, 3, 3) and (nq, 3)");
    for (int j = 0; j < ch_.nq; ++j)
      for (int a = 0; a < 3; ++a) {
        link_offset_p_[j][a] = translation(j, a);
        for (int b = 0; b < 3; ++b) link_offset_R_[j][3 * a + b] = rotation(j, a, b);
      }
    has_link_offsets_ = true;
  }

  // Configurations as rows of nq values: q an (nq,) or (N, nq) array and out of its shape, else ValueError
  // (torquewatch.kernels then names the field)
  template <typename A, typename B>
  static bool same_shape(const A& a, const B& b) {
    if (a.ndim() != b.ndim()) return false;
    for (size_t axis = 0; axis < a.ndim(); ++axis)
      if (a.shape(axis) != b.shape(axis)) return false;
    return true;
  }

  int rows(const InRows& q, const OutRows& out) const {
    if (!(q.ndim() == 1 || q.ndim() == 2) || q.shape(q.ndim() - 1) != static_cast<size_t>(ch_.nq) ||
        !same_shape(q, out))
      throw std::invalid_argument("q, out: expected (nq,) or (N, nq), the same shape");
    return static_cast<int>(q.size() / ch_.nq);
  }

  // Returns false (output incomplete) when an input holds NaN or inf.
  bool gravity(InRows q, OutRows out) const {
    const int n = rows(q, out);
    nb::gil_scoped_release release;
    return n >= kWideRows ? gravity_rows_wide(ch_, q.data(), n, out.data()) : gravity_rows(ch_, q.data(), n, out.data());
  }

  bool inverse_dynamics(InRows q, InRows qd, InRows qdd, OutRows out) const {
    const int n = rows(q, out);
    if (!same_shape(qd, q) || !same_shape(qdd, q)) throw std::invalid_argument("qd, qdd: expected the shape of q");
    nb::gil_scoped_release release;
    return n >= kWideRows ? inverse_dynamics_rows_wide(ch_, q.data(), qd.data(), qdd.data(), n, out.data())
                          : inverse_dynamics_rows(ch_, q.data(), qd.data(), qdd.data(), n, out.data());
  }

  // One update of the seed's particle filter (DESIGN section 3), all in one pass:
  //   x_n = q_ref + sigma_q * e_n, e_n ~ N(0, I) truncated at +-3      (prior particles, (N, nq))
  //   log p_n = sum_i log N(tau_i - g_i(x_n); 0, sigma_tau^2)           (log likelihood, (N,))
  //   log eta = logsumexp(log p) - log N                                 (returned)
  //   systematic resampling of x by p into particles_out                 ((N, nq))
  //   posterior means of x and of g(x) (weights p_n) into mean_out and predicted_out ((nq,))
  double seed_pf_step(In1 q_ref, In1 tau, double sigma_q, double sigma_tau, uint64_t seed, uint64_t step,
                      Out2 particles_out, Out1 loglik_out, Out2 prior_out, Out1 mean_out,
                      Out1 predicted_out) const {
    const int n = static_cast<int>(particles_out.shape(0));
    const size_t nq = static_cast<size_t>(ch_.nq), rows = particles_out.shape(0);
    if (q_ref.shape(0) != nq || tau.shape(0) != nq) throw std::invalid_argument("q_ref, tau: expected nq values");
    if (rows < 1 || particles_out.shape(1) != nq || prior_out.shape(0) != rows || prior_out.shape(1) != nq ||
        loglik_out.shape(0) != rows || mean_out.shape(0) != nq || predicted_out.shape(0) != nq)
      throw std::invalid_argument("particles_out, loglik_out, prior_out, mean_out, predicted_out: expected "
                                  "(N, nq), (N,), (N, nq), (nq,), (nq,) with N >= 1");
    nb::gil_scoped_release release;
    return seed_pf_rows(ch_, q_ref.data(), tau.data(), sigma_q, sigma_tau, seed, step, n, particles_out.data(),
                        loglik_out.data(), prior_out.data(), mean_out.data(), predicted_out.data());
  }

 private:
  static constexpr double kPi = 3.14159265358979323846;
  static constexpr double kCoulombSmoothing = 0.01;  // rad/s: sign(q̇) ~ tanh(q̇ / 0.01) (model.COULOMB_SMOOTHING)

  int check_step_shapes(const In1& q, const In1& qd, const In1& tau, const In1& q_cmd, const In2& terms,
                        const In2& thresholds, const In1& settings, size_t n_settings, const Out2& state,
                        size_t state_rows, const Out1& external_out, const Out1& predicted_out) const {
    const size_t n = static_cast<size_t>(ch_.nq);
    if (q.shape(0) != n || qd.shape(0) != n || tau.shape(0) != n || q_cmd.shape(0) != n)
      throw std::invalid_argument("q, qd, tau, q_cmd: expected nq values");
    if (terms.shape(0) != n || terms.shape(1) != 7 || thresholds.shape(0) != 2 || thresholds.shape(1) != n ||
        settings.shape(0) != n_settings)
      throw std::invalid_argument("terms, thresholds, settings: expected (nq, 7), (2, nq) and the detector's settings");
    if (state.shape(0) != state_rows || state.shape(1) != n || external_out.shape(0) != n ||
        predicted_out.shape(0) != n)
      throw std::invalid_argument("state, external_out, predicted_out: expected the detector's (rows, nq), (nq,), (nq,)");
    return ch_.nq;
  }

  static bool finite_sample(int nq, const In1& q, const In1& qd, const In1& tau, const In1& q_cmd) {
    uint64_t any = 0;
    for (int j = 0; j < nq; ++j)
      any |= static_cast<uint64_t>(non_finite(q(j))) | static_cast<uint64_t>(non_finite(qd(j))) |
             static_cast<uint64_t>(non_finite(tau(j))) | static_cast<uint64_t>(non_finite(q_cmd(j)));
    return any == 0;
  }

  static nb::tuple not_finite() {
    const double nan = std::numeric_limits<double>::quiet_NaN();
    return nb::make_tuple(nan, false);
  }

  // what the sensors read beyond the rigid-body dynamics on joint j (Robot.extra_joint_torque): friction, offset,
  // less the parallel spring
  static double extra_joint_torque(const In2& terms, int j, double angle, double velocity) {
    const double spring = terms(j, 3) * std::sin(angle) + terms(j, 4) * std::cos(angle) +
                          terms(j, 5) * std::sin(2 * angle) + terms(j, 6) * std::cos(2 * angle);
    return terms(j, 0) * velocity + terms(j, 1) * std::tanh(velocity / kCoulombSmoothing) + terms(j, 2) - spring;
  }

  // M(q) v and C(q, v)^T v - g(q) at one configuration (momentum_terms): one Newton-Euler pass in dual numbers and
  // two plain ones, on blocks of one lane ([joint][0])
  void observer_terms(const double* q, const double* velocity, double* momentum, double* coriolis_gravity) const {
    const int nq = ch_.nq;
    double c[kMaxJoints][1], s[kMaxJoints][1], v[kMaxJoints][1], zero[kMaxJoints][1] = {{0.0}};
    Dual cd[kMaxJoints][1], sd[kMaxJoints][1], vd[kMaxJoints][1], zd[kMaxJoints][1], pd[kMaxJoints][1];
    for (int j = 0; j < nq; ++j) {
      c[j][0] = std::cos(q[j]);
      s[j][0] = std::sin(q[j]);
      v[j][0] = velocity[j];
      cd[j][0] = Dual(c[j][0], -s[j][0] * v[j][0]);  // d/dt cos q = -sin q qd
      sd[j][0] = Dual(s[j][0], c[j][0] * v[j][0]);
      vd[j][0] = Dual(v[j][0]);
    }
    rnea_block<Dual, 1>(ch_, cd, sd, zd, vd, false, pd);
    double coriolis[kMaxJoints][1], gravity[kMaxJoints][1];
    rnea_block<double, 1>(ch_, c, s, v, zero, false, coriolis);
    rnea_block<double, 1>(ch_, c, s, zero, zero, true, gravity);
    for (int j = 0; j < nq; ++j) {
      momentum[j] = pd[j][0].a;
      coriolis_gravity[j] = (pd[j][0].b - coriolis[j][0]) - gravity[j][0];
    }
  }

  // p = M(q) v and beta = tau + C^T v - g - extra (Robot.momentum_terms, with tau added)
  void momentum_and_beta(const In1& q, const double* velocity, const In1& tau, const In2& terms, double* momentum,
                         double* beta) const {
    observer_terms(q.data(), velocity, momentum, beta);
    for (int j = 0; j < ch_.nq; ++j) beta[j] = tau(j) + (beta[j] - extra_joint_torque(terms, j, q(j), velocity[j]));
  }

  // JointTorqueDetector._step's tail: the bias (followed while adapting, clipped to +-bias_limit, subtracted from
  // both estimates), then the collision and contact scores
  static nb::tuple joint_scores(int nq, double dt, double bias_time, double bias_limit, bool adapting, double* bias,
                                const In2& thresholds, double* external, double* predicted) {
    if (bias_time > 0.0) {
      if (adapting) {
        const double a = 1.0 - std::exp(-dt / bias_time);
        for (int j = 0; j < nq; ++j)
          bias[j] = std::max(std::min(bias[j] + a * (external[j] - bias[j]), bias_limit), -bias_limit);
      }
      for (int j = 0; j < nq; ++j) {
        external[j] -= bias[j];
        predicted[j] -= bias[j];
      }
    }
    double score = 0.0;
    bool over_contact = false;
    for (int j = 0; j < nq; ++j) {
      score = std::max(score, std::fabs(external[j]) / thresholds(0, j));
      over_contact = over_contact || std::fabs(external[j]) > thresholds(1, j);
    }
    return nb::make_tuple(score, over_contact);
  }

  Chain ch_;
  bool has_link_offsets_ = false;
  double link_offset_R_[kMaxJoints][9] = {};
  double link_offset_p_[kMaxJoints][3] = {};
};

void draw_truncated_normal(uint64_t seed, uint64_t step, Out1 out) {
  truncated_normal(step_key(seed, step), static_cast<int64_t>(out.shape(0)), out.data());
}

double resampling_offset(uint64_t seed, uint64_t step) {
  return uniform_open(step_key(seed, step) ^ kResampleStream, 0);
}


// ---------------------------------------------------------------------------------------------
// Contact hypotheses (DESIGN section 4, the contact particle filter). A hypothesis is a point on a link's
// capsule surface (link frame); its force F (N, world) is the friction-cone-constrained least-squares fit
//   min_a || W (J_c^T D a - y) ||^2 + ridge |a|^2,  a >= 0,  F = D a,
// where D holds the 4 edges of the friction pyramid around the inward normal and W = diag(weight). The
// 4-variable non-negative problem is solved exactly: the optimum is the unconstrained solution on the
// support set of smallest cost among those that are non-negative, over all 15 support sets (and a = 0).
// A force above max_force is scaled down to it (the cost is re-evaluated). cost = the minimized objective.
struct LinkFrames {  // the links' placements and frame Jacobians at the current q (world-aligned)
  const double* R;   // (nq, 3, 3) link rotation, row-major
  const double* o;   // (nq, 3) link origin (m)
  const double* J;   // (nq, 6, nq) [linear; angular] frame Jacobian rows
  int nq;
};

struct Capsules {  // per link, in the link frame: start (3), axis = end - start (3), radius, tangent basis u, v,
                   // end_cap (1: the end hemisphere is contact surface, else exactly 0: project_to_capsule
                   // multiplies by it)
  const double* start;
  const double* axis;
  const double* radius;
  const double* u;
  const double* v;
  const double* end_cap;
};

inline void rotate(const double* R, const double* x, double* out) {
  for (int a = 0; a < 3; ++a) out[a] = R[3 * a] * x[0] + R[3 * a + 1] * x[1] + R[3 * a + 2] * x[2];
}

// hypotheses per block of the contact fit (lanes of its closed-form solves): 16 in every module (a -DTW_FIT_BLOCK
// overrides it); measured on AVX2, the contact filter's update 5 % faster than with blocks of 8
#ifndef TW_FIT_BLOCK
#define TW_FIT_BLOCK 16
#endif
constexpr int kFitBlock = TW_FIT_BLOCK;

struct FitSettings {
  double mu, ridge, max_force;
};

// Keep a support set's solution a (zero off the set) when it is feasible (a >= 0) and its cost y'y - a'h beats the
// best so far; `values` holds a on the set's indices I... (compile time: the selects unroll).
template <int... I>
inline void keep_if_better(const double (&cost)[kFitBlock], const double (&values)[sizeof...(I)][kFitBlock],
                           double (&best_cost)[kFitBlock], double (&best)[4][kFitBlock]) {
  constexpr int index[] = {I...};
  constexpr int k = sizeof...(I);
  TW_SIMD for (int l = 0; l < kFitBlock; ++l) {
    bool feasible = true;
    for (int i = 0; i < k; ++i) feasible = feasible && values[i][l] >= 0.0;
    const bool better = feasible && cost[l] < best_cost[l];
    best_cost[l] = better ? cost[l] : best_cost[l];
    for (int m = 0; m < 4; ++m) {
      double value = 0.0;
      for (int i = 0; i < k; ++i) value = index[i] == m ? values[i][l] : value;
      best[m][l] = better ? value : best[m][l];
    }
  }
}

// The unconstrained optimum of 0.5 a'G_SS a - h_S'a on the support set S = {I...} (G_SS positive definite: the
// ridge), in closed form for 1-3 variables (Cramer's rule on the symmetric G) and by LDL' for 4.
template <int A>
inline void try_support(const double (&G)[4][4][kFitBlock], const double (&h)[4][kFitBlock], const double (&yy)[kFitBlock],
                        double (&best_cost)[kFitBlock], double (&best)[4][kFitBlock]) {
  alignas(64) double a[1][kFitBlock], cost[kFitBlock];
  TW_SIMD for (int l = 0; l < kFitBlock; ++l) {
    a[0][l] = h[A][l] / G[A][A][l];
    cost[l] = yy[l] - a[0][l] * h[A][l];
  }
  keep_if_better<A>(cost, a, best_cost, best);
}

template <int A, int B>
inline void try_support(const double (&G)[4][4][kFitBlock], const double (&h)[4][kFitBlock], const double (&yy)[kFitBlock],
                        double (&best_cost)[kFitBlock], double (&best)[4][kFitBlock]) {
  alignas(64) double a[2][kFitBlock], cost[kFitBlock];
  TW_SIMD for (int l = 0; l < kFitBlock; ++l) {
    const double g00 = G[A][A][l], g01 = G[A][B][l], g11 = G[B][B][l], h0 = h[A][l], h1 = h[B][l];
    const double inv_det = 1.0 / (g00 * g11 - g01 * g01);
    a[0][l] = (g11 * h0 - g01 * h1) * inv_det;
    a[1][l] = (g00 * h1 - g01 * h0) * inv_det;
    cost[l] = yy[l] - (a[0][l] * h0 + a[1][l] * h1);
  }
  keep_if_better<A, B>(cost, a, best_cost, best);
}

template <int A, int B, int C>
inline void try_support(const double (&G)[4][4][kFitBlock], const double (&h)[4][kFitBlock], const double (&yy)[kFitBlock],
                        double (&best_cost)[kFitBlock], double (&best)[4][kFitBlock]) {
  alignas(64) double a[3][kFitBlock], cost[kFitBlock];
  TW_SIMD for (int l = 0; l < kFitBlock; ++l) {
    const double g00 = G[A][A][l], g01 = G[A][B][l], g02 = G[A][C][l];
    const double g11 = G[B][B][l], g12 = G[B][C][l], g22 = G[C][C][l];
    const double h0 = h[A][l], h1 = h[B][l], h2 = h[C][l];
    // the adjugate (cofactors) of the symmetric 3 x 3
    const double c00 = g11 * g22 - g12 * g12, c01 = g02 * g12 - g01 * g22, c02 = g01 * g12 - g02 * g11;
    const double c11 = g00 * g22 - g02 * g02, c12 = g01 * g02 - g00 * g12, c22 = g00 * g11 - g01 * g01;
    const double inv_det = 1.0 / (g00 * c00 + g01 * c01 + g02 * c02);
    a[0][l] = (c00 * h0 + c01 * h1 + c02 * h2) * inv_det;
    a[1][l] = (c01 * h0 + c11 * h1 + c12 * h2) * inv_det;
    a[2][l] = (c02 * h0 + c12 * h1 + c22 * h2) * inv_det;
    cost[l] = yy[l] - (a[0][l] * h0 + a[1][l] * h1 + a[2][l] * h2);
  }
  keep_if_better<A, B, C>(cost, a, best_cost, best);
}

template <int A, int B, int C, int D>
inline void try_support(const double (&G)[4][4][kFitBlock], const double (&h)[4][kFitBlock], const double (&yy)[kFitBlock],
                        double (&best_cost)[kFitBlock], double (&best)[4][kFitBlock]) {
  alignas(64) double a[4][kFitBlock], cost[kFitBlock];
  TW_SIMD for (int l = 0; l < kFitBlock; ++l) {
    // LDL' without square roots, unrolled
    const double d0 = G[A][A][l], i0 = 1.0 / d0;
    const double l10 = G[B][A][l] * i0, l20 = G[C][A][l] * i0, l30 = G[D][A][l] * i0;
    const double d1 = G[B][B][l] - l10 * l10 * d0, i1 = 1.0 / d1;
    const double l21 = (G[C][B][l] - l20 * l10 * d0) * i1, l31 = (G[D][B][l] - l30 * l10 * d0) * i1;
    const double d2 = G[C][C][l] - l20 * l20 * d0 - l21 * l21 * d1, i2 = 1.0 / d2;
    const double l32 = (G[D][C][l] - l30 * l20 * d0 - l31 * l21 * d1) * i2;
    const double d3 = G[D][D][l] - l30 * l30 * d0 - l31 * l31 * d1 - l32 * l32 * d2, i3 = 1.0 / d3;
    const double z0 = h[A][l], z1 = h[B][l] - l10 * z0, z2 = h[C][l] - l20 * z0 - l21 * z1;
    const double z3 = h[D][l] - l30 * z0 - l31 * z1 - l32 * z2;
    const double a3 = z3 * i3, a2 = z2 * i2 - l32 * a3, a1 = z1 * i1 - l21 * a2 - l31 * a3;
    const double a0 = z0 * i0 - l10 * a1 - l20 * a2 - l30 * a3;
    a[0][l] = a0;
    a[1][l] = a1;
    a[2][l] = a2;
    a[3][l] = a3;
    cost[l] = yy[l] - (a0 * h[A][l] + a1 * h[B][l] + a2 * h[C][l] + a3 * h[D][l]);
  }
  keep_if_better<A, B, C, D>(cost, a, best_cost, best);
}

// Fit `count` hypotheses (links, points and outward normals in the link frames) to y with weights w:
// forces (count, 3) and costs (count,). Blocks of kFitBlock hypotheses are processed lane-parallel; the optimum
// of the 4-variable non-negative problem is the cheapest non-negative solution over all 15 support sets
// (and a = 0): the constrained optimum is one of them, and each of them is a feasible point.
void fit_contacts_block(const LinkFrames& lf, const FitSettings& fs, const double* y, const double* w,
                        const int32_t* links, const double* points, const double* normals, int64_t count,
                        double* force_out, double* cost_out) {
  const int nq = lf.nq;
  double yw[kMaxJoints], yy0 = 0.0;
  for (int j = 0; j < nq; ++j) {
    yw[j] = w[j] * y[j];
    yy0 += yw[j] * yw[j];
  }
  const double edge_norm = 1.0 / std::sqrt(1.0 + fs.mu * fs.mu);
  for (int64_t row = 0; row < count; row += kFitBlock) {
    const int valid = static_cast<int>(std::min<int64_t>(kFitBlock, count - row));
    alignas(64) double D[4][3][kFitBlock], B[3][kMaxJoints][kFitBlock], nv[3][kFitBlock];
    for (int l = 0; l < kFitBlock; ++l) {  // per lane: its link's rotation and Jacobian (a gather by link)
      const int64_t i = row + std::min(l, valid - 1);
      const int k = links[i];
      const double* R = lf.R + 9 * k;
      const double* J = lf.J + static_cast<int64_t>(6) * nq * k;
      double r[3], nw[3];
      rotate(R, points + 3 * i, r);
      rotate(R, normals + 3 * i, nw);
      for (int c = 0; c < 3; ++c) nv[c][l] = nw[c];
      for (int j = 0; j < nq; ++j) {  // B = J_c W (3 x nq), with J_c column j = Jv_j - r x Jw_j
        const double wx = J[3 * nq + j], wy = J[4 * nq + j], wz = J[5 * nq + j];
        B[0][j][l] = w[j] * (J[0 * nq + j] - (r[1] * wz - r[2] * wy));
        B[1][j][l] = w[j] * (J[1 * nq + j] - (r[2] * wx - r[0] * wz));
        B[2][j][l] = w[j] * (J[2 * nq + j] - (r[0] * wy - r[1] * wx));
      }
    }
    // friction pyramid edges around the world normal n: -n + mu (+-t1 or +-t2), unit length, with the tangents
    // t1 = n x helper / |n x helper| (helper e_x, or e_y when n is near e_x) and t2 = n x t1 (lane-parallel)
    TW_SIMD for (int l = 0; l < kFitBlock; ++l) {
      const double nx = nv[0][l], ny = nv[1][l], nz = nv[2][l];
      const bool near_x = std::fabs(nx) > 0.9;
      const double hx = near_x ? 0.0 : 1.0, hy = near_x ? 1.0 : 0.0;  // helper's z is 0
      double t1x = -nz * hy, t1y = nz * hx, t1z = nx * hy - ny * hx;
      const double t1n = 1.0 / std::sqrt(t1x * t1x + t1y * t1y + t1z * t1z);
      t1x *= t1n, t1y *= t1n, t1z *= t1n;
      const double t2x = ny * t1z - nz * t1y, t2y = nz * t1x - nx * t1z, t2z = nx * t1y - ny * t1x;
      D[0][0][l] = edge_norm * (-nx + fs.mu * t1x);
      D[0][1][l] = edge_norm * (-ny + fs.mu * t1y);
      D[0][2][l] = edge_norm * (-nz + fs.mu * t1z);
      D[1][0][l] = edge_norm * (-nx - fs.mu * t1x);
      D[1][1][l] = edge_norm * (-ny - fs.mu * t1y);
      D[1][2][l] = edge_norm * (-nz - fs.mu * t1z);
      D[2][0][l] = edge_norm * (-nx + fs.mu * t2x);
      D[2][1][l] = edge_norm * (-ny + fs.mu * t2y);
      D[2][2][l] = edge_norm * (-nz + fs.mu * t2z);
      D[3][0][l] = edge_norm * (-nx - fs.mu * t2x);
      D[3][1][l] = edge_norm * (-ny - fs.mu * t2y);
      D[3][2][l] = edge_norm * (-nz - fs.mu * t2z);
    }
    // force-space normal equations G3 = B B^T (3 x 3), h3 = B yw: sums over joints, lane-parallel
    alignas(64) double G3[3][3][kFitBlock], h3[3][kFitBlock];
    TW_SIMD for (int l = 0; l < kFitBlock; ++l) {
      for (int c = 0; c < 3; ++c) {
        h3[c][l] = 0.0;
        for (int d = 0; d < 3; ++d) G3[c][d][l] = 0.0;
      }
    }
    for (int j = 0; j < nq; ++j) {
      const double ywj = yw[j];
      TW_SIMD for (int l = 0; l < kFitBlock; ++l) {
        const double b0 = B[0][j][l], b1 = B[1][j][l], b2 = B[2][j][l];
        G3[0][0][l] += b0 * b0;
        G3[0][1][l] += b0 * b1;
        G3[0][2][l] += b0 * b2;
        G3[1][1][l] += b1 * b1;
        G3[1][2][l] += b1 * b2;
        G3[2][2][l] += b2 * b2;
        h3[0][l] += b0 * ywj;
        h3[1][l] += b1 * ywj;
        h3[2][l] += b2 * ywj;
      }
    }
    TW_SIMD for (int l = 0; l < kFitBlock; ++l) {
      G3[1][0][l] = G3[0][1][l];
      G3[2][0][l] = G3[0][2][l];
      G3[2][1][l] = G3[1][2][l];
    }
    // edge space: G = D^T G3 D + ridge I (4 x 4), h = D^T h3
    alignas(64) double G[4][4][kFitBlock], h[4][kFitBlock], yy[kFitBlock], best_cost[kFitBlock], best[4][kFitBlock];
    for (int m = 0; m < 4; ++m) {
      for (int n = m; n < 4; ++n) {
        TW_SIMD for (int l = 0; l < kFitBlock; ++l) {
          double sum = 0.0;
          for (int c = 0; c < 3; ++c)
            for (int d = 0; d < 3; ++d) sum += D[m][c][l] * G3[c][d][l] * D[n][d][l];
          G[m][n][l] = sum + (m == n ? fs.ridge : 0.0);
          G[n][m][l] = G[m][n][l];
        }
      }
      TW_SIMD for (int l = 0; l < kFitBlock; ++l) h[m][l] = D[m][0][l] * h3[0][l] + D[m][1][l] * h3[1][l] + D[m][2][l] * h3[2][l];
    }
    TW_SIMD for (int l = 0; l < kFitBlock; ++l) {
      yy[l] = yy0;
      best_cost[l] = yy0;  // a = 0
      for (int m = 0; m < 4; ++m) best[m][l] = 0.0;
    }
    try_support<0>(G, h, yy, best_cost, best);
    try_support<1>(G, h, yy, best_cost, best);
    try_support<2>(G, h, yy, best_cost, best);
    try_support<3>(G, h, yy, best_cost, best);
    try_support<0, 1>(G, h, yy, best_cost, best);
    try_support<0, 2>(G, h, yy, best_cost, best);
    try_support<0, 3>(G, h, yy, best_cost, best);
    try_support<1, 2>(G, h, yy, best_cost, best);
    try_support<1, 3>(G, h, yy, best_cost, best);
    try_support<2, 3>(G, h, yy, best_cost, best);
    try_support<0, 1, 2>(G, h, yy, best_cost, best);
    try_support<0, 1, 3>(G, h, yy, best_cost, best);
    try_support<0, 2, 3>(G, h, yy, best_cost, best);
    try_support<1, 2, 3>(G, h, yy, best_cost, best);
    try_support<0, 1, 2, 3>(G, h, yy, best_cost, best);
    for (int l = 0; l < valid; ++l) {
      const int64_t i = row + l;
      double* f = force_out + 3 * i;
      for (int c = 0; c < 3; ++c)
        f[c] = best[0][l] * D[0][c][l] + best[1][l] * D[1][c][l] + best[2][l] * D[2][c][l] + best[3][l] * D[3][c][l];
      const double magnitude = std::sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2]);
      double cost = best_cost[l];
      if (magnitude > fs.max_force) {  // scaled to the bound: the objective at s a
        const double scale = fs.max_force / magnitude;
        double aGa = 0.0, ah = 0.0;
        for (int m = 0; m < 4; ++m) {
          ah += best[m][l] * h[m][l];
          for (int n = 0; n < 4; ++n) aGa += best[m][l] * G[m][n][l] * best[n][l];
        }
        for (int c = 0; c < 3; ++c) f[c] *= scale;
        cost = yy[l] - 2.0 * scale * ah + scale * scale * aGa;
      }
      cost_out[i] = cost;
    }
  }
}

// The closest point of link k's contact surface to p (link frame) and the outward normal there. The surface
// is the capsule's cylinder, plus its end hemisphere where end_cap[k] (the last link's tip): the other ends
// lie inside the next or previous link's capsule, where a contact belongs to that link.
inline void project_to_capsule(const Capsules& cap, int k, const double* p, double* point, double* normal) {
  const double sx = cap.start[3 * k], sy = cap.start[3 * k + 1], sz = cap.start[3 * k + 2];
  const double ax = cap.axis[3 * k], ay = cap.axis[3 * k + 1], az = cap.axis[3 * k + 2];
  const double radius = cap.radius[k];
  const double px = p[0], py = p[1], pz = p[2];
  const double len2 = ax * ax + ay * ay + az * az;
  const bool has_axis = len2 > 1e-12;
  const double t_free = has_axis ? ((px - sx) * ax + (py - sy) * ay + (pz - sz) * az) / len2 : 1.0;
  const double t = std::min(1.0, std::max(0.0, t_free));
  const double cx = sx + t * ax, cy = sy + t * ay, cz = sz + t * az;
  double dx = px - cx, dy = py - cy, dz = pz - cz;
  // on the cylinder (not the end cap, and a capsule with an axis): the radial direction only; the tests in
  // one number (end_cap is 0 or 1), so that the loop over particles vectorizes (GCC folds a select on end_cap
  // into a mask conversion it does not vectorize)
  const double beyond_cap = t_free * cap.end_cap[k];  // > 1 beyond the end, where the end is a cap
  const double radial = beyond_cap > 1.0 ? 0.0 : (has_axis ? 1.0 : 0.0);
  const double along = radial > 0.0 ? (dx * ax + dy * ay + dz * az) / len2 : 0.0;
  dx -= along * ax, dy -= along * ay, dz -= along * az;
  const double dn = std::sqrt(dx * dx + dy * dy + dz * dz);
  if (dn < 1e-9) {  // on the axis: leave along the capsule's u direction
    dx = cap.u[3 * k], dy = cap.u[3 * k + 1], dz = cap.u[3 * k + 2];
  } else {
    dx /= dn, dy /= dn, dz /= dn;
  }
  normal[0] = dx, normal[1] = dy, normal[2] = dz;
  point[0] = cx + radius * dx, point[1] = cy + radius * dy, point[2] = cz + radius * dz;
}

// A point uniformly distributed on link k's contact surface (above) from 2 uniforms in (0, 1).
inline void capsule_surface_point(const Capsules& cap, int k, double u1, double u2, double* point) {
  const double* s = cap.start + 3 * k;
  const double* ax = cap.axis + 3 * k;
  const double* u = cap.u + 3 * k;
  const double* v = cap.v + 3 * k;
  const double radius = cap.radius[k];
  const double length = std::sqrt(ax[0] * ax[0] + ax[1] * ax[1] + ax[2] * ax[2]);
  // share of the area: cylinder 2 pi r L, end hemisphere 2 pi r^2
  const double cylinder = length / (length + (cap.end_cap[k] > 0.5 ? radius : 0.0));
  const double phi = kTwoPi * u2;
  const double c = std::cos(phi), sn = std::sin(phi);
  if (u1 < cylinder) {
    const double along = u1 / cylinder;
    for (int a = 0; a < 3; ++a) point[a] = s[a] + along * ax[a] + radius * (c * u[a] + sn * v[a]);
  } else {
    const double z = (u1 - cylinder) / (1.0 - cylinder);  // uniform on the hemisphere
    const double rho = std::sqrt(std::max(0.0, 1.0 - z * z));
    for (int a = 0; a < 3; ++a) {
      const double direction = length > 1e-9 ? ax[a] / length : 0.0;
      point[a] = s[a] + ax[a] + radius * (rho * (c * u[a] + sn * v[a]) + z * direction);
    }
  }
}

constexpr uint64_t kBirthStream = 0x5EEDB1A7C0FFEE11ull;

// Uniforms in (0, 1) of the birth stream for (seed, step): index 4 i + {0: birth?, 1: link, 2, 3: surface point}
// belongs to particle i.
void draw_birth_uniforms(uint64_t seed, uint64_t step, Out1 out) {
  const uint64_t key = step_key(seed, step) ^ kBirthStream;
  for (int64_t i = 0; i < static_cast<int64_t>(out.shape(0)); ++i) out(i) = uniform_open(key, static_cast<uint64_t>(i));
}

using In1i = Array<const int32_t, 1>;
using Out1i = Array<int32_t, 1>;

// Fit every hypothesis (link[i], point[i], normal[i]) to y: force_out (P, 3), cost_out (P,).
void contact_fit(In3 rotation, In2 origin, In3 jacobian, In1i link, In2 point, In2 normal, In1 y, In1 weight,
                 double mu, double ridge, double max_force, Out2 force_out, Out1 cost_out) {
  const LinkFrames lf{rotation.data(), origin.data(), jacobian.data(), static_cast<int>(y.shape(0))};
  const FitSettings fs{mu, ridge, max_force};
  const int64_t n = static_cast<int64_t>(link.shape(0));
  const int32_t* lk = link.data();
  const double *p = point.data(), *nr = normal.data(), *yp = y.data(), *wp = weight.data();
  double* f = force_out.data();
  double* c = cost_out.data();
  nb::gil_scoped_release release;
  fit_contacts_block(lf, fs, yp, wp, lk, p, nr, n, f, c);
}

// The contact filter's estimate from the weighted proposals (dynamics_pf_step's estimate_out, described there):
// weights exp(loglik - max) (cumulative_weights'), summed per link in particle order
inline void contact_estimate(const LinkFrames& lf, const int32_t* link, const double* point, const double* force,
                             const double* ll, const double* weight, int64_t n, double* out) {
  const int nq = lf.nq;
  double by_link[kMaxJoints] = {0.0};
  for (int64_t i = 0; i < n; ++i) by_link[link[i]] += weight[i];
  int k = 0;
  double total = 0.0;
  for (int j = 0; j < nq; ++j) {
    total += by_link[j];
    if (by_link[j] > by_link[k]) k = j;
  }
  double sum_w = 0.0, sum_f[3] = {0.0, 0.0, 0.0}, heaviest = -1.0;
  int64_t best = -1;
  for (int64_t i = 0; i < n; ++i) {
    if (link[i] != k) continue;
    if (best < 0) best = i;  // the first on link k, should every weight be NaN (then so is the estimate)
    const double w = weight[i];
    sum_w += w;
    for (int a = 0; a < 3; ++a) sum_f[a] += w * force[3 * i + a];
    if (w > heaviest) {
      heaviest = w;
      best = i;
    }
  }
  if (best < 0) best = 0;  // no particle on link k: every weight NaN (k = 0); the estimate is NaN
  const double* local = point + 3 * best;
  const double* R = lf.R + 9 * k;
  const double* o = lf.o + 3 * k;
  out[0] = k;
  for (int a = 0; a < 3; ++a) {
    out[1 + a] = sum_f[a] / sum_w;
    out[4 + a] = local[a];
    out[7 + a] = o[a] + R[3 * a] * local[0] + R[3 * a + 1] * local[1] + R[3 * a + 2] * local[2];
  }
  out[10] = by_link[k] / total;
  out[11] = std::sqrt(std::max(-2.0 * ll[best], 0.0) / nq);
}

// One update of the contact particle filter's location posterior (DESIGN section 4), in one pass:
//   proposal: with probability birth_fraction (or when the particle has no link yet, -1) a fresh point
//     uniform on a uniformly chosen link; otherwise the point moved by N(0, diffusion^2 I)
//     (truncated at +-3) and projected back onto its capsule;
//   fit: force and cost of every proposed hypothesis (contact_fit above); log-likelihood -cost / 2;
//   systematic resampling by the likelihoods: index_out (N,) into the proposal, and the resampled particles
//     link_next (N,), point_next (N, 3) (the next update's link_in, point_in: other arrays than those);
//   the estimate (ContactLocator.estimate) into estimate_out (12,): [k, force (3) N world, point (3) m link frame,
//     point (3) m world, probability, misfit] with k the link of the largest summed weight (the first of equal
//     ones), force the weighted mean of its hypotheses' forces, the point that of its heaviest hypothesis (the
//     first of equal ones), probability its share of the weight, misfit sqrt(max(-2 loglik, 0) / nq) there.
// Returns log of the mean likelihood of the proposals, log((1/N) sum exp(-cost / 2)).
double dynamics_pf_step(In3 rotation, In2 origin, In3 jacobian, In2 cap_start, In2 cap_axis, In1 cap_radius,
                        In2 cap_u, In2 cap_v, In1 cap_end, In1i link_in, In2 point_in, In1 y, In1 weight, double mu, double ridge,
                        double max_force, double diffusion, double birth_fraction, uint64_t seed,
                        uint64_t step, Out1i link_out, Out2 point_out, Out2 normal_out, Out2 force_out,
                        Out1 loglik_out, Out1i index_out, Out1i link_next, Out2 point_next, Out1 estimate_out) {
  const int nq = static_cast<int>(y.shape(0));
  const LinkFrames lf{rotation.data(), origin.data(), jacobian.data(), nq};
  const Capsules cap{cap_start.data(), cap_axis.data(), cap_radius.data(), cap_u.data(), cap_v.data(),
                     cap_end.data()};
  const FitSettings fs{mu, ridge, max_force};
  const int64_t n = static_cast<int64_t>(link_in.shape(0));
  const int32_t* lk_in = link_in.data();
  const double *p_in = point_in.data(), *yp = y.data(), *wp = weight.data();
  int32_t* lk = link_out.data();
  double *p = point_out.data(), *nr = normal_out.data(), *f = force_out.data(), *ll = loglik_out.data();
  int32_t* index = index_out.data();
  const size_t rows = static_cast<size_t>(n);
  for (const Array<double, 2>* a : {&point_out, &normal_out, &force_out, &point_next})
    if (a->shape(0) != rows || a->shape(1) != 3)
      throw std::invalid_argument("point_out, normal_out, force_out, point_next: expected (N, 3)");
  if (link_out.shape(0) != rows || loglik_out.shape(0) != rows || index_out.shape(0) != rows ||
      link_next.shape(0) != rows || point_in.shape(0) != rows || point_in.shape(1) != 3 || estimate_out.shape(0) != 12 ||
      n < 1 || static_cast<int>(weight.shape(0)) != nq || rotation.shape(0) != static_cast<size_t>(nq))
    throw std::invalid_argument("link_in, point_in and the outputs: expected N >= 1 particles each, estimate_out (12,)");
  // the gather reads the proposal (link_out, point_out) and the estimate reads it after: other arrays
  if (link_next.data() == link_out.data() || point_next.data() == point_out.data())
    throw std::invalid_argument("link_next, point_next: must be other arrays than link_out, point_out");
  nb::gil_scoped_release release;
  const uint64_t key = step_key(seed, step);
  std::vector<double> noise(static_cast<size_t>(3 * n));
  truncated_normal(key, 3 * n, noise.data());
  const uint64_t birth_key = key ^ kBirthStream;
  double running_max = std::numeric_limits<double>::lowest();
  // the proposed points before their projection (in place of the noise they used), then every projection in one
  // lane-parallel pass (the capsules gathered by link)
  double* raw = noise.data();
  std::vector<double> u_birth(static_cast<size_t>(n));  // each particle's first uniform (reborn?), in a vector loop
  TW_SIMD for (int64_t i = 0; i < n; ++i) u_birth[i] = uniform_open(birth_key, static_cast<uint64_t>(4 * i));
  for (int64_t i = 0; i < n; ++i) {
    if (u_birth[i] < birth_fraction || lk_in[i] < 0) {
      const double u_link = uniform_open(birth_key, static_cast<uint64_t>(4 * i + 1));
      const int k = std::min(nq - 1, static_cast<int>(u_link * nq));
      const double u1 = uniform_open(birth_key, static_cast<uint64_t>(4 * i + 2));
      const double u2 = uniform_open(birth_key, static_cast<uint64_t>(4 * i + 3));
      capsule_surface_point(cap, k, u1, u2, raw + 3 * i);
      lk[i] = k;
    } else {
      for (int a = 0; a < 3; ++a) raw[3 * i + a] = p_in[3 * i + a] + diffusion * raw[3 * i + a];
      lk[i] = lk_in[i];
    }
  }
  TW_SIMD for (int64_t i = 0; i < n; ++i) project_to_capsule(cap, lk[i], raw + 3 * i, p + 3 * i, nr + 3 * i);
  fit_contacts_block(lf, fs, yp, wp, lk, p, nr, n, f, ll);
  for (int64_t i = 0; i < n; ++i) {
    ll[i] *= -0.5;
    running_max = std::max(running_max, ll[i]);
  }
  std::vector<double> cdf(static_cast<size_t>(n)), weights(static_cast<size_t>(n));
  const double total = cumulative_weights(ll, running_max, n, cdf.data(), weights.data());
  systematic_indices(cdf.data(), n, uniform_open(key ^ kResampleStream, 0), index);
  int32_t* lk_next = link_next.data();
  double* p_next = point_next.data();
  for (int64_t k = 0; k < n; ++k) {
    const int64_t from = index[k];
    lk_next[k] = lk[from];
    for (int a = 0; a < 3; ++a) p_next[3 * k + a] = p[3 * from + a];
  }
  contact_estimate(lf, lk, p, f, ll, weights.data(), n, estimate_out.data());
  return running_max + std::log(total) - std::log(static_cast<double>(n));
}

// The resampling alone (the tests hold it to a sorted search on chosen cumulative weights)
void systematic_indices_of(In1 cdf, double u0, Out1i index) {
  const int64_t n = static_cast<int64_t>(cdf.shape(0));
  if (n < 1 || static_cast<int64_t>(index.shape(0)) != n)
    throw std::invalid_argument("systematic_indices: cdf and index_out must have the same length >= 1");
  systematic_indices(cdf.data(), n, u0, index.data());
}

// The instruction sets this CPU (and its OS, for the vector registers' state) supports, widest first; the
// baseline module's answer decides which module torquewatch._kernels imports (cpuid through libgcc's
// __builtin_cpu_supports, which checks XCR0 for the AVX and AVX-512 states)
nb::list cpu_isas() {
  nb::list isas;
#if defined(__x86_64__) || defined(_M_X64)
  __builtin_cpu_init();
  if (__builtin_cpu_supports("x86-64-v4")) isas.append("avx512");
  if (__builtin_cpu_supports("x86-64-v3")) isas.append("avx2");
#endif
  isas.append("baseline");
  return isas;
}

}  // namespace

#ifndef TW_MODULE
#define TW_MODULE _kernels_baseline
#endif
#ifndef TW_ISA_NAME
#define TW_ISA_NAME "baseline"
#endif
#define TW_EXPAND_MODULE(name, m) NB_MODULE(name, m)

TW_EXPAND_MODULE(TW_MODULE, m) {
  m.doc() = "Compiled batched dynamics kernels for one instruction set (use torquewatch.kernels, which validates "
            "inputs; torquewatch._kernels picks the module for this CPU).";
  m.attr("ISA") = TW_ISA_NAME;
  m.def("cpu_isas", &cpu_isas);
  nb::class_<ChainKernels>(m, "ChainKernels")
      .def(nb::init<In3, In2, In1, In2, In3, In1, In1>(), nb::arg("placement_rotation"),
           nb::arg("placement_translation"), nb::arg("mass"), nb::arg("com"), nb::arg("inertia_origin"),
           nb::arg("armature"), nb::arg("gravity"))
      .def_prop_ro("nq", &ChainKernels::nq)
      .def("gravity", &ChainKernels::gravity, nb::arg("q"), nb::arg("out"))
      .def("momentum_terms", &ChainKernels::momentum_terms, nb::arg("q"), nb::arg("qd"),
           nb::arg("momentum_out"), nb::arg("coriolis_gravity_out"))
      .def("set_link_offsets", &ChainKernels::set_link_offsets, nb::arg("rotation"), nb::arg("translation"))
      .def("link_frames", &ChainKernels::link_frames, nb::arg("q"), nb::arg("rotation_out"),
           nb::arg("origin_out"), nb::arg("jacobian_out"))
      .def("inverse_dynamics", &ChainKernels::inverse_dynamics, nb::arg("q"), nb::arg("qd"), nb::arg("qdd"),
           nb::arg("out"))
      .def("momentum_observer_step", &ChainKernels::momentum_observer_step, nb::arg("q"), nb::arg("qd"),
           nb::arg("has_qd"), nb::arg("tau"), nb::arg("q_cmd"), nb::arg("dt"), nb::arg("terms"),
           nb::arg("thresholds"), nb::arg("settings"), nb::arg("adapting"), nb::arg("state"),
           nb::arg("external_out"), nb::arg("predicted_out"))
      .def("residual_step", &ChainKernels::residual_step, nb::arg("q"), nb::arg("qd"), nb::arg("has_qd"),
           nb::arg("tau"), nb::arg("q_cmd"), nb::arg("dt"), nb::arg("terms"), nb::arg("thresholds"),
           nb::arg("settings"), nb::arg("adapting"), nb::arg("state"), nb::arg("external_out"),
           nb::arg("predicted_out"))
      .def("seed_pf_step", &ChainKernels::seed_pf_step, nb::arg("q_ref"), nb::arg("tau"), nb::arg("sigma_q"),
           nb::arg("sigma_tau"), nb::arg("seed"), nb::arg("step"), nb::arg("particles_out"),
           nb::arg("loglik_out"), nb::arg("prior_out"), nb::arg("mean_out"), nb::arg("predicted_out"));
  m.def("draw_truncated_normal", &draw_truncated_normal, nb::arg("seed"), nb::arg("step"), nb::arg("out"));
  m.def("resampling_offset", &resampling_offset, nb::arg("seed"), nb::arg("step"));
  m.def("systematic_indices", &systematic_indices_of, nb::arg("cdf"), nb::arg("u0"),
        nb::arg("index_out"));
  m.def("draw_birth_uniforms", &draw_birth_uniforms, nb::arg("seed"), nb::arg("step"), nb::arg("out"));
  m.def("contact_fit", &contact_fit, nb::arg("rotation"), nb::arg("origin"), nb::arg("jacobian"), nb::arg("link"),
        nb::arg("point"), nb::arg("normal"), nb::arg("y"), nb::arg("weight"), nb::arg("mu"), nb::arg("ridge"),
        nb::arg("max_force"), nb::arg("force_out"), nb::arg("cost_out"));
  m.def("dynamics_pf_step", &dynamics_pf_step, nb::arg("rotation"), nb::arg("origin"), nb::arg("jacobian"),
        nb::arg("cap_start"), nb::arg("cap_axis"), nb::arg("cap_radius"), nb::arg("cap_u"), nb::arg("cap_v"),
        nb::arg("cap_end"), nb::arg("link_in"), nb::arg("point_in"), nb::arg("y"), nb::arg("weight"), nb::arg("mu"), nb::arg("ridge"),
        nb::arg("max_force"), nb::arg("diffusion"), nb::arg("birth_fraction"),
        nb::arg("seed"), nb::arg("step"), nb::arg("link_out"), nb::arg("point_out"), nb::arg("normal_out"),
        nb::arg("force_out"), nb::arg("loglik_out"), nb::arg("index_out"), nb::arg("link_next"),
        nb::arg("point_next"), nb::arg("estimate_out"));
  m.attr("BLOCK") = kBlock;
  nb::set_leak_warnings(false);  // objects alive at interpreter exit (module globals) are not leaks
  m.attr("MAX_JOINTS") = kMaxJoints;
}
