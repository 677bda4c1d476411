// The batched kernels (calls over many configurations or particles at once, 64 rows or more), compiled with the
// module's widest vectors (CMakeLists.txt sets TW_VECTOR_BYTES: 512-bit in the AVX-512 module, where the width
// pays). The per-sample kernels (_kernels.cpp) use 256-bit vectors there: AVX-512 arithmetic lowers the core's
// clock for a while, and the Python code around a per-sample call (the detectors' updates) then runs slower too.
#include "_chain.hpp"

namespace torquewatch {

bool gravity_rows_wide(const Chain& ch, const double* q, int n, double* out) { return gravity_rows(ch, q, n, out); }

bool inverse_dynamics_rows_wide(const Chain& ch, const double* q, const double* qd, const double* qdd, int n,
                                double* out) {
  return inverse_dynamics_rows(ch, q, qd, qdd, n, out);
}

// One update of the seed's particle filter (DESIGN section 3), all in one pass:
//   x_n = q_ref + sigma_q * e_n, e_n ~ N(0, I) truncated at +-3      (prior particles, (N, nq))
//   log p_n = sum_i log N(tau_i - g_i(x_n); 0, sigma_tau^2)           (log likelihood, (N,))
//   log eta = logsumexp(log p) - log N                                 (returned)
//   systematic resampling of x by p into particles_out                 ((N, nq))
//   posterior means of x and of g(x) (weights p_n) into mean_out and predicted_out ((nq,))
double seed_pf_rows(const Chain& ch, const double* q_ref, const double* tau, double sigma_q, double sigma_tau,
                    uint64_t seed, uint64_t step, int n, double* post, double* ll, double* prior, double* mean,
                    double* predicted) {
  const int nq = ch.nq;
  double qr[kMaxJoints], tr[kMaxJoints];
  for (int j = 0; j < nq; ++j) {
    qr[j] = q_ref[j];
    tr[j] = tau[j];
  }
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
  alignas(64) double qr_rows[kBlock * kMaxJoints], offsets[kBlock * kMaxJoints];  // q_ref repeated; a block's d
  for (int i = 0; i < kBlock * nq; ++i) qr_rows[i] = qr[i % nq];
  for (int row = 0; row < n; row += kBlock) {
    const int valid = std::min(kBlock, n - row);
    double* block = prior + static_cast<int64_t>(row) * nq;
    // along the rows: the offsets d, then the prior in place; across (strided loads) into the block's lanes.
    // Each step reads d from memory, so no step fuses sigma_q e + q_ref into one rounding: x = q_ref + d as
    // written (and as the reference computes it), the same in the prior and in the lanes.
    const int values = valid * nq;
    TW_SIMD for (int i = 0; i < values; ++i) offsets[i] = sigma_q * block[i];
    TW_SIMD for (int i = 0; i < values; ++i) block[i] = qr_rows[i] + offsets[i];
    if (valid == kBlock) {
      for (int j = 0; j < nq; ++j) {
        TW_SIMD for (int l = 0; l < kBlock; ++l) {
          db[j][l] = offsets[l * nq + j];
          qb[j][l] = qr[j] + db[j][l];
        }
      }
    } else {  // the tail block: lanes past the last particle hold q_ref (d = 0)
      for (int j = 0; j < nq; ++j)
        for (int l = 0; l < kBlock; ++l) {
          db[j][l] = l < valid ? offsets[l * nq + j] : 0.0;
          qb[j][l] = qr[j] + db[j][l];
        }
    }
    const int first = ch.first_angle;  // joint 0's sin and cos unused when it turns about gravity
    if (small_offsets) {
      for (int j = first; j < nq; ++j) {
        TW_SIMD for (int l = 0; l < kBlock; ++l) {
          const double d = db[j][l], z = d * d;
          const double sd = d * (1.0 - z * (1.0 / 6 - z * (1.0 / 120 - z * (1.0 / 5040))));
          const double cd = 1.0 - z * (0.5 - z * (1.0 / 24 - z * (1.0 / 720 - z * (1.0 / 40320))));
          sn[j][l] = sin_ref[j] * cd + cos_ref[j] * sd;
          cs[j][l] = cos_ref[j] * cd - sin_ref[j] * sd;
        }
      }
    } else {
      sincos_block(nq - first, qb + first, cs + first, sn + first);
    }
    gravity_block(ch, cs, sn, tb);
    TW_SIMD for (int l = 0; l < kBlock; ++l) llb[l] = 0.0;
    for (int j = 0; j < nq; ++j) {
      TW_SIMD for (int l = 0; l < kBlock; ++l) {
        const double r = tr[j] - tb[j][l];
        llb[l] += r * r;
      }
    }
    double block_max = std::numeric_limits<double>::lowest();
    _Pragma("omp simd reduction(max:block_max)") for (int l = 0; l < kBlock; ++l) {
      llb[l] = log_norm - 0.5 * inv_var * llb[l];
      block_max = std::max(block_max, l < valid ? llb[l] : std::numeric_limits<double>::lowest());
    }
    std::copy(llb, llb + valid, ll + row);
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
  std::vector<double> cdf(n);
  const double total = cumulative_weights(ll, running_max, n, cdf.data());
  const double log_eta = running_max + std::log(total) - std::log(static_cast<double>(n));
  std::vector<int32_t> index(n);
  systematic_indices(cdf.data(), n, uniform_open(key ^ kResampleStream, 0), index.data());
#if defined(__AVX512F__)
  if (nq <= 8) {  // a row in one masked vector load and store
    const __mmask8 row_mask = static_cast<__mmask8>((1u << nq) - 1u);
    for (int k = 0; k < n; ++k)
      _mm512_mask_storeu_pd(post + static_cast<int64_t>(k) * nq, row_mask,
                            _mm512_maskz_loadu_pd(row_mask, prior + static_cast<int64_t>(index[k]) * nq));
    return log_eta;
  }
#elif defined(__AVX2__)
  if (nq <= 8) {  // a row in two masked 256-bit loads and whole stores, rows in order: a store's lanes past the
                  // row fall on the next rows, written after it; the last row's by masked stores (slow on AMD)
    const __m256i low = row_segment_mask(nq, 0), high = row_segment_mask(nq, 4);
    for (int k = 0; k < n; ++k) {
      const double* from = prior + static_cast<int64_t>(index[k]) * nq;
      double* to = post + static_cast<int64_t>(k) * nq;
      const __m256d a = _mm256_maskload_pd(from, low);
      const __m256d b = nq > 4 ? _mm256_maskload_pd(from + 4, high) : _mm256_setzero_pd();
      if (static_cast<int64_t>(k) * nq + (nq > 4 ? 8 : 4) <= static_cast<int64_t>(n) * nq) {
        _mm256_storeu_pd(to, a);
        if (nq > 4) _mm256_storeu_pd(to + 4, b);
      } else {
        _mm256_maskstore_pd(to, low, a);
        if (nq > 4) _mm256_maskstore_pd(to + 4, high, b);
      }
    }
    return log_eta;
  }
#endif
  for (int k = 0; k < n; ++k) {
    const double* from = prior + static_cast<int64_t>(index[k]) * nq;  // nq values: inline, not a memcpy call
    double* to = post + static_cast<int64_t>(k) * nq;
    for (int j = 0; j < nq; ++j) to[j] = from[j];
  }
  return log_eta;
}

}  // namespace torquewatch
