// Fused CPU kernels for NerveNet's default propagation step (mtnerve/fast/propagation.py; compiled as part of extension.cpp).
//
// One step reads, per node type t, one projection table G_t = h_t W_t^T of shape (N_t, K_t), where W_t stacks
// the message Linear of t's outgoing edge types (k_t slots of width d, first) and the GRU's W_hh (3d, after);
// no bias is added by the matmul (the kernels add it, so the (N, K) output is never pre-filled with it).
//
//  1. Message aggregation with the message bias and nonlinearity folded in:
//       out[v] = sum_e w_e tanh(P[src_e] + b_slot)
//     over the incoming edges e of v (CSR by destination), where P's rows are the d-wide slots of the message
//     columns of the tables (row r of table s: node r / k_s, slot r % k_s). The forward first replaces every
//     row that some edge reads by T = tanh(P + b), in place, so tanh runs once per message row (not once per
//     edge, and not again in the backward), then sums the T rows. The backward walks the edges by source row
//     (the transposed CSR), so every gradient row is written by one thread, with no atomics and no zero-filled
//     scatter target: dP[u] = (1 - T[u]^2) * sum_e w_e g[dst_e]; rows no edge reads get 0.
//
//  2. GRU gates, nn.GRUCell's [r | z | n] order, from gi = m W_ih^T (N, 3d) and gh = the W_hh columns of G:
//       r, z = sigmoid(gi_rz + b_ih_rz + gh_rz + b_hh_rz);  n = tanh(gi_n + b_in + r * (gh_n + b_hn));
//       h' = (1 - z) n + z h.
//     The backward writes d(gh) straight into the W_hh columns of dG.
//
// Each is one pass over its rows forward and one backward (eager PyTorch: about ten ops forward and twenty
// backward, each a full pass, plus the slices' concatenations). Bias gradients are summed in fixed row blocks
// and then in block order, so results do not depend on the thread count. CPU only, contiguous (mtnerve/fast/propagation.py's
// supports() checks, and the caller runs its PyTorch reference otherwise).
//
// Tables (G, gi, the saved gates rz and n, the aggregated messages m, and their gradients dG, dgi, dm) are
// float32, or all bfloat16 (the update under train.precision=bfloat16: half the bytes through memory, and the
// matmuls that make and read them run on bf16 units). Arithmetic is float32 either way; states h, h' and
// their gradients, biases and bias gradients stay float32. A bf16 store rounds to nearest even.

#include <torch/extension.h>

#include "check.h"

#include <ATen/Parallel.h>

#include <dlfcn.h>

#include <cmath>
#include <cstdint>
#include <cstring>
#include <type_traits>
#include <vector>

namespace {

constexpr int64_t kBlock = 256;  // rows per block of the bias-gradient sums

inline float sigmoid(float x) { return 1.f / (1.f + std::exp(-x)); }

// Table element access: float32 as is, bfloat16 (stored as its 16 bits) widened / rounded to nearest even.
// Written as bit operations so that GCC vectorizes the loops that use them.
using bf16 = uint16_t;
inline float ld(const float* p) { return *p; }
inline float ld(const bf16* p) {
  const uint32_t u = static_cast<uint32_t>(*p) << 16;
  float f;
  std::memcpy(&f, &u, sizeof f);
  return f;
}
inline void st(float* p, float v) { *p = v; }
inline void st(bf16* p, float v) {
  uint32_t u;
  std::memcpy(&u, &v, sizeof u);
  *p = static_cast<bf16>((u + 0x7FFFu + ((u >> 16) & 1u)) >> 16);  // quiet NaNs stay NaN
}

template <typename T>
T* ptr(const torch::Tensor& t) {
  if constexpr (std::is_same_v<T, float>) return t.data_ptr<float>();
  else return reinterpret_cast<bf16*>(t.data_ptr<at::BFloat16>());
}

bool is_bf16(const torch::Tensor& t) { return t.scalar_type() == torch::kBFloat16; }

// A table: float32 or bfloat16, as the step's first table (`like`) is.
void check_table(const torch::Tensor& t, const torch::Tensor& like, const char* name) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be a CPU tensor");
  TORCH_CHECK(t.scalar_type() == torch::kFloat32 || t.scalar_type() == torch::kBFloat16, name,
              " must be float32 or bfloat16");
  TORCH_CHECK(t.scalar_type() == like.scalar_type(), name, " must have the dtype of the projection tables");
  TORCH_CHECK(t.is_contiguous(), name, " must be contiguous");
}

void check_index(const torch::Tensor& t, const char* name) {
  TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == torch::kInt64 && t.is_contiguous(), name,
              " must be a contiguous int64 CPU tensor");
}

// Sum the per-block partial sums (n_blocks, width) in block order into (width,).
torch::Tensor reduce_blocks(const std::vector<float>& partial, int64_t n_blocks, int64_t width,
                            const torch::TensorOptions& options) {
  auto out = torch::zeros({width}, options);
  float* o = out.data_ptr<float>();
  for (int64_t b = 0; b < n_blocks; ++b)
    for (int64_t j = 0; j < width; ++j) o[j] += partial[b * width + j];
  return out;
}

