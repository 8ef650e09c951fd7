// Fused CPU kernels for NerveNet's propagation step (built on first use by mtnerve/models/kernels.py).
//
// Two pieces of one propagation step that PyTorch runs as chains of small, memory-bound ops:
//
//  1. GRU gates. Given the two projections without bias, gi = m W_ih^T and gh = h W_hh^T, both (N, 3d) in
//     nn.GRUCell's [r | z | n] order, and the biases b_ih, b_hh (3d):  r, z = sigmoid(gi_rz + b_ih_rz +
//     gh_rz + b_hh_rz);  n = tanh(gi_n + b_in + r * (gh_n + b_hn));  h' = (1 - z) n + z h. The biases are
//     added here rather than by addmm, which first copies the broadcast bias into its (N, 3d) output.  Forward and backward are each one pass over the rows (eager PyTorch: about
//     ten ops forward, twenty backward, each a full pass, plus the concatenations of the slices' grads).
//
//  2. Message aggregation with the message bias and nonlinearity folded in: out[v] = sum_e w_e tanh(P[src_e] + b)
//     over the incoming edges e of v (CSR by destination), where P holds the message Linear's product without
//     bias, one row of width d per (source node, outgoing edge type), and b that edge type's slice of the bias. The backward walks the edges by source
//     row (the transposed CSR), so every gradient row is written by one thread, with no atomics and no
//     zero-filled scatter target: dP[u] = (1 - tanh(P[u] + b)^2) * sum_e w_e g[dst_e]. Rows no edge reads get 0.
//     (Bias gradients are column sums of the returned gradients, taken by the caller.)
//
// float32, contiguous, CPU only (kernels.py checks and falls back to PyTorch otherwise).

#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <cmath>
#include <vector>

namespace {

inline float sigmoid(float x) { return 1.f / (1.f + std::exp(-x)); }

void check(const torch::Tensor& t, const char* name) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be a CPU tensor");
  TORCH_CHECK(t.scalar_type() == torch::kFloat32, name, " must be float32");
  TORCH_CHECK(t.is_contiguous(), name, " must be contiguous");
}

// ------------------------------------------------------------------------------------------ GRU gates
std::vector<torch::Tensor> gru_gates_forward(const torch::Tensor& gi, const torch::Tensor& gh, const torch::Tensor& h,
                                             const torch::Tensor& b_ih, const torch::Tensor& b_hh) {
  check(gi, "gi"), check(gh, "gh"), check(h, "h"), check(b_ih, "b_ih"), check(b_hh, "b_hh");
  const int64_t N = h.size(0), d = h.size(1);
  TORCH_CHECK(gi.dim() == 2 && gi.size(0) == N && gi.size(1) == 3 * d, "gi must be (N, 3d)");
  TORCH_CHECK(gh.sizes() == gi.sizes(), "gh must be (N, 3d)");
  TORCH_CHECK(b_ih.numel() == 3 * d && b_hh.numel() == 3 * d, "biases must have 3d entries");
  const float* BI = b_ih.data_ptr<float>();
  const float* BH = b_hh.data_ptr<float>();
  auto out = torch::empty_like(h);
  auto rz = torch::empty({N, 2 * d}, h.options());
  auto nn = torch::empty_like(h);
  const float* GI = gi.data_ptr<float>();
  const float* GH = gh.data_ptr<float>();
  const float* H = h.data_ptr<float>();
  float* O = out.data_ptr<float>();
  float* RZ = rz.data_ptr<float>();
  float* NN = nn.data_ptr<float>();
  at::parallel_for(0, N, 128, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      const float* gi_ = GI + i * 3 * d;
      const float* gh_ = GH + i * 3 * d;
      const float* h_ = H + i * d;
      float* rz_ = RZ + i * 2 * d;
      float* n_ = NN + i * d;
      float* o_ = O + i * d;
#pragma omp simd
      for (int64_t j = 0; j < 2 * d; ++j) rz_[j] = sigmoid(gi_[j] + BI[j] + gh_[j] + BH[j]);
#pragma omp simd
      for (int64_t j = 0; j < d; ++j) {
        const float n = std::tanh(gi_[2 * d + j] + BI[2 * d + j] + rz_[j] * (gh_[2 * d + j] + BH[2 * d + j]));
        n_[j] = n;
        o_[j] = n + rz_[d + j] * (h_[j] - n);
      }
    }
  });
  return {out, rz, nn};
}

