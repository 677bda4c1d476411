// Batched rigid-body kernels for serial chains of revolute joints, vectorized over configurations.
//
// Layout: every joint axis is folded into its placement at model-build time (Python side), so each
// joint turns about its own local z. Configurations are processed in blocks of kBlock lanes held in
// structure-of-arrays form ([joint][lane]); every inner loop runs over lanes and is `omp simd`.
//
// The kernels trust their inputs: shapes, finiteness and contiguity are checked in Python
// (torquewatch.kernels) before any call, because fast-math code does not see NaN.
#include "_chain.hpp"

namespace {

// ---------------------------------------------------------------------------------------------
// Inverse dynamics (RNEA, classical Newton-Euler in joint frames) for one block:
//   tau = M(q) qdd + C(q, qd) qd + g(q) (+ armature * qdd, as Pinocchio's rnea)
void rnea_block(const Chain& ch, const double (*cs)[kBlock], const double (*sn)[kBlock],
                const double (*qd)[kBlock], const double (*qdd)[kBlock], double (*tau)[kBlock]) {
  const int nq = ch.nq;
  alignas(64) double fx[kMaxJoints][kBlock], fy[kMaxJoints][kBlock], fz[kMaxJoints][kBlock];
  alignas(64) double nx[kMaxJoints][kBlock], ny[kMaxJoints][kBlock], nz[kMaxJoints][kBlock];
  // parent state (in the parent frame): angular velocity w, angular acceleration al, classical
  // linear acceleration a of the frame origin; the base accelerates at -g (gravity trick).
  alignas(64) double wx[kBlock], wy[kBlock], wz[kBlock];
  alignas(64) double alx[kBlock], aly[kBlock], alz[kBlock];
  alignas(64) double ax[kBlock], ay[kBlock], az[kBlock];
  TW_SIMD for (int l = 0; l < kBlock; ++l) {
    wx[l] = wy[l] = wz[l] = 0.0;
    alx[l] = aly[l] = alz[l] = 0.0;
    ax[l] = -ch.g[0];
    ay[l] = -ch.g[1];
    az[l] = -ch.g[2];
  }
  for (int j = 0; j < nq; ++j) {
    const Joint& Jj = ch.J[j];
    const double* R = Jj.R;
    const double px = Jj.p[0], py = Jj.p[1], pz = Jj.p[2];
    const double m = Jj.m, cx = Jj.c[0], cy = Jj.c[1], cz = Jj.c[2];
    const double* I = Jj.I;
    TW_SIMD for (int l = 0; l < kBlock; ++l) {
      const double c = cs[j][l], s = sn[j][l];
      // t = a + al x p + w x (w x p)  (acceleration of the child origin, parent frame)
      const double wpx = wy[l] * pz - wz[l] * py;
      const double wpy = wz[l] * px - wx[l] * pz;
      const double wpz = wx[l] * py - wy[l] * px;
      const double tx = ax[l] + (aly[l] * pz - alz[l] * py) + (wy[l] * wpz - wz[l] * wpy);
      const double ty = ay[l] + (alz[l] * px - alx[l] * pz) + (wz[l] * wpx - wx[l] * wpz);
      const double tz = az[l] + (alx[l] * py - aly[l] * px) + (wx[l] * wpy - wy[l] * wpx);
      // rotate w, al, t into the child frame: E = (R Rz(q))^T
      const double rwx = R[0] * wx[l] + R[3] * wy[l] + R[6] * wz[l];
      const double rwy = R[1] * wx[l] + R[4] * wy[l] + R[7] * wz[l];
      const double rwz = R[2] * wx[l] + R[5] * wy[l] + R[8] * wz[l];
      const double ralx = R[0] * alx[l] + R[3] * aly[l] + R[6] * alz[l];
      const double raly = R[1] * alx[l] + R[4] * aly[l] + R[7] * alz[l];
      const double ralz = R[2] * alx[l] + R[5] * aly[l] + R[8] * alz[l];
      const double rtx = R[0] * tx + R[3] * ty + R[6] * tz;
      const double rty = R[1] * tx + R[4] * ty + R[7] * tz;
      const double rtz = R[2] * tx + R[5] * ty + R[8] * tz;
      const double v = qd[j][l], acc = qdd[j][l];
      const double Wx = c * rwx + s * rwy;
      const double Wy = -s * rwx + c * rwy;
      const double Wz = rwz + v;
      const double Ax = c * ralx + s * raly + Wy * v;  // + w x (e_z qd)
      const double Ay = -s * ralx + c * raly - Wx * v;
      const double Az = ralz + acc;
      const double Lx = c * rtx + s * rty;
      const double Ly = -s * rtx + c * rty;
      const double Lz = rtz;
      // link force: f = m (a + al x c + w x (w x c))
      const double wcx = Wy * cz - Wz * cy, wcy = Wz * cx - Wx * cz, wcz = Wx * cy - Wy * cx;
      fx[j][l] = m * (Lx + (Ay * cz - Az * cy) + (Wy * wcz - Wz * wcy));
      fy[j][l] = m * (Ly + (Az * cx - Ax * cz) + (Wz * wcx - Wx * wcz));
      fz[j][l] = m * (Lz + (Ax * cy - Ay * cx) + (Wx * wcy - Wy * wcx));
      // link moment about the origin: n = I al + w x (I w) + m c x a
      const double Iwx = I[0] * Wx + I[1] * Wy + I[2] * Wz;
      const double Iwy = I[3] * Wx + I[4] * Wy + I[5] * Wz;
      const double Iwz = I[6] * Wx + I[7] * Wy + I[8] * Wz;
      nx[j][l] = I[0] * Ax + I[1] * Ay + I[2] * Az + (Wy * Iwz - Wz * Iwy) + m * (cy * Lz - cz * Ly);
      ny[j][l] = I[3] * Ax + I[4] * Ay + I[5] * Az + (Wz * Iwx - Wx * Iwz) + m * (cz * Lx - cx * Lz);
      nz[j][l] = I[6] * Ax + I[7] * Ay + I[8] * Az + (Wx * Iwy - Wy * Iwx) + m * (cx * Ly - cy * Lx);
      wx[l] = Wx; wy[l] = Wy; wz[l] = Wz;
      alx[l] = Ax; aly[l] = Ay; alz[l] = Az;
      ax[l] = Lx; ay[l] = Ly; az[l] = Lz;
    }
  }
  // backward: F_j += X_{j+1} F_{j+1}, N_j += X_{j+1} N_{j+1} + p_{j+1} x (X_{j+1} F_{j+1})
  for (int j = nq - 1; j >= 0; --j) {
    const double arm = ch.J[j].armature;
    TW_SIMD for (int l = 0; l < kBlock; ++l) tau[j][l] = nz[j][l] + arm * qdd[j][l];
    if (j == 0) break;
    const Joint& Jj = ch.J[j];
    const double* R = Jj.R;
    const double px = Jj.p[0], py = Jj.p[1], pz = Jj.p[2];
    TW_SIMD for (int l = 0; l < kBlock; ++l) {
      const double c = cs[j][l], s = sn[j][l];
      const double ufx = c * fx[j][l] - s * fy[j][l], ufy = s * fx[j][l] + c * fy[j][l], ufz = fz[j][l];
      const double unx = c * nx[j][l] - s * ny[j][l], uny = s * nx[j][l] + c * ny[j][l], unz = nz[j][l];
      const double Fx = R[0] * ufx + R[1] * ufy + R[2] * ufz;
      const double Fy = R[3] * ufx + R[4] * ufy + R[5] * ufz;
      const double Fz = R[6] * ufx + R[7] * ufy + R[8] * ufz;
      const double Nx = R[0] * unx + R[1] * uny + R[2] * unz;
      const double Ny = R[3] * unx + R[4] * uny + R[5] * unz;
      const double Nz = R[6] * unx + R[7] * uny + R[8] * unz;
      fx[j - 1][l] += Fx;
      fy[j - 1][l] += Fy;
      fz[j - 1][l] += Fz;
      nx[j - 1][l] += Nx + (py * Fz - pz * Fy);
      ny[j - 1][l] += Ny + (pz * Fx - px * Fz);
      nz[j - 1][l] += Nz + (px * Fy - py * Fx);
    }
  }
}

// ---------------------------------------------------------------------------------------------
// Counter-based random numbers (the SplitMix64 sequence, indexed): value = f(key, index), no hidden state, so
// draws are reproducible from (seed, step) and independent of how the work is split into blocks.
inline uint64_t mix64(uint64_t z) {
  z += 0x9E3779B97F4A7C15ull;
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  return z ^ (z >> 31);
}
inline double uniform_open(uint64_t key, uint64_t index) {  // in (0, 1)
  return (static_cast<double>(mix64(key + index * 0x9E3779B97F4A7C15ull) >> 11) + 0.5) * 0x1.0p-53;
}
inline uint64_t step_key(uint64_t seed, uint64_t step) { return mix64(seed ^ mix64(step + 0x51ED27ull)); }
constexpr uint64_t kRedrawStream = 0xA5A5A5A5DEADBEEFull;
constexpr uint64_t kResampleStream = 0x0123456789ABCDEFull;
constexpr double kTwoPi = 6.283185307179586476925286766559;

// Standard normal truncated to [-3, 3]: Box-Muller (both outputs) on counter-based uniforms; a draw outside
// (0.27 %) is redrawn from a separate stream until it falls inside.
// Two uniforms in (0, 1) with 32-bit resolution from one hash (enough for particle noise).
inline void uniform_pair(uint64_t key, uint64_t index, double& u1, double& u2) {
  const uint64_t bits = mix64(key + index * 0x9E3779B97F4A7C15ull);
  u1 = (static_cast<double>(bits >> 32) + 0.5) * 0x1.0p-32;
  u2 = (static_cast<double>(bits & 0xFFFFFFFFull) + 0.5) * 0x1.0p-32;
}

void truncated_normal(uint64_t key, int64_t count, double* out) {
  const int64_t pairs = (count + 1) / 2;
  const int64_t full = count / 2;
  TW_SIMD for (int64_t k = 0; k < full; ++k) {
    double u1, u2, s, c;
    uniform_pair(key, static_cast<uint64_t>(k), u1, u2);
    const double radius = std::sqrt(-2.0 * log_lane(u1));
    sincos_lane(kTwoPi * u2, s, c);
    out[2 * k] = radius * c;
    out[2 * k + 1] = radius * s;
  }
  if (pairs > full) {
    double u1, u2;
    uniform_pair(key, static_cast<uint64_t>(full), u1, u2);
    out[count - 1] = std::sqrt(-2.0 * log_lane(u1)) * std::cos(kTwoPi * u2);
  }
  const uint64_t redraw_key = key ^ kRedrawStream;
  constexpr int64_t kScan = 64;  // find the few draws outside +-3 by a vectorized max per chunk
  for (int64_t start = 0; start < count; start += kScan) {
    const int64_t stop = std::min(count, start + kScan);
    double largest = 0.0;
    TW_SIMD for (int64_t i = start; i < stop; ++i) largest = std::max(largest, std::fabs(out[i]));
    if (largest <= 3.0) continue;
    for (int64_t i = start; i < stop; ++i) {
      uint64_t attempt = 0;
      while (std::fabs(out[i]) > 3.0) {
        double u1, u2;
        uniform_pair(redraw_key, (static_cast<uint64_t>(i) << 20) + attempt++, u1, u2);
        out[i] = std::sqrt(-2.0 * log_lane(u1)) * std::cos(kTwoPi * u2);
      }
    }
  }
}


class ChainKernels {
 public:
  ChainKernels(In3 R, In2 p, In1 mass, In2 com, In3 inertia, In1 armature, In1 gravity)
      : ch_(make_chain(R, p, mass, com, inertia, armature, gravity)) {}