// ------------------------------------------------------------------------------------------ GRU gates
// gi (N, 3d); G (N, K) holds gh in columns [col, col + 3d); h (N, d); b_ih, b_hh (3d) → {h', rz (N, 2d), n (N, d)}.
// gi, G, rz and n are tables (T); h, h' and the biases float32.
template <typename T>
void gru_forward_impl(const T* GI, const T* GH, int64_t K, const float* H, const float* BI, const float* BH, float* O,
                      T* RZ, T* NN, int64_t N, int64_t d) {
  at::parallel_for(0, N, 128, [&](int64_t begin, int64_t end) {
    std::vector<float> rz(2 * d);
    for (int64_t i = begin; i < end; ++i) {
      const T* gi_ = GI + i * 3 * d;
      const T* gh_ = GH + i * K;
      const float* h_ = H + i * d;
      T* rz_ = RZ + i * 2 * d;
      T* n_ = NN + i * d;
      float* o_ = O + i * d;
#pragma omp simd
      for (int64_t j = 0; j < 2 * d; ++j) {
        rz[j] = sigmoid(ld(gi_ + j) + BI[j] + ld(gh_ + j) + BH[j]);
        st(rz_ + j, rz[j]);
      }
#pragma omp simd
      for (int64_t j = 0; j < d; ++j) {
        const float n = std::tanh(ld(gi_ + 2 * d + j) + BI[2 * d + j] + rz[j] * (ld(gh_ + 2 * d + j) + BH[2 * d + j]));
        st(n_ + j, n);
        o_[j] = n + rz[d + j] * (h_[j] - n);
      }
    }
  });
}

std::vector<torch::Tensor> gru_gates_forward(const torch::Tensor& gi, const torch::Tensor& G, int64_t col,
                                             const torch::Tensor& h, const torch::Tensor& b_ih,
                                             const torch::Tensor& b_hh) {
  check_table(G, G, "G"), check_table(gi, G, "gi"), check(h, "h"), check(b_ih, "b_ih"), check(b_hh, "b_hh");
  const int64_t N = h.size(0), d = h.size(1), K = G.size(1);
  TORCH_CHECK(gi.dim() == 2 && gi.size(0) == N && gi.size(1) == 3 * d, "gi must be (N, 3d)");
  TORCH_CHECK(G.dim() == 2 && G.size(0) == N && col >= 0 && col + 3 * d <= K, "G must hold gh in [col, col + 3d)");
  TORCH_CHECK(b_ih.numel() == 3 * d && b_hh.numel() == 3 * d, "biases must have 3d entries");
  auto out = torch::empty_like(h);
  auto rz = torch::empty({N, 2 * d}, G.options());
  auto nn = torch::empty({N, d}, G.options());
  const float *H = h.data_ptr<float>(), *BI = b_ih.data_ptr<float>(), *BH = b_hh.data_ptr<float>();
  if (is_bf16(G))
    gru_forward_impl(ptr<bf16>(gi), ptr<bf16>(G) + col, K, H, BI, BH, out.data_ptr<float>(), ptr<bf16>(rz),
                     ptr<bf16>(nn), N, d);
  else
    gru_forward_impl(ptr<float>(gi), ptr<float>(G) + col, K, H, BI, BH, out.data_ptr<float>(), ptr<float>(rz),
                     ptr<float>(nn), N, d);
  return {out, rz, nn};
}

template <typename T>
void gru_backward_impl(const float* G_, const T* GHN, int64_t K, const float* H, const T* RZ, const T* NN,
                       const float* BHN, T* DGI, T* DGH, float* DH, float* partial, int64_t N, int64_t d) {
  const int64_t n_blocks = (N + kBlock - 1) / kBlock;
  at::parallel_for(0, n_blocks, 1, [&](int64_t b0, int64_t b1) {
    for (int64_t blk = b0; blk < b1; ++blk) {
      float* acc = partial + blk * 4 * d;
      for (int64_t i = blk * kBlock; i < std::min(N, (blk + 1) * kBlock); ++i) {
        const float* g_ = G_ + i * d;
        const T* ghn = GHN + i * K;
        const float* h_ = H + i * d;
        const T* r_ = RZ + i * 2 * d;
        const T* z_ = r_ + d;
        const T* n_ = NN + i * d;
        T* dgi_ = DGI + i * 3 * d;
        T* dgh_ = DGH + i * K;
        float* dh_ = DH + i * d;
#pragma omp simd
        for (int64_t j = 0; j < d; ++j) {
          const float g = g_[j], r = ld(r_ + j), z = ld(z_ + j), n = ld(n_ + j);
          const float dn = g * (1.f - z) * (1.f - n * n);  // d/d(gi_n + b_in), the tanh's pre-activation
          const float dz = g * (h_[j] - n) * z * (1.f - z);
          const float dr = dn * (ld(ghn + j) + BHN[j]) * r * (1.f - r);
          st(dgi_ + j, dr);
          st(dgh_ + j, dr);
          st(dgi_ + d + j, dz);
          st(dgh_ + d + j, dz);
          st(dgi_ + 2 * d + j, dn);
          st(dgh_ + 2 * d + j, dn * r);
          dh_[j] = g * z;
          acc[j] += dr;
          acc[d + j] += dz;
          acc[2 * d + j] += dn;
          acc[3 * d + j] += dn * r;
        }
      }
    }
  });
}

