// Two pieces of the PPO update as one call each: the loss with its gradient, and clipping + Adam
// (mtnerve/fast/ppo.py; compiled as part of extension.cpp).

#include <torch/extension.h>

#include "check.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

// ------------------------------------------------------------------------------------------ the PPO loss
// The clipped-surrogate PPO loss of one minibatch of G groups (mtnerve/ppo/ppo.py's ppo_loss, whose module
// docstring has the formulas), forward and backward in one pass each over the B samples instead of about 220
// small PyTorch ops and 70 autograd nodes. Group g: means (k_g, A_g), log_std (A_g,), values (k_g,), actions
// (k_g, A_g); per sample, concatenated over the groups in order: old log-probs, advantages, returns, old
// values (B,); per group a sample weight w_g (1 / (G k_g) per task, or 1 / B). Elementwise math in float32,
// sums in double. Gradients follow PyTorch's rules where branches meet: max(a, b) splits ties in half, clamp
// passes its bounds. → {loss, policy_loss, value_loss, entropy, approx_kl, clipfrac (0-dim float32),
// saved (B, 4): rho, dL/dlogp factor, dL/dv factor, advantage (the backward's per-sample state)}.
namespace {
constexpr double kHalfLog2Pi = 0.91893853320467274178;  // 0.5 log(2 pi)

void check_groups(const std::vector<torch::Tensor>& means, const std::vector<torch::Tensor>& log_stds,
                  const std::vector<torch::Tensor>& values, const std::vector<torch::Tensor>& actions,
                  const std::vector<double>& group_w, int64_t B) {
  const size_t G = means.size();
  TORCH_CHECK(log_stds.size() == G && values.size() == G && actions.size() == G && group_w.size() == G,
              "ppo_loss: one mean, log std, value, action block and weight per group");
  int64_t rows = 0;
  for (size_t g = 0; g < G; ++g) {
    TORCH_CHECK(means[g].dim() == 2 && actions[g].sizes() == means[g].sizes(), "ppo_loss: means and actions (k, A)");
    TORCH_CHECK(log_stds[g].dim() == 1 && log_stds[g].size(0) == means[g].size(1), "ppo_loss: log std (A,)");
    TORCH_CHECK(values[g].dim() == 1 && values[g].size(0) == means[g].size(0), "ppo_loss: values (k,)");
    rows += means[g].size(0);
  }
  TORCH_CHECK(rows == B, "ppo_loss: the groups hold ", rows, " samples, the per-sample tensors ", B);
}
}  // namespace