  int nq() const { return ch_.nq; }

  // Returns false (output incomplete) when an input holds NaN or inf.
  bool gravity(In2 q, Out2 out) const {
    const int n = static_cast<int>(q.shape(0));
    const double* qp = q.data();
    double* op = out.data();
    nb::gil_scoped_release release;
    alignas(64) double qb[kMaxJoints][kBlock], cs[kMaxJoints][kBlock], sn[kMaxJoints][kBlock],
        tb[kMaxJoints][kBlock];
    for (int row = 0; row < n; row += kBlock) {
      if (!gather(qp, n, row, ch_.nq, qb)) return false;
      sincos_block(ch_.nq, qb, cs, sn);
      gravity_block(ch_, cs, sn, tb);
      scatter(tb, n, row, ch_.nq, op);
    }
    return true;
  }

  bool inverse_dynamics(In2 q, In2 qd, In2 qdd, Out2 out) const {
    const int n = static_cast<int>(q.shape(0));
    const double *qp = q.data(), *vp = qd.data(), *ap = qdd.data();
    double* op = out.data();
    nb::gil_scoped_release release;
    alignas(64) double qb[kMaxJoints][kBlock], vb[kMaxJoints][kBlock], ab[kMaxJoints][kBlock],
        cs[kMaxJoints][kBlock], sn[kMaxJoints][kBlock], tb[kMaxJoints][kBlock];
    for (int row = 0; row < n; row += kBlock) {
      const bool finite = gather(qp, n, row, ch_.nq, qb) & gather(vp, n, row, ch_.nq, vb) &
                          gather(ap, n, row, ch_.nq, ab);
      if (!finite) return false;
      sincos_block(ch_.nq, qb, cs, sn);
      rnea_block(ch_, cs, sn, vb, ab, tb);
      scatter(tb, n, row, ch_.nq, op);
    }
    return true;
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
    const int nq = ch_.nq;
    const int n = static_cast<int>(particles_out.shape(0));
    double* prior = prior_out.data();
    double* ll = loglik_out.data();
    double* post = particles_out.data();
    double* mean = mean_out.data();
    double* predicted = predicted_out.data();
    double qr[kMaxJoints], tr[kMaxJoints];
    for (int j = 0; j < nq; ++j) {
      qr[j] = q_ref(j);
      tr[j] = tau(j);
    }
    nb::gil_scoped_release release;
    const uint64_t key = step_key(seed, step);
    truncated_normal(key, static_cast<int64_t>(n) * nq, prior);
    const double inv_var = 1.0 / (sigma_tau * sigma_tau);
    const double log_norm = -nq * (std::log(sigma_tau) + 0.5 * std::log(kTwoPi));
    alignas(64) double qb[kMaxJoints][kBlock], cs[kMaxJoints][kBlock], sn[kMaxJoints][kBlock],
        tb[kMaxJoints][kBlock], llb[kBlock], wb[kBlock];
    // running weighted sums of x and g(x) (weights exp(log p - running_max), rescaled when it grows)
    double running_max = std::numeric_limits<double>::lowest(), sum_w = 0.0, sum_x[kMaxJoints] = {0.0}, sum_g[kMaxJoints] = {0.0};
    // x = q_ref + d with |d| <= 3 sigma_q: when that is small, sin/cos x by the addition formula with
    // short series in d (error below 3e-15 for |d| <= 0.1 rad) instead of a full range reduction
    const bool small_offsets = 3.0 * sigma_q <= 0.1;
    double sin_ref[kMaxJoints], cos_ref[kMaxJoints];
    for (int j = 0; j < nq; ++j) sincos_lane(qr[j], sin_ref[j], cos_ref[j]);
    alignas(64) double db[kMaxJoints][kBlock];
    for (int row = 0; row < n; row += kBlock) {
      const int valid = std::min(kBlock, n - row);
      double* block = prior + static_cast<int64_t>(row) * nq;
      if (valid == kBlock) {
        for (int j = 0; j < nq; ++j) {
          TW_SIMD for (int l = 0; l < kBlock; ++l) {
            const double d = sigma_q * block[l * nq + j];
            block[l * nq + j] = qr[j] + d;
            qb[j][l] = qr[j] + d;
            db[j][l] = d;
          }
        }
      } else {
        for (int j = 0; j < nq; ++j)
          for (int l = 0; l < kBlock; ++l) {
            const double d = l < valid ? sigma_q * block[l * nq + j] : 0.0;
            if (l < valid) block[l * nq + j] = qr[j] + d;
            qb[j][l] = qr[j] + d;
            db[j][l] = d;
          }
      }
      if (small_offsets) {
        for (int j = 0; j < nq; ++j) {
          TW_SIMD for (int l = 0; l < kBlock; ++l) {
            const double d = db[j][l], z = d * d;
            const double sd = d * (1.0 - z * (1.0 / 6 - z * (1.0 / 120 - z * (1.0 / 5040))));
            const double cd = 1.0 - z * (0.5 - z * (1.0 / 24 - z * (1.0 / 720 - z * (1.0 / 40320))));
            sn[j][l] = sin_ref[j] * cd + cos_ref[j] * sd;
            cs[j][l] = cos_ref[j] * cd - sin_ref[j] * sd;
          }
        }
      } else {
        sincos_block(nq, qb, cs, sn);
      }
      gravity_block(ch_, cs, sn, tb);
      TW_SIMD for (int l = 0; l < kBlock; ++l) llb[l] = 0.0;
      for (int j = 0; j < nq; ++j) {
        TW_SIMD for (int l = 0; l < kBlock; ++l) {
          const double r = tr[j] - tb[j][l];
          llb[l] += r * r;
        }
      }
      double block_max = std::numeric_limits<double>::lowest();
      for (int l = 0; l < valid; ++l) {
        llb[l] = log_norm - 0.5 * inv_var * llb[l];
        ll[row + l] = llb[l];
        block_max = std::max(block_max, llb[l]);
      }
      if (block_max > running_max) {
        const double rescale = std::exp(running_max - block_max);
        sum_w *= rescale;
        for (int j = 0; j < nq; ++j) {
          sum_x[j] *= rescale;
          sum_g[j] *= rescale;
        }
        running_max = block_max;
      }
      TW_SIMD for (int l = 0; l < kBlock; ++l) wb[l] = l < valid ? std::exp(llb[l] - running_max) : 0.0;
      for (int l = 0; l < kBlock; ++l) sum_w += wb[l];
      for (int j = 0; j < nq; ++j) {
        double sx = 0.0, sg = 0.0;
        TW_SIMD for (int l = 0; l < kBlock; ++l) {
          sx += wb[l] * qb[j][l];
          sg += wb[l] * tb[j][l];
        }
        sum_x[j] += sx;
        sum_g[j] += sg;
      }
    }
    for (int j = 0; j < nq; ++j) {
      mean[j] = sum_x[j] / sum_w;
      predicted[j] = sum_g[j] / sum_w;
    }
    const double mx = running_max;
    std::vector<double> cdf(n);
    TW_SIMD for (int i = 0; i < n; ++i) cdf[i] = std::exp(ll[i] - mx);
    double acc = 0.0;
    for (int i = 0; i < n; ++i) {
      acc += cdf[i];
      cdf[i] = acc;
    }
    const double log_eta = mx + std::log(acc) - std::log(static_cast<double>(n));
    // systematic resampling: u_k = (u0 + k) / N against the normalized cumulative weights
    const double u0 = uniform_open(key ^ kResampleStream, 0);
    const double scale = acc / n;
    int src = 0;
    for (int k = 0; k < n; ++k) {
      const double u = (u0 + k) * scale;
      while (src < n - 1 && cdf[src] < u) ++src;
      std::memcpy(post + static_cast<int64_t>(k) * nq, prior + static_cast<int64_t>(src) * nq,
                  sizeof(double) * nq);
    }
    return log_eta;
  }