// grad (N, d) of h' → writes d(gh) into dG[:, col:col + 3d]; returns {dgi (N, 3d), dh (N, d), db_ih, db_hh},
// where dh is only the direct path z * grad. G, rz, n, dG and dgi are tables (T); the rest float32.
std::vector<torch::Tensor> gru_gates_backward(const torch::Tensor& grad, const torch::Tensor& G, int64_t col,
                                              const torch::Tensor& h, const torch::Tensor& rz, const torch::Tensor& nn,
                                              const torch::Tensor& b_hh, torch::Tensor dG) {
  check(grad, "grad"), check_table(G, G, "G"), check(h, "h"), check_table(rz, G, "rz"), check_table(nn, G, "n");
  check(b_hh, "b_hh"), check_table(dG, G, "dG");
  const int64_t N = h.size(0), d = h.size(1), K = G.size(1);
  TORCH_CHECK(grad.sizes() == h.sizes() && nn.sizes() == h.sizes(), "grad and n must be shaped like h");
  TORCH_CHECK(rz.size(0) == N && rz.size(1) == 2 * d, "rz must be (N, 2d)");
  TORCH_CHECK(dG.sizes() == G.sizes() && col >= 0 && col + 3 * d <= K, "dG must be shaped like G");
  auto dgi = torch::empty({N, 3 * d}, G.options());
  auto dh = torch::empty_like(h);
  const int64_t n_blocks = (N + kBlock - 1) / kBlock;
  std::vector<float> partial(n_blocks * 4 * d, 0.f);  // per block: db_ih (3d) then db_hn (d)
  const float *G_ = grad.data_ptr<float>(), *H = h.data_ptr<float>(), *BHN = b_hh.data_ptr<float>() + 2 * d;
  if (is_bf16(G))
    gru_backward_impl(G_, ptr<bf16>(G) + col + 2 * d, K, H, ptr<bf16>(rz), ptr<bf16>(nn), BHN, ptr<bf16>(dgi),
                      ptr<bf16>(dG) + col, dh.data_ptr<float>(), partial.data(), N, d);
  else
    gru_backward_impl(G_, ptr<float>(G) + col + 2 * d, K, H, ptr<float>(rz), ptr<float>(nn), BHN, ptr<float>(dgi),
                      ptr<float>(dG) + col, dh.data_ptr<float>(), partial.data(), N, d);
  auto sums = reduce_blocks(partial, n_blocks, 4 * d, h.options());
  auto db_ih = sums.slice(0, 0, 3 * d).clone();
  auto db_hh = torch::cat({sums.slice(0, 0, 2 * d), sums.slice(0, 3 * d, 4 * d)});  // r, z as db_ih; n its own
  return {dgi, dh, db_ih, db_hh};
}

// ------------------------------------------------------------------------------------------ aggregation
// The message rows of the tables: table s is (N_s, K_s); its first k_s * d columns are k_s slots of width d.
// Flat row u (over all tables in order) → table s, local row r = node * k_s + slot.
struct Rows {
  std::vector<void*> base;
  std::vector<const float*> bias;
  std::vector<int64_t> start, slots, ld, bias_start;  // start and bias_start end with the totals
  bool bf16 = false;

  Rows(const std::vector<torch::Tensor>& tables, const std::vector<int64_t>& k, const std::vector<torch::Tensor>& biases,
       int64_t d) {
    TORCH_CHECK(!tables.empty(), "no projection tables");
    TORCH_CHECK(tables.size() == k.size() && tables.size() == biases.size(), "one slot count and bias per table");
    bf16 = is_bf16(tables[0]);
    int64_t acc = 0, bacc = 0;
    for (size_t s = 0; s < tables.size(); ++s) {
      check_table(tables[s], tables[0], "projection table"), check(biases[s], "message bias");
      TORCH_CHECK(tables[s].dim() == 2 && k[s] >= 0 && k[s] * d <= tables[s].size(1),
                  "a projection table must hold k * d message columns first");
      TORCH_CHECK(biases[s].numel() == k[s] * d, "a message bias must have k * d entries");
      base.push_back(tables[s].data_ptr());
      bias.push_back(biases[s].data_ptr<float>());
      slots.push_back(k[s]);
      ld.push_back(tables[s].size(1));
      start.push_back(acc);
      bias_start.push_back(bacc);
      acc += tables[s].size(0) * k[s];
      bacc += k[s] * d;
    }
    start.push_back(acc);
    bias_start.push_back(bacc);
  }
  int64_t total() const { return start.back(); }
  int source_of(int64_t u) const {
    int s = 0;
    while (u >= start[s + 1]) ++s;
    return s;
  }
  // Offset of row r of table s inside the table, and of its bias slot.
  int64_t offset(int s, int64_t r, int64_t d) const { return (r / slots[s]) * ld[s] + (r % slots[s]) * d; }
  int64_t bias_offset(int s, int64_t r, int64_t d) const { return (r % slots[s]) * d; }
  template <typename T>
  T* table(int s) const { return static_cast<T*>(base[s]); }
};