std::vector<torch::Tensor> ppo_loss_forward(const std::vector<torch::Tensor>& means_in,
                                            const std::vector<torch::Tensor>& log_stds_in,
                                            const std::vector<torch::Tensor>& values_in,
                                            const std::vector<torch::Tensor>& actions_in, const torch::Tensor& old_logp_in,
                                            const torch::Tensor& adv_in, const torch::Tensor& returns_in,
                                            const torch::Tensor& old_v_in, const std::vector<double>& group_w,
                                            double clip, double vf_coef, double ent_coef, bool clip_value,
                                            bool norm_adv) {
  const int64_t B = old_logp_in.numel();
  check_groups(means_in, log_stds_in, values_in, actions_in, group_w, B);
  auto flat = [](const torch::Tensor& t, const char* name) {
    auto c = t.contiguous();
    check(c, name);
    return c;
  };
  const auto old_logp = flat(old_logp_in, "old log-probs"), adv_t = flat(adv_in, "advantages");
  const auto ret_t = flat(returns_in, "returns"), old_v = flat(old_v_in, "old values");
  TORCH_CHECK(adv_t.numel() == B && ret_t.numel() == B && old_v.numel() == B, "ppo_loss: per-sample tensors (B,)");
  const float *OL = old_logp.data_ptr<float>(), *AD = adv_t.data_ptr<float>(), *R = ret_t.data_ptr<float>(),
              *OV = old_v.data_ptr<float>();

  // Advantages normalised over the minibatch: (A - mean) / (std + 1e-8), std with Bessel's correction.
  std::vector<float> adv(AD, AD + B);
  if (norm_adv && B > 1) {
    double mean = 0, var = 0;
    for (int64_t i = 0; i < B; ++i) mean += AD[i];
    mean /= B;
    for (int64_t i = 0; i < B; ++i) var += (AD[i] - mean) * (AD[i] - mean);
    const double sd = std::sqrt(var / (B - 1));
    for (int64_t i = 0; i < B; ++i) adv[i] = static_cast<float>((AD[i] - mean) / (sd + 1e-8));
  }
  auto saved = torch::empty({B, 4}, old_logp.options());
  float* S = saved.data_ptr<float>();
  double pg = 0, vl = 0, ent = 0, kl = 0, clipped = 0;
  const float lo = static_cast<float>(1 - clip), hi = static_cast<float>(1 + clip), c = static_cast<float>(clip);
  int64_t i = 0;
  for (size_t g = 0; g < means_in.size(); ++g) {
    const auto mean = flat(means_in[g], "means"), act = flat(actions_in[g], "actions");
    const auto ls = flat(log_stds_in[g], "log std"), val = flat(values_in[g], "values");
    const int64_t k = mean.size(0), A = mean.size(1);
    const float *M = mean.data_ptr<float>(), *X = act.data_ptr<float>(), *L = ls.data_ptr<float>(),
                *V = val.data_ptr<float>();
    const float w = static_cast<float>(group_w[g]);
    double ent_g = 0;
    for (int64_t a = 0; a < A; ++a) ent_g += L[a] + 0.5 * (1.0 + 2 * kHalfLog2Pi);
    ent += group_w[g] * k * ent_g;
    for (int64_t r = 0; r < k; ++r, ++i) {
      double logp = 0;
      for (int64_t a = 0; a < A; ++a) {
        const float z = (X[r * A + a] - M[r * A + a]) * std::exp(-L[a]);
        logp += -0.5f * z * z - L[a] - static_cast<float>(kHalfLog2Pi);
      }
      const float lr = static_cast<float>(logp) - OL[i], rho = std::exp(lr);
      const float u1 = -adv[i] * rho, rc = std::min(std::max(rho, lo), hi), u2 = -adv[i] * rc;
      pg += w * std::max(u1, u2);
      // d max(u1, u2) / d rho: u1's path always, u2's only inside the clamp; ties split in half.
      const float g1 = u1 > u2 ? 1.f : (u1 < u2 ? 0.f : 0.5f);
      const float g2 = (1.f - g1) * (rho >= lo && rho <= hi ? 1.f : 0.f);
      S[i * 4 + 0] = rho;
      S[i * 4 + 1] = w * (-adv[i]) * (g1 + g2) * rho;  // dL/dlogp_i
      const float e = V[r] - R[i];
      float dv;
      if (clip_value) {
        const float dvo = V[r] - OV[i], inside = (dvo >= -c && dvo <= c) ? 1.f : 0.f;
        const float vc = OV[i] + std::min(std::max(dvo, -c), c), e2 = vc - R[i];
        const float l1 = e * e, l2 = e2 * e2;
        vl += w * 0.5 * std::max(l1, l2);
        const float h1 = l1 > l2 ? 1.f : (l1 < l2 ? 0.f : 0.5f);
        dv = h1 * e + (1.f - h1) * e2 * inside;
      } else {
        vl += w * 0.5 * e * e;
        dv = e;
      }
      S[i * 4 + 2] = static_cast<float>(vf_coef) * w * dv;  // dL/dv_i
      S[i * 4 + 3] = adv[i];
      kl += (rho - 1.f) - lr;
      clipped += std::abs(rho - 1.f) > c ? 1 : 0;
    }
  }
  auto scalar = [&](double v) { return torch::full({}, static_cast<float>(v), old_logp.options()); };
  const double loss = pg + vf_coef * vl - ent_coef * ent;
  return {scalar(loss), scalar(pg), scalar(vl), scalar(ent), scalar(kl / B), scalar(clipped / B), saved};
}

// grad: dL of the loss (0-dim); saved from the forward → {d means per group, d log std per group, d values per group}.
std::vector<torch::Tensor> ppo_loss_backward(const torch::Tensor& grad, const std::vector<torch::Tensor>& means_in,
                                             const std::vector<torch::Tensor>& log_stds_in,
                                             const std::vector<torch::Tensor>& actions_in, const torch::Tensor& saved,
                                             const std::vector<double>& group_w, double ent_coef) {
  const float g0 = grad.item<float>();
  const float* S = saved.data_ptr<float>();
  std::vector<torch::Tensor> dmeans, dlogs, dvals;
  int64_t i = 0;
  for (size_t g = 0; g < means_in.size(); ++g) {
    const auto mean = means_in[g].contiguous(), act = actions_in[g].contiguous(), ls = log_stds_in[g].contiguous();
    const int64_t k = mean.size(0), A = mean.size(1);
    const float *M = mean.data_ptr<float>(), *X = act.data_ptr<float>(), *L = ls.data_ptr<float>();
    auto dm = torch::empty({k, A}, mean.options());
    auto dv = torch::empty({k}, mean.options());
    float *DM = dm.data_ptr<float>(), *DV = dv.data_ptr<float>();
    std::vector<double> dl(A, -ent_coef * group_w[g] * k);  // the entropy term's gradient
    std::vector<float> inv(A);
    for (int64_t a = 0; a < A; ++a) inv[a] = std::exp(-L[a]);
    for (int64_t r = 0; r < k; ++r, ++i) {
      const float G = g0 * S[i * 4 + 1];
      for (int64_t a = 0; a < A; ++a) {
        const float z = (X[r * A + a] - M[r * A + a]) * inv[a];
        DM[r * A + a] = G * z * inv[a];
        dl[a] += G * (z * z - 1.f);
      }
      DV[r] = g0 * S[i * 4 + 2];
    }
    auto dls = torch::empty({A}, mean.options());
    for (int64_t a = 0; a < A; ++a) dls.data_ptr<float>()[a] = static_cast<float>(g0 * dl[a]);
    dmeans.push_back(dm), dlogs.push_back(dls), dvals.push_back(dv);
  }
  std::vector<torch::Tensor> out = dmeans;
  out.insert(out.end(), dlogs.begin(), dlogs.end());
  out.insert(out.end(), dvals.begin(), dvals.end());
  return out;
}