// grad (N, d) of h' → {dgi (N, 3d), dgh (N, 3d), dh (N, d)}; dh is only the direct path z * grad. The
// biases' gradients are the column sums of dgi and dgh.
std::vector<torch::Tensor> gru_gates_backward(const torch::Tensor& grad, const torch::Tensor& gh, const torch::Tensor& h,
                                              const torch::Tensor& rz, const torch::Tensor& nn, const torch::Tensor& b_hh) {
  check(grad, "grad"), check(gh, "gh"), check(h, "h"), check(rz, "rz"), check(nn, "n"), check(b_hh, "b_hh");
  const int64_t N = h.size(0), d = h.size(1);
  TORCH_CHECK(grad.sizes() == h.sizes() && nn.sizes() == h.sizes(), "grad and n must be shaped like h");
  TORCH_CHECK(gh.dim() == 2 && gh.size(0) == N && gh.size(1) == 3 * d && rz.size(1) == 2 * d, "gh (N, 3d), rz (N, 2d)");
  auto dgi = torch::empty({N, 3 * d}, h.options());
  auto dgh = torch::empty({N, 3 * d}, h.options());
  auto dh = torch::empty_like(h);
  const float* G = grad.data_ptr<float>();
  const float* GH = gh.data_ptr<float>();
  const float* H = h.data_ptr<float>();
  const float* RZ = rz.data_ptr<float>();
  const float* NN = nn.data_ptr<float>();
  const float* BHN = b_hh.data_ptr<float>() + 2 * d;
  float* DGI = dgi.data_ptr<float>();
  float* DGH = dgh.data_ptr<float>();
  float* DH = dh.data_ptr<float>();
  at::parallel_for(0, N, 128, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      const float* g_ = G + i * d;
      const float* ghn = GH + i * 3 * d + 2 * d;
      const float* h_ = H + i * d;
      const float* r_ = RZ + i * 2 * d;
      const float* z_ = r_ + d;
      const float* n_ = NN + i * d;
      float* dgi_ = DGI + i * 3 * d;
      float* dgh_ = DGH + i * 3 * d;
      float* dh_ = DH + i * d;
#pragma omp simd
      for (int64_t j = 0; j < d; ++j) {
        const float g = g_[j], r = r_[j], z = z_[j], n = n_[j];
        const float dn = g * (1.f - z) * (1.f - n * n);  // d/d(gi_n), the tanh's pre-activation
        const float dz = g * (h_[j] - n) * z * (1.f - z);
        const float dr = dn * (ghn[j] + BHN[j]) * r * (1.f - r);
        dgi_[j] = dr;
        dgh_[j] = dr;
        dgi_[d + j] = dz;
        dgh_[d + j] = dz;
        dgi_[2 * d + j] = dn;
        dgh_[2 * d + j] = dn * r;
        dh_[j] = g * z;
      }
    }
  });
  return {dgi, dgh, dh};
}

// ------------------------------------------------------------------------------------------ aggregation
// Row u of the concatenation of `sources` (each viewed as rows of width d): the source whose row range holds u.
// Source s is (N_s, K_s) with K_s = k_s * d (k_s edge types); its bias has K_s entries, and row r of width d
// uses the bias slice (r % k_s) * d.
struct Rows {
  std::vector<const float*> base, bias;
  std::vector<int64_t> start;  // first global row of each source, plus the total at the end
  std::vector<int64_t> slots;  // k_s

  Rows(const std::vector<torch::Tensor>& sources, const std::vector<torch::Tensor>& biases, int64_t d) {
    TORCH_CHECK(sources.size() == biases.size(), "one bias per message table");
    int64_t acc = 0;
    for (size_t s = 0; s < sources.size(); ++s) {
      check(sources[s], "message products"), check(biases[s], "message bias");
      TORCH_CHECK(sources[s].dim() == 2 && sources[s].size(1) % d == 0, "message tables must be (N, k*d)");
      TORCH_CHECK(biases[s].numel() == sources[s].size(1), "a message bias must match its table's width");
      base.push_back(sources[s].data_ptr<float>());
      bias.push_back(biases[s].data_ptr<float>());
      slots.push_back(sources[s].size(1) / d);
      start.push_back(acc);
      acc += sources[s].numel() / d;
    }
    start.push_back(acc);
  }
  const float* bias_of(int s, int64_t local, int64_t d) const { return bias[s] + (local % slots[s]) * d; }
  int64_t total() const { return start.back(); }
  int source_of(int64_t u) const {
    int s = 0;
    while (u >= start[s + 1]) ++s;
    return s;
  }
};