// Every message row that an edge reads (indptr_src[u] < indptr_src[u + 1]) → tanh(row + bias), in place.
template <typename T>
void tanh_rows_impl(const Rows& rows, const int64_t* IPS, int64_t d) {
  at::parallel_for(0, rows.total(), 256, [&](int64_t begin, int64_t end) {
    for (int64_t u = begin; u < end; ++u) {
      if (IPS[u] == IPS[u + 1]) continue;
      const int s = rows.source_of(u);
      const int64_t r = u - rows.start[s];
      T* p = rows.table<T>(s) + rows.offset(s, r, d);
      const float* b = rows.bias[s] + rows.bias_offset(s, r, d);
#pragma omp simd
      for (int64_t j = 0; j < d; ++j) st(p + j, std::tanh(ld(p + j) + b[j]));
    }
  });
}

template <typename T>
void aggregate_forward_impl(const Rows& rows, const int64_t* IP, const int64_t* S, const float* W, T* O, int64_t n_dst,
                            int64_t d) {
  at::parallel_for(0, n_dst, 256, [&](int64_t begin, int64_t end) {
    std::vector<float> o(d);
    for (int64_t v = begin; v < end; ++v) {
#pragma omp simd
      for (int64_t j = 0; j < d; ++j) o[j] = 0.f;
      for (int64_t e = IP[v]; e < IP[v + 1]; ++e) {
        const int s = rows.source_of(S[e]);
        const int64_t r = S[e] - rows.start[s];
        const T* p = rows.table<T>(s) + rows.offset(s, r, d);  // already tanh(P + b)
        const float w = W[e];
#pragma omp simd
        for (int64_t j = 0; j < d; ++j) o[j] += w * ld(p + j);
      }
      T* out = O + v * d;
#pragma omp simd
      for (int64_t j = 0; j < d; ++j) st(out + j, o[j]);
    }
  });
}

// → (n_dst, d) in the tables' dtype. Overwrites the message rows that edges read with tanh(P + b) (the
// backward reads them so); indptr_src is the transposed CSR's row pointer (one entry per message row + 1).
torch::Tensor tanh_aggregate_forward(const std::vector<torch::Tensor>& tables, const std::vector<int64_t>& k,
                                     const std::vector<torch::Tensor>& biases, const torch::Tensor& indptr,
                                     const torch::Tensor& src, const torch::Tensor& weight,
                                     const torch::Tensor& indptr_src, int64_t d) {
  check_index(indptr, "indptr"), check_index(src, "src"), check(weight, "weight"), check_index(indptr_src, "indptr_src");
  const Rows rows(tables, k, biases, d);
  const int64_t n_dst = indptr.numel() - 1;
  auto out = torch::empty({n_dst, d}, tables[0].options());
  const int64_t* IP = indptr.data_ptr<int64_t>();
  const int64_t* S = src.data_ptr<int64_t>();
  const float* W = weight.data_ptr<float>();
  const int64_t* IPS = indptr_src.data_ptr<int64_t>();
  TORCH_CHECK(IP[0] == 0 && IP[n_dst] == src.numel() && weight.numel() == src.numel(), "malformed CSR");
  TORCH_CHECK(indptr_src.numel() == rows.total() + 1 && IPS[0] == 0 && IPS[rows.total()] == src.numel(),
              "transposed CSR must have one row per message row and the same edges");
  std::vector<uint8_t> read(rows.total(), 0);
  for (int64_t e = 0; e < src.numel(); ++e) {
    TORCH_CHECK(S[e] >= 0 && S[e] < rows.total(), "message row index ", S[e], " out of range");
    read[S[e]] = 1;
  }
  for (int64_t u = 0; u < rows.total(); ++u)
    TORCH_CHECK((IPS[u] < IPS[u + 1]) == (read[u] != 0), "the two CSR layouts disagree on message row ", u);
  if (rows.bf16) {
    tanh_rows_impl<bf16>(rows, IPS, d);
    aggregate_forward_impl(rows, IP, S, W, ptr<bf16>(out), n_dst, d);
  } else {
    tanh_rows_impl<float>(rows, IPS, d);
    aggregate_forward_impl(rows, IP, S, W, ptr<float>(out), n_dst, d);
  }
  return out;
}

