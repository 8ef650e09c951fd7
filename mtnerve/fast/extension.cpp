// The fast backend's C++ extension as one translation unit: the propagation step's kernels and the PPO
// update's, each in its own file, compiled together by mtnerve/fast/build.py (torch's headers are parsed
// once, not once per file).

#include <torch/extension.h>

#include "propagation.cpp"
#include "ppo.cpp"

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  register_propagation(m);
  register_ppo(m);
}