torch::Tensor tanh_aggregate_forward(const std::vector<torch::Tensor>& sources, const std::vector<torch::Tensor>& biases,
                                     const torch::Tensor& indptr, const torch::Tensor& src, const torch::Tensor& weight,
                                     int64_t d) {
  TORCH_CHECK(indptr.scalar_type() == torch::kInt64 && src.scalar_type() == torch::kInt64, "indices must be int64");
  check(weight, "weight");
  const Rows rows(sources, biases, d);
  const int64_t n_dst = indptr.numel() - 1;
  auto out = torch::empty({n_dst, d}, weight.options());
  const int64_t* IP = indptr.data_ptr<int64_t>();
  const int64_t* S = src.data_ptr<int64_t>();
  const float* W = weight.data_ptr<float>();
  float* O = out.data_ptr<float>();
  TORCH_CHECK(IP[0] == 0 && IP[n_dst] == src.numel() && weight.numel() == src.numel(), "malformed CSR");
  for (int64_t e = 0; e < src.numel(); ++e)
    TORCH_CHECK(S[e] >= 0 && S[e] < rows.total(), "message row index ", S[e], " out of range");
  at::parallel_for(0, n_dst, 256, [&](int64_t begin, int64_t end) {
    for (int64_t v = begin; v < end; ++v) {
      float* o = O + v * d;
#pragma omp simd
      for (int64_t j = 0; j < d; ++j) o[j] = 0.f;
      for (int64_t e = IP[v]; e < IP[v + 1]; ++e) {
        const int64_t u = S[e];
        const int s = rows.source_of(u);
        const int64_t local = u - rows.start[s];
        const float* p = rows.base[s] + local * d;
        const float* b = rows.bias_of(s, local, d);
        const float w = W[e];
#pragma omp simd
        for (int64_t j = 0; j < d; ++j) o[j] += w * std::tanh(p[j] + b[j]);
      }
    }
  });
  return out;
}

// grad (n_dst, d) → the gradient of every source, shaped like it.
std::vector<torch::Tensor> tanh_aggregate_backward(const std::vector<torch::Tensor>& sources,
                                                   const std::vector<torch::Tensor>& biases, const torch::Tensor& grad,
                                                   const torch::Tensor& indptr_t, const torch::Tensor& dst,
                                                   const torch::Tensor& weight_t, int64_t d) {
  check(grad, "grad"), check(weight_t, "weight");
  TORCH_CHECK(indptr_t.scalar_type() == torch::kInt64 && dst.scalar_type() == torch::kInt64, "indices must be int64");
  const Rows rows(sources, biases, d);
  TORCH_CHECK(indptr_t.numel() == rows.total() + 1, "transposed CSR must have one row per message row");
  std::vector<torch::Tensor> grads;
  std::vector<float*> gbase;
  for (const auto& s : sources) {
    grads.push_back(torch::empty_like(s));
    gbase.push_back(grads.back().data_ptr<float>());
  }
  const int64_t* IP = indptr_t.data_ptr<int64_t>();
  const int64_t* D = dst.data_ptr<int64_t>();
  const float* W = weight_t.data_ptr<float>();
  const float* G = grad.data_ptr<float>();
  const int64_t n_dst = grad.size(0);
  TORCH_CHECK(grad.dim() == 2 && grad.size(1) == d, "grad must be (n_dst, d)");
  TORCH_CHECK(IP[0] == 0 && IP[rows.total()] == dst.numel() && weight_t.numel() == dst.numel(), "malformed CSR");
  for (int64_t e = 0; e < dst.numel(); ++e)
    TORCH_CHECK(D[e] >= 0 && D[e] < n_dst, "destination index ", D[e], " out of range");
  at::parallel_for(0, rows.total(), 256, [&](int64_t begin, int64_t end) {
    std::vector<float> acc(d);
    for (int64_t u = begin; u < end; ++u) {
      const int s = rows.source_of(u);
      const int64_t local = u - rows.start[s];
      float* out = gbase[s] + local * d;
      if (IP[u] == IP[u + 1]) {
#pragma omp simd
        for (int64_t j = 0; j < d; ++j) out[j] = 0.f;
        continue;
      }
      float* a = acc.data();
#pragma omp simd
      for (int64_t j = 0; j < d; ++j) a[j] = 0.f;
      for (int64_t e = IP[u]; e < IP[u + 1]; ++e) {
        const float* g = G + D[e] * d;
        const float w = W[e];
#pragma omp simd
        for (int64_t j = 0; j < d; ++j) a[j] += w * g[j];
      }
      const float* p = rows.base[s] + local * d;
      const float* b = rows.bias_of(s, local, d);
#pragma omp simd
      for (int64_t j = 0; j < d; ++j) {
        const float t = std::tanh(p[j] + b[j]);
        out[j] = a[j] * (1.f - t * t);
      }
    }
  });
  return grads;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("gru_gates_forward", &gru_gates_forward, "GRU gates: (gi, gh, h, b_ih, b_hh) -> (h_new, rz, n)");
  m.def("gru_gates_backward", &gru_gates_backward, "GRU gates backward: (grad, gh, h, rz, n, b_hh) -> (dgi, dgh, dh)");
  m.def("tanh_aggregate_forward", &tanh_aggregate_forward, "sum_e w_e tanh(P[src_e] + b) per destination (CSR)");
  m.def("tanh_aggregate_backward", &tanh_aggregate_backward, "gradient of tanh_aggregate_forward per source");
}