template <typename T>
void aggregate_backward_impl(const Rows& rows, const std::vector<T*>& gbase, const int64_t* IP, const int64_t* D,
                             const float* W, const T* G, float* partial, int64_t width, int64_t d) {
  const int64_t n_blocks = (rows.total() + kBlock - 1) / kBlock;
  at::parallel_for(0, n_blocks, 1, [&](int64_t b0, int64_t b1) {
    std::vector<float> a(d);
    for (int64_t blk = b0; blk < b1; ++blk) {
      float* acc = partial + blk * width;
      for (int64_t u = blk * kBlock; u < std::min(rows.total(), (blk + 1) * kBlock); ++u) {
        const int s = rows.source_of(u);
        const int64_t r = u - rows.start[s];
        T* out = gbase[s] + rows.offset(s, r, d);
        if (IP[u] == IP[u + 1]) {
#pragma omp simd
          for (int64_t j = 0; j < d; ++j) st(out + j, 0.f);
          continue;
        }
#pragma omp simd
        for (int64_t j = 0; j < d; ++j) a[j] = 0.f;
        for (int64_t e = IP[u]; e < IP[u + 1]; ++e) {
          const T* g = G + D[e] * d;
          const float w = W[e];
#pragma omp simd
          for (int64_t j = 0; j < d; ++j) a[j] += w * ld(g + j);
        }
        const T* p = rows.table<T>(s) + rows.offset(s, r, d);  // tanh(P + b), written by the forward
        float* bacc = acc + rows.bias_start[s] + rows.bias_offset(s, r, d);
#pragma omp simd
        for (int64_t j = 0; j < d; ++j) {
          const float t = ld(p + j);
          const float dp = a[j] * (1.f - t * t);
          st(out + j, dp);
          bacc[j] += dp;
        }
      }
    }
  });
}

// grad (n_dst, d) → writes each message row's gradient into the message columns of grads[s] (shaped like
// tables[s]); returns the message biases' gradients, one (k_s * d,) per table. grad and grads are tables;
// tables are as tanh_aggregate_forward left them (tanh(P + b) in every row an edge reads).
std::vector<torch::Tensor> tanh_aggregate_backward(const std::vector<torch::Tensor>& tables, const std::vector<int64_t>& k,
                                                   const std::vector<torch::Tensor>& biases, const torch::Tensor& grad,
                                                   const torch::Tensor& indptr_t, const torch::Tensor& dst,
                                                   const torch::Tensor& weight_t, int64_t d,
                                                   const std::vector<torch::Tensor>& grads) {
  check(weight_t, "weight"), check_index(indptr_t, "indptr"), check_index(dst, "dst");
  const Rows rows(tables, k, biases, d);
  check_table(grad, tables[0], "grad");
  TORCH_CHECK(grads.size() == tables.size(), "one gradient table per table");
  for (size_t s = 0; s < tables.size(); ++s) {
    check_table(grads[s], tables[0], "gradient table");
    TORCH_CHECK(grads[s].sizes() == tables[s].sizes(), "a gradient table must be shaped like its table");
  }
  TORCH_CHECK(indptr_t.numel() == rows.total() + 1, "transposed CSR must have one row per message row");
  const int64_t* IP = indptr_t.data_ptr<int64_t>();
  const int64_t* D = dst.data_ptr<int64_t>();
  const float* W = weight_t.data_ptr<float>();
  const int64_t n_dst = grad.size(0);
  TORCH_CHECK(grad.dim() == 2 && grad.size(1) == d, "grad must be (n_dst, d)");
  TORCH_CHECK(IP[0] == 0 && IP[rows.total()] == dst.numel() && weight_t.numel() == dst.numel(), "malformed CSR");
  for (int64_t e = 0; e < dst.numel(); ++e)
    TORCH_CHECK(D[e] >= 0 && D[e] < n_dst, "destination index ", D[e], " out of range");
  const int64_t width = rows.bias_start.back();
  const int64_t n_blocks = (rows.total() + kBlock - 1) / kBlock;
  std::vector<float> partial(n_blocks * width, 0.f);
  if (rows.bf16) {
    std::vector<bf16*> gbase;
    for (const auto& g : grads) gbase.push_back(ptr<bf16>(g));
    aggregate_backward_impl(rows, gbase, IP, D, W, ptr<bf16>(grad), partial.data(), width, d);
  } else {
    std::vector<float*> gbase;
    for (const auto& g : grads) gbase.push_back(ptr<float>(g));
    aggregate_backward_impl(rows, gbase, IP, D, W, ptr<float>(grad), partial.data(), width, d);
  }
  auto sums = reduce_blocks(partial, n_blocks, width, weight_t.options());
  std::vector<torch::Tensor> bias_grads;
  for (size_t s = 0; s < tables.size(); ++s)
    bias_grads.push_back(sums.slice(0, rows.bias_start[s], rows.bias_start[s + 1]).clone());
  return bias_grads;
}