// ------------------------------------------------------------------------------------------ clipping + Adam
// Global gradient-norm clipping and one Adam step over every parameter in one call: the same arithmetic as
// torch.nn.utils.clip_grad_norm_ (coef = max_norm / (norm + 1e-6), at most 1) followed by PyTorch's fused CPU
// Adam (amsgrad, weight decay and maximize off), whose state (exp_avg, exp_avg_sq, step) it reads and advances
// in place: for NerveNet's ~50 small parameter tensors the two PyTorch calls are mostly per-tensor overhead.
// Returns the norm before clipping; a non-finite norm changes nothing.
double clip_adam_step(const std::vector<torch::Tensor>& params, const std::vector<torch::Tensor>& grads,
                      const std::vector<torch::Tensor>& exp_avgs, const std::vector<torch::Tensor>& exp_avg_sqs,
                      const std::vector<torch::Tensor>& steps, double max_norm, double lr, double beta1, double beta2,
                      double eps) {
  const size_t n = params.size();
  TORCH_CHECK(grads.size() == n && exp_avgs.size() == n && exp_avg_sqs.size() == n && steps.size() == n,
              "clip_adam_step: one gradient, exp_avg, exp_avg_sq and step per parameter");
  for (size_t i = 0; i < n; ++i) {
    check(params[i], "parameter"), check(grads[i], "gradient"), check(exp_avgs[i], "exp_avg");
    check(exp_avg_sqs[i], "exp_avg_sq"), check(steps[i], "step");
    TORCH_CHECK(grads[i].numel() == params[i].numel() && exp_avgs[i].numel() == params[i].numel() &&
                    exp_avg_sqs[i].numel() == params[i].numel() && steps[i].numel() == 1,
                "clip_adam_step: state sizes do not match the parameter");
  }
  double sq = 0;
  for (size_t i = 0; i < n; ++i) {
    const float* g = grads[i].data_ptr<float>();
    double part = 0;
    const int64_t m = grads[i].numel();
#pragma omp simd reduction(+ : part)
    for (int64_t j = 0; j < m; ++j) part += static_cast<double>(g[j]) * g[j];
    sq += part;
  }
  const double norm = std::sqrt(sq);
  if (!std::isfinite(norm)) return norm;
  const float coef = static_cast<float>(std::min(1.0, max_norm / (norm + 1e-6)));
  for (size_t i = 0; i < n; ++i) {
    float* step = steps[i].data_ptr<float>();
    *step += 1.f;
    const double t = *step;
    const double bc1 = 1 - std::pow(beta1, t), bc2_sqrt = std::sqrt(1 - std::pow(beta2, t));
    const float step_size = static_cast<float>(lr / bc1), b2 = static_cast<float>(beta2);
    const float w1 = static_cast<float>(1 - beta1), w2 = static_cast<float>(1 - beta2);
    const float inv_bc2 = static_cast<float>(1 / bc2_sqrt), e = static_cast<float>(eps);
    float *p = params[i].data_ptr<float>(), *m1 = exp_avgs[i].data_ptr<float>(), *m2 = exp_avg_sqs[i].data_ptr<float>();
    const float* g = grads[i].data_ptr<float>();
    const int64_t m = params[i].numel();
#pragma omp simd
    for (int64_t j = 0; j < m; ++j) {
      const float gj = g[j] * coef;
      m1[j] += w1 * (gj - m1[j]);
      m2[j] = m2[j] * b2 + w2 * gj * gj;
      p[j] -= step_size * m1[j] / (std::sqrt(m2[j]) * inv_bc2 + e);
    }
  }
  return norm;
}

void register_ppo(pybind11::module_& m) {
  m.def("ppo_loss_forward", &ppo_loss_forward, "the PPO loss of one minibatch and its parts (see mtnerve/fast/ppo.py)");
  m.def("ppo_loss_backward", &ppo_loss_backward, "gradients of ppo_loss_forward w.r.t. means, log stds and values");
  m.def("clip_adam_step", &clip_adam_step, "global-norm gradient clipping and one Adam step in place; returns the norm");
}
