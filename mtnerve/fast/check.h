// Shared by the fast backend's C++ sources: a tensor the kernels read as plain float32 memory.
#pragma once

#include <torch/extension.h>

// t must be a contiguous float32 CPU tensor, or an error naming it.
inline void check(const torch::Tensor& t, const char* name) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be a CPU tensor");
  TORCH_CHECK(t.scalar_type() == torch::kFloat32, name, " must be float32");
  TORCH_CHECK(t.is_contiguous(), name, " must be contiguous");
}