// ------------------------------------------------------------------------------------------ weight gradients
// The weight-gradient products A^T B of the step's backward (A = dG or dgi (N, K), B = h or m (N, n), both tables),
// summed over the N rows. With bf16 tables oneDNN (torch.mm) has to transpose A first, which made these the
// slowest matmuls of the step; MKL's cblas_gemm_bf16bf16f32, which PyTorch's MKL build carries, takes A
// transposed as it is and writes float32, so the product is neither rounded to bf16 nor cast afterwards.
// It is looked up at run time (a PyTorch without MKL has no such symbol) and checked once on a small
// product against float32 before it is trusted; otherwise, and for float32 tables, torch.mm does it.
// The declaration is MKL's LP64 interface (32-bit ints), the one PyTorch's builds link.
using GemmBf16 = void (*)(int layout, int transa, int transb, int m, int n, int k, float alpha, const uint16_t* a,
                          int lda, const uint16_t* b, int ldb, float beta, float* c, int ldc);
constexpr int kRowMajor = 101, kNoTrans = 111, kTrans = 112;

GemmBf16 mkl_gemm_bf16() {
  static const GemmBf16 fn = []() -> GemmBf16 {
    void* sym = dlsym(RTLD_DEFAULT, "cblas_gemm_bf16bf16f32");
    if (sym == nullptr) {  // libtorch_cpu loaded without RTLD_GLOBAL: ask it directly (already loaded, not reopened)
      if (void* lib = dlopen("libtorch_cpu.so", RTLD_LAZY | RTLD_NOLOAD)) sym = dlsym(lib, "cblas_gemm_bf16bf16f32");
    }
    auto f = reinterpret_cast<GemmBf16>(sym);
    if (f == nullptr) return nullptr;
    // A (3, 2), B (3, 2) of small integers (exact in bf16): A^T B against float32.
    auto a = torch::arange(1, 7, torch::kFloat32).reshape({3, 2});
    auto b = torch::arange(-3, 3, torch::kFloat32).reshape({3, 2});
    auto ab = a.to(torch::kBFloat16), bb = b.to(torch::kBFloat16);
    auto c = torch::full({2, 2}, 7.f);
    f(kRowMajor, kTrans, kNoTrans, 2, 2, 3, 1.f, ptr<bf16>(ab), 2, ptr<bf16>(bb), 2, 0.f, c.data_ptr<float>(), 2);
    return torch::equal(c, a.t().mm(b)) ? f : nullptr;
  }();
  return fn;
}

bool use_mkl = true;  // tools/bench_update.py switches it off for its A/B against torch.mm

bool fast_weight_grad() { return use_mkl && mkl_gemm_bf16() != nullptr; }
void set_mkl_weight_grad(bool on) { use_mkl = on; }

// a (N, K), b (N, n): tables of one dtype → a^T b (K, n) float32.
torch::Tensor weight_grad(const torch::Tensor& a, const torch::Tensor& b) {
  check_table(a, a, "a"), check_table(b, a, "b");
  TORCH_CHECK(a.dim() == 2 && b.dim() == 2 && a.size(0) == b.size(0), "weight_grad: a (N, K) and b (N, n)");
  const int64_t N = a.size(0), K = a.size(1), n = b.size(1);
  const GemmBf16 gemm = is_bf16(a) && use_mkl ? mkl_gemm_bf16() : nullptr;
  if (gemm == nullptr || N > INT32_MAX || K > INT32_MAX || n > INT32_MAX) return a.t().mm(b).to(torch::kFloat32);
  auto out = torch::empty({K, n}, a.options().dtype(torch::kFloat32));
  if (N == 0) return out.zero_();
  gemm(kRowMajor, kTrans, kNoTrans, K, n, N, 1.f, ptr<bf16>(a), K, ptr<bf16>(b), n, 0.f, out.data_ptr<float>(), n);
  return out;
}

// ------------------------------------------------------------------------------------------ one whole step
// The step's orchestration (casts, projections, kernels, weight gradients) in C++, so that a step costs one
// call from Python each way instead of about twenty (mtnerve/fast/propagation.py's _Step). The step's layout, per input node
// type i (in mtnerve/fast/propagation.py StepSpec.in_types order): slots[i] message slots, has_update[i]; src_of[s]: the input
// type of source s (the aggregation's table order); dst_of[j]: the input type of destination j, whose sizes[j]
// rows are stacked in the aggregation's output.