 private:
  Chain ch_;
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
                   // end_cap (1: the end hemisphere is contact surface)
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

struct FitSettings {
  double mu, ridge, max_force;
};

// Keep a support set's solution a (zero off the set) when it is feasible (a >= 0) and its cost y'y - a'h beats the
// best so far; `values` holds a on the set's indices I... (compile time: the selects unroll).
template <int... I>
inline void keep_if_better(const double (&cost)[kBlock], const double (&values)[sizeof...(I)][kBlock],
                           double (&best_cost)[kBlock], double (&best)[4][kBlock]) {
  constexpr int index[] = {I...};
  constexpr int k = sizeof...(I);
  TW_SIMD for (int l = 0; l < kBlock; ++l) {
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
inline void try_support(const double (&G)[4][4][kBlock], const double (&h)[4][kBlock], const double (&yy)[kBlock],
                        double (&best_cost)[kBlock], double (&best)[4][kBlock]) {
  alignas(64) double a[1][kBlock], cost[kBlock];
  TW_SIMD for (int l = 0; l < kBlock; ++l) {
    a[0][l] = h[A][l] / G[A][A][l];
    cost[l] = yy[l] - a[0][l] * h[A][l];
  }
  keep_if_better<A>(cost, a, best_cost, best);
}

template <int A, int B>
inline void try_support(const double (&G)[4][4][kBlock], const double (&h)[4][kBlock], const double (&yy)[kBlock],
                        double (&best_cost)[kBlock], double (&best)[4][kBlock]) {
  alignas(64) double a[2][kBlock], cost[kBlock];
  TW_SIMD for (int l = 0; l < kBlock; ++l) {
    const double g00 = G[A][A][l], g01 = G[A][B][l], g11 = G[B][B][l], h0 = h[A][l], h1 = h[B][l];
    const double inv_det = 1.0 / (g00 * g11 - g01 * g01);
    a[0][l] = (g11 * h0 - g01 * h1) * inv_det;
    a[1][l] = (g00 * h1 - g01 * h0) * inv_det;
    cost[l] = yy[l] - (a[0][l] * h0 + a[1][l] * h1);
  }
  keep_if_better<A, B>(cost, a, best_cost, best);
}

template <int A, int B, int C>
inline void try_support(const double (&G)[4][4][kBlock], const double (&h)[4][kBlock], const double (&yy)[kBlock],
                        double (&best_cost)[kBlock], double (&best)[4][kBlock]) {
  alignas(64) double a[3][kBlock], cost[kBlock];
  TW_SIMD for (int l = 0; l < kBlock; ++l) {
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
inline void try_support(const double (&G)[4][4][kBlock], const double (&h)[4][kBlock], const double (&yy)[kBlock],
                        double (&best_cost)[kBlock], double (&best)[4][kBlock]) {
  alignas(64) double a[4][kBlock], cost[kBlock];
  TW_SIMD for (int l = 0; l < kBlock; ++l) {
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
// forces (count, 3) and costs (count,). Blocks of kBlock hypotheses are processed lane-parallel; the optimum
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
  for (int64_t row = 0; row < count; row += kBlock) {
    const int valid = static_cast<int>(std::min<int64_t>(kBlock, count - row));
    alignas(64) double D[4][3][kBlock], B[3][kMaxJoints][kBlock];
    for (int l = 0; l < kBlock; ++l) {
      const int64_t i = row + std::min(l, valid - 1);
      const int k = links[i];
      const double* R = lf.R + 9 * k;
      const double* J = lf.J + static_cast<int64_t>(6) * nq * k;
      double r[3], nw[3];
      rotate(R, points + 3 * i, r);
      rotate(R, normals + 3 * i, nw);
      double helper[3] = {1.0, 0.0, 0.0};
      if (std::fabs(nw[0]) > 0.9) helper[0] = 0.0, helper[1] = 1.0;
      double t1[3] = {nw[1] * helper[2] - nw[2] * helper[1], nw[2] * helper[0] - nw[0] * helper[2],
                      nw[0] * helper[1] - nw[1] * helper[0]};
      const double t1n = 1.0 / std::sqrt(t1[0] * t1[0] + t1[1] * t1[1] + t1[2] * t1[2]);
      for (double& c : t1) c *= t1n;
      const double t2[3] = {nw[1] * t1[2] - nw[2] * t1[1], nw[2] * t1[0] - nw[0] * t1[2],
                            nw[0] * t1[1] - nw[1] * t1[0]};
      for (int c = 0; c < 3; ++c) {  // friction pyramid edges: -n + mu (+-t1 or +-t2), unit length
        D[0][c][l] = edge_norm * (-nw[c] + fs.mu * t1[c]);
        D[1][c][l] = edge_norm * (-nw[c] - fs.mu * t1[c]);
        D[2][c][l] = edge_norm * (-nw[c] + fs.mu * t2[c]);
        D[3][c][l] = edge_norm * (-nw[c] - fs.mu * t2[c]);
      }
      for (int j = 0; j < nq; ++j) {  // B = J_c W (3 x nq), with J_c column j = Jv_j - r x Jw_j
        const double wx = J[3 * nq + j], wy = J[4 * nq + j], wz = J[5 * nq + j];
        B[0][j][l] = w[j] * (J[0 * nq + j] - (r[1] * wz - r[2] * wy));
        B[1][j][l] = w[j] * (J[1 * nq + j] - (r[2] * wx - r[0] * wz));
        B[2][j][l] = w[j] * (J[2 * nq + j] - (r[0] * wy - r[1] * wx));
      }
    }
    // force-space normal equations G3 = B B^T (3 x 3), h3 = B yw
    alignas(64) double G3[3][3][kBlock], h3[3][kBlock];
    for (int c = 0; c < 3; ++c) {
      for (int d = c; d < 3; ++d) {
        TW_SIMD for (int l = 0; l < kBlock; ++l) {
          double sum = 0.0;
          for (int j = 0; j < nq; ++j) sum += B[c][j][l] * B[d][j][l];
          G3[c][d][l] = sum;
          G3[d][c][l] = sum;
        }
      }
      TW_SIMD for (int l = 0; l < kBlock; ++l) {
        double sum = 0.0;
        for (int j = 0; j < nq; ++j) sum += B[c][j][l] * yw[j];
        h3[c][l] = sum;
      }
    }
    // edge space: G = D^T G3 D + ridge I (4 x 4), h = D^T h3
    alignas(64) double G[4][4][kBlock], h[4][kBlock], yy[kBlock], best_cost[kBlock], best[4][kBlock];
    for (int m = 0; m < 4; ++m) {
      for (int n = m; n < 4; ++n) {
        TW_SIMD for (int l = 0; l < kBlock; ++l) {
          double sum = 0.0;
          for (int c = 0; c < 3; ++c)
            for (int d = 0; d < 3; ++d) sum += D[m][c][l] * G3[c][d][l] * D[n][d][l];
          G[m][n][l] = sum + (m == n ? fs.ridge : 0.0);
          G[n][m][l] = G[m][n][l];
        }
      }
      TW_SIMD for (int l = 0; l < kBlock; ++l) h[m][l] = D[m][0][l] * h3[0][l] + D[m][1][l] * h3[1][l] + D[m][2][l] * h3[2][l];
    }
    TW_SIMD for (int l = 0; l < kBlock; ++l) {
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
  const double* s = cap.start + 3 * k;
  const double* ax = cap.axis + 3 * k;
  const double radius = cap.radius[k];
  const double len2 = ax[0] * ax[0] + ax[1] * ax[1] + ax[2] * ax[2];
  const double t_free = len2 > 1e-12 ? ((p[0] - s[0]) * ax[0] + (p[1] - s[1]) * ax[1] + (p[2] - s[2]) * ax[2]) / len2 : 1.0;
  const bool on_cap = cap.end_cap[k] > 0.5 && t_free > 1.0;
  const double t = std::min(1.0, std::max(0.0, t_free));
  double d[3], c[3];
  for (int a = 0; a < 3; ++a) {
    c[a] = s[a] + t * ax[a];
    d[a] = p[a] - c[a];
  }
  if (!on_cap && len2 > 1e-12) {  // on the cylinder: the radial direction only
    const double along = (d[0] * ax[0] + d[1] * ax[1] + d[2] * ax[2]) / len2;
    for (int a = 0; a < 3; ++a) d[a] -= along * ax[a];
  }
  const double dn = std::sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
  if (dn < 1e-9) {  // on the axis: leave along the capsule's u direction
    for (int a = 0; a < 3; ++a) d[a] = cap.u[3 * k + a];
  } else {
    for (double& x : d) x /= dn;
  }
  for (int a = 0; a < 3; ++a) {
    normal[a] = d[a];
    point[a] = c[a] + radius * d[a];
  }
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

using In1i = nb::ndarray<const int32_t, nb::ndim<1>, nb::c_contig, nb::device::cpu>;
using Out1i = nb::ndarray<int32_t, nb::ndim<1>, nb::c_contig, nb::device::cpu>;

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

// One update of the contact particle filter's location posterior (DESIGN section 4), in one pass:
//   proposal: with probability birth_fraction (or when the particle has no link yet, -1) a fresh point
//     uniform on a uniformly chosen link; otherwise the point moved by N(0, diffusion^2 I)
//     (truncated at +-3) and projected back onto its capsule;
//   fit: force and cost of every proposed hypothesis (contact_fit above); log-likelihood -cost / 2;
//   systematic resampling by the likelihoods: index_out (N,) into the proposal.
// Returns log of the mean likelihood of the proposals, log((1/N) sum exp(-cost / 2)).
double dynamics_pf_step(In3 rotation, In2 origin, In3 jacobian, In2 cap_start, In2 cap_axis, In1 cap_radius,
                        In2 cap_u, In2 cap_v, In1 cap_end, In1i link_in, In2 point_in, In1 y, In1 weight, double mu, double ridge,
                        double max_force, double diffusion, double birth_fraction, uint64_t seed,
                        uint64_t step, Out1i link_out, Out2 point_out, Out2 normal_out, Out2 force_out,
                        Out1 loglik_out, Out1i index_out) {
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
  nb::gil_scoped_release release;
  const uint64_t key = step_key(seed, step);
  std::vector<double> noise(static_cast<size_t>(3 * n));
  truncated_normal(key, 3 * n, noise.data());
  const uint64_t birth_key = key ^ kBirthStream;
  double running_max = std::numeric_limits<double>::lowest();
  for (int64_t i = 0; i < n; ++i) {
    const double u_birth = uniform_open(birth_key, static_cast<uint64_t>(4 * i));
    if (u_birth < birth_fraction || lk_in[i] < 0) {
      const double u_link = uniform_open(birth_key, static_cast<uint64_t>(4 * i + 1));
      const int k = std::min(nq - 1, static_cast<int>(u_link * nq));
      const double u1 = uniform_open(birth_key, static_cast<uint64_t>(4 * i + 2));
      const double u2 = uniform_open(birth_key, static_cast<uint64_t>(4 * i + 3));
      double raw[3];
      capsule_surface_point(cap, k, u1, u2, raw);
      lk[i] = k;
      project_to_capsule(cap, k, raw, p + 3 * i, nr + 3 * i);
    } else {
      double moved[3];
      for (int a = 0; a < 3; ++a) moved[a] = p_in[3 * i + a] + diffusion * noise[3 * i + a];
      lk[i] = lk_in[i];
      project_to_capsule(cap, lk_in[i], moved, p + 3 * i, nr + 3 * i);
    }
  }
  fit_contacts_block(lf, fs, yp, wp, lk, p, nr, n, f, ll);
  for (int64_t i = 0; i < n; ++i) {
    ll[i] *= -0.5;
    running_max = std::max(running_max, ll[i]);
  }
  std::vector<double> cdf(static_cast<size_t>(n));
  double acc = 0.0;
  for (int64_t i = 0; i < n; ++i) {
    acc += std::exp(ll[i] - running_max);
    cdf[i] = acc;
  }
  const double u0 = uniform_open(key ^ kResampleStream, 0);
  const double scale = acc / static_cast<double>(n);
  int64_t src = 0;
  for (int64_t k = 0; k < n; ++k) {
    const double u = (u0 + static_cast<double>(k)) * scale;
    while (src < n - 1 && cdf[src] < u) ++src;
    index[k] = static_cast<int32_t>(src);
  }
  return running_max + std::log(acc) - std::log(static_cast<double>(n));
}

}  // namespace

NB_MODULE(_kernels, m) {
  m.doc() = "Compiled batched dynamics kernels (use torquewatch.kernels, which validates inputs).";
  nb::class_<ChainKernels>(m, "ChainKernels")
      .def(nb::init<In3, In2, In1, In2, In3, In1, In1>(), nb::arg("placement_rotation"),
           nb::arg("placement_translation"), nb::arg("mass"), nb::arg("com"), nb::arg("inertia_origin"),
           nb::arg("armature"), nb::arg("gravity"))
      .def_prop_ro("nq", &ChainKernels::nq)
      .def("gravity", &ChainKernels::gravity, nb::arg("q"), nb::arg("out"))
      .def("inverse_dynamics", &ChainKernels::inverse_dynamics, nb::arg("q"), nb::arg("qd"), nb::arg("qdd"),
           nb::arg("out"))
      .def("seed_pf_step", &ChainKernels::seed_pf_step, nb::arg("q_ref"), nb::arg("tau"), nb::arg("sigma_q"),
           nb::arg("sigma_tau"), nb::arg("seed"), nb::arg("step"), nb::arg("particles_out"),
           nb::arg("loglik_out"), nb::arg("prior_out"), nb::arg("mean_out"), nb::arg("predicted_out"));
  m.def("draw_truncated_normal", &draw_truncated_normal, nb::arg("seed"), nb::arg("step"), nb::arg("out"));
  m.def("resampling_offset", &resampling_offset, nb::arg("seed"), nb::arg("step"));
  m.def("draw_birth_uniforms", &draw_birth_uniforms, nb::arg("seed"), nb::arg("step"), nb::arg("out"));
  m.def("contact_fit", &contact_fit, nb::arg("rotation"), nb::arg("origin"), nb::arg("jacobian"), nb::arg("link"),
        nb::arg("point"), nb::arg("normal"), nb::arg("y"), nb::arg("weight"), nb::arg("mu"), nb::arg("ridge"),
        nb::arg("max_force"), nb::arg("force_out"), nb::arg("cost_out"));
  m.def("dynamics_pf_step", &dynamics_pf_step, nb::arg("rotation"), nb::arg("origin"), nb::arg("jacobian"),
        nb::arg("cap_start"), nb::arg("cap_axis"), nb::arg("cap_radius"), nb::arg("cap_u"), nb::arg("cap_v"),
        nb::arg("cap_end"), nb::arg("link_in"), nb::arg("point_in"), nb::arg("y"), nb::arg("weight"), nb::arg("mu"), nb::arg("ridge"),
        nb::arg("max_force"), nb::arg("diffusion"), nb::arg("birth_fraction"),
        nb::arg("seed"), nb::arg("step"), nb::arg("link_out"), nb::arg("point_out"), nb::arg("normal_out"),
        nb::arg("force_out"), nb::arg("loglik_out"), nb::arg("index_out"));
  m.attr("BLOCK") = kBlock;
  nb::set_leak_warnings(false);  // objects alive at interpreter exit (module globals) are not leaks
  m.attr("MAX_JOINTS") = kMaxJoints;
}