// h, stacked (W_t = [W_msg; W_hh], (K_t, d)) per input type; b_msg per source; w_ih, b_ih, b_hh per destination.
// → [h' per destination | h (contiguous), hx, W per input type | W_ih per destination | G per input type |
//    m_all | rz, n per destination]: the outputs, then what step_backward needs. bf16: the tables' dtype.
std::vector<torch::Tensor> step_forward(const std::vector<torch::Tensor>& h_in, const std::vector<torch::Tensor>& stacked,
                                        const std::vector<torch::Tensor>& b_msg, const std::vector<torch::Tensor>& w_ih,
                                        const std::vector<torch::Tensor>& b_ih, const std::vector<torch::Tensor>& b_hh,
                                        const std::vector<int64_t>& src_of, const std::vector<int64_t>& dst_of,
                                        const std::vector<int64_t>& slots, const std::vector<int64_t>& sizes,
                                        const torch::Tensor& indptr, const torch::Tensor& src, const torch::Tensor& weight,
                                        const torch::Tensor& indptr_src, int64_t d, bool bf16) {
  const size_t n_in = h_in.size(), n_src = src_of.size(), n_dst = dst_of.size();
  TORCH_CHECK(stacked.size() == n_in && slots.size() == n_in, "one stacked weight and slot count per input type");
  TORCH_CHECK(b_msg.size() == n_src && w_ih.size() == n_dst && b_ih.size() == n_dst && b_hh.size() == n_dst &&
                  sizes.size() == n_dst, "one message bias per source, GRU weights and a size per destination");
  for (auto i : src_of) TORCH_CHECK(i >= 0 && static_cast<size_t>(i) < n_in, "source type out of range");
  for (auto i : dst_of) TORCH_CHECK(i >= 0 && static_cast<size_t>(i) < n_in, "destination type out of range");
  const auto dtype = bf16 ? torch::kBFloat16 : torch::kFloat32;
  std::vector<torch::Tensor> h(n_in), hx(n_in), W(n_in), G(n_in);
  for (size_t i = 0; i < n_in; ++i) {
    h[i] = h_in[i].contiguous();
    const auto w = stacked[i].contiguous();
    check(h[i], "h"), check(w, "stacked weight");
    hx[i] = bf16 ? h[i].to(dtype) : h[i];
    W[i] = bf16 ? w.to(dtype) : w;
    G[i] = at::mm(hx[i], W[i].t());  // (N_t, K_t): [messages | gh]
  }
  std::vector<torch::Tensor> tables, biases;
  std::vector<int64_t> k;
  for (size_t s = 0; s < n_src; ++s) {
    tables.push_back(G[src_of[s]]);
    k.push_back(slots[src_of[s]]);
    biases.push_back(b_msg[s].contiguous());
  }
  auto m_all = tanh_aggregate_forward(tables, k, biases, indptr, src, weight, indptr_src, d);
  auto m = m_all.split_with_sizes(sizes);
  std::vector<torch::Tensor> outs, wx, gates;
  for (size_t j = 0; j < n_dst; ++j) {
    const int64_t u = dst_of[j];
    const auto w = w_ih[j].contiguous();
    check(w, "w_ih");
    wx.push_back(bf16 ? w.to(dtype) : w);
    auto gi = at::mm(m[j], wx.back().t());
    auto r = gru_gates_forward(gi, G[u], slots[u] * d, h[u], b_ih[j].contiguous(), b_hh[j].contiguous());
    outs.push_back(r[0]);
    gates.push_back(r[1]);
    gates.push_back(r[2]);
  }
  std::vector<torch::Tensor> ret = outs;
  for (auto* part : {&h, &hx, &W, &wx, &G}) ret.insert(ret.end(), part->begin(), part->end());
  ret.push_back(m_all);
  ret.insert(ret.end(), gates.begin(), gates.end());
  return ret;
}

// grads per destination (gradients of h'), then the saved tensors as step_forward returned them (h, hx, W per
// input type, W_ih per destination, G per input type, m_all, rz and n per destination), b_msg per source and
// b_hh per destination. → [dh, dW per input type | db_msg per source | dW_ih, db_ih, db_hh per destination].
std::vector<torch::Tensor> step_backward(const std::vector<torch::Tensor>& grads, const std::vector<torch::Tensor>& h,
                                         const std::vector<torch::Tensor>& hx, const std::vector<torch::Tensor>& W,
                                         const std::vector<torch::Tensor>& wx, std::vector<torch::Tensor> G,
                                         const torch::Tensor& m_all, const std::vector<torch::Tensor>& gates,
                                         const std::vector<torch::Tensor>& b_msg, const std::vector<torch::Tensor>& b_hh,
                                         const std::vector<int64_t>& src_of, const std::vector<int64_t>& dst_of,
                                         const std::vector<int64_t>& slots, const std::vector<int64_t>& has_update,
                                         const std::vector<int64_t>& sizes, const torch::Tensor& indptr_t,
                                         const torch::Tensor& dst, const torch::Tensor& weight_t, int64_t d) {
  const size_t n_in = h.size(), n_src = src_of.size(), n_dst = dst_of.size();
  TORCH_CHECK(hx.size() == n_in && W.size() == n_in && G.size() == n_in && slots.size() == n_in &&
                  has_update.size() == n_in, "one state, weight, table, slot count and update flag per input type");
  TORCH_CHECK(grads.size() == n_dst && wx.size() == n_dst && gates.size() == 2 * n_dst && b_hh.size() == n_dst &&
                  sizes.size() == n_dst && b_msg.size() == n_src, "per destination: a gradient, W_ih, gates, b_hh");
  std::vector<bool> is_src(n_in, false), is_dst(n_in, false);
  for (auto i : src_of) {
    TORCH_CHECK(i >= 0 && static_cast<size_t>(i) < n_in, "source type out of range");
    is_src[i] = true;
  }
  for (auto i : dst_of) {
    TORCH_CHECK(i >= 0 && static_cast<size_t>(i) < n_in, "destination type out of range");
    is_dst[i] = true;
  }
  std::vector<torch::Tensor> dG(n_in);
  for (size_t i = 0; i < n_in; ++i) {  // the column blocks this step does not fill are zero
    dG[i] = torch::empty_like(G[i]);
    const int64_t msg = slots[i] * d, K = G[i].size(1);
    if (!is_src[i] && msg > 0) dG[i].narrow(1, 0, msg).zero_();
    if (!is_dst[i] && has_update[i] && K > msg) dG[i].narrow(1, msg, K - msg).zero_();
  }
  auto dm_all = torch::empty_like(m_all);
  auto dm = dm_all.split_with_sizes(sizes);
  auto m = m_all.split_with_sizes(sizes);
  std::vector<torch::Tensor> direct(n_in), d_dst;
  for (size_t j = 0; j < n_dst; ++j) {
    const int64_t u = dst_of[j];
    auto r = gru_gates_backward(grads[j].contiguous(), G[u], slots[u] * d, h[u], gates[2 * j], gates[2 * j + 1], b_hh[j],
                                dG[u]);
    at::mm_out(dm[j], r[0], wx[j]);
    direct[u] = r[1];
    d_dst.push_back(weight_grad(r[0], m[j]));
    d_dst.push_back(r[2]);
    d_dst.push_back(r[3]);
  }
  std::vector<torch::Tensor> tables, biases, tgrads;
  std::vector<int64_t> k;
  for (size_t s = 0; s < n_src; ++s) {
    tables.push_back(G[src_of[s]]);
    k.push_back(slots[src_of[s]]);
    biases.push_back(b_msg[s]);
    tgrads.push_back(dG[src_of[s]]);
  }
  auto d_bmsg = tanh_aggregate_backward(tables, k, biases, dm_all, indptr_t, dst, weight_t, d, tgrads);
  std::vector<torch::Tensor> d_h, d_W;
  for (size_t i = 0; i < n_in; ++i) {
    if (!direct[i].defined())
      d_h.push_back(at::mm(dG[i], W[i]).to(torch::kFloat32));
    else if (dG[i].scalar_type() == torch::kFloat32)
      d_h.push_back(at::addmm(direct[i], dG[i], W[i]));
    else
      d_h.push_back(direct[i].add_(at::mm(dG[i], W[i])));
    d_W.push_back(weight_grad(dG[i], hx[i]));
  }
  std::vector<torch::Tensor> ret = d_h;
  ret.insert(ret.end(), d_W.begin(), d_W.end());
  ret.insert(ret.end(), d_bmsg.begin(), d_bmsg.end());
  ret.insert(ret.end(), d_dst.begin(), d_dst.end());
  return ret;
}

}  // namespace

void register_propagation(pybind11::module_& m) {
  m.def("gru_gates_forward", &gru_gates_forward, "GRU gates: (gi, G, col, h, b_ih, b_hh) -> (h_new, rz, n)");
  m.def("gru_gates_backward", &gru_gates_backward,
        "GRU gates backward: (grad, G, col, h, rz, n, b_hh, dG) -> (dgi, dh, db_ih, db_hh); writes dG[:, col:col+3d]");
  m.def("tanh_aggregate_forward", &tanh_aggregate_forward,
        "sum_e w_e tanh(P[src_e] + b) per destination (CSR); leaves tanh(P + b) in the rows edges read");
  m.def("step_forward", &step_forward, "one propagation step forward (see mtnerve/fast/propagation.py's _Step)");
  m.def("step_backward", &step_backward, "one propagation step backward (see mtnerve/fast/propagation.py's _Step)");
  m.def("weight_grad", &weight_grad, "a^T b in float32 for tables a (N, K), b (N, n) (MKL's bf16 GEMM for bf16 tables)");
  m.def("fast_weight_grad", &fast_weight_grad, "whether weight_grad runs on MKL's bf16 GEMM");
  m.def("set_mkl_weight_grad", &set_mkl_weight_grad, "use MKL's bf16 GEMM in weight_grad where it exists (default on)");
  m.def("tanh_aggregate_backward", &tanh_aggregate_backward,
        "gradient of tanh_aggregate_forward: writes the message columns of grads, returns the bias gradients");
}
