"""An optional fused LSTM cell for CPUs: the gate arithmetic of a dream step in one pass.

Eager PyTorch spends most of a dream step outside the matrix multiply on sigmoid and tanh
(Sleef-accurate, one pass each) and on widening bfloat16 gates to float32. This kernel reads
the gates once (float32 or bfloat16), uses a rational tanh (Eigen's `generic_fast_tanh_float`,
a few ulp; σ(x) = ½ + ½·tanh(x/2)) that the compiler vectorises, and writes c' and h' — the
same LSTM equations as `core.lstm_gates`, within about 2e-6.

It is built on first use with the C++ compiler (`torch.utils.cpp_extension.load_inline`, about
half a minute, then cached by PyTorch) and used only when a dream is made with `compile=True`.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from dreamfill.errors import ConfigError

_SOURCE = r"""
#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <c10/util/BFloat16.h>

// Eigen's generic_fast_tanh_float: a 13/6 rational fit, clamped to [-7.9, 7.9].
static inline float fast_tanh(float x) {
  const float lim = 7.90531110763549805f;
  x = x < -lim ? -lim : (x > lim ? lim : x);
  const float x2 = x * x;
  float p = -2.76076847742355e-16f;
  p = p * x2 + 2.00018790482477e-13f;
  p = p * x2 + -8.60467152213735e-11f;
  p = p * x2 + 5.12229709037114e-08f;
  p = p * x2 + 1.48572235717979e-05f;
  p = p * x2 + 6.37261928875436e-04f;
  p = p * x2 + 4.89352455891786e-03f;
  float q = 1.19825839466702e-06f;
  q = q * x2 + 1.18534705686654e-04f;
  q = q * x2 + 2.26843463243900e-03f;
  q = q * x2 + 4.89352518554385e-03f;
  return x * p / q;
}
static inline float fast_sigmoid(float x) { return 0.5f + 0.5f * fast_tanh(0.5f * x); }

// gates [N, 4H] in (f, i, o, g) order; c [N, H]; h_out rows of H (any row stride).
template <typename T>
static void cell(const T* G, int64_t ldg, const float* C, int64_t ldc, float* CO, float* HO,
                 int64_t ldh, int64_t N, int64_t H) {
  at::parallel_for(0, N, 8, [&](int64_t begin, int64_t end) {
    for (int64_t n = begin; n < end; ++n) {
      const T* g = G + n * ldg;
      const float* cp = C + n * ldc;
      float* co = CO + n * H;
      float* ho = HO + n * ldh;
#pragma omp simd
      for (int64_t j = 0; j < H; ++j) {
        const float f = fast_sigmoid(static_cast<float>(g[j]));
        const float i = fast_sigmoid(static_cast<float>(g[H + j]));
        const float o = fast_sigmoid(static_cast<float>(g[2 * H + j]));
        const float cn = f * cp[j] + i * fast_tanh(static_cast<float>(g[3 * H + j]));
        co[j] = cn;
        ho[j] = o * fast_tanh(cn);
      }
    }
  });
}

torch::Tensor lstm_cell(torch::Tensor gates, torch::Tensor c, torch::Tensor h_out) {
  const int64_t N = c.size(0), H = c.size(1);
  TORCH_CHECK(gates.dim() == 2 && gates.size(0) == N && gates.size(1) == 4 * H, "gates shape");
  TORCH_CHECK(gates.stride(1) == 1 && c.stride(1) == 1 && h_out.stride(1) == 1, "unit stride");
  TORCH_CHECK(c.scalar_type() == at::kFloat && h_out.scalar_type() == at::kFloat, "float32 state");
  TORCH_CHECK(gates.device().is_cpu() && c.device().is_cpu() && h_out.device().is_cpu(), "CPU");
  auto c_out = torch::empty({N, H}, c.options());
  if (gates.scalar_type() == at::kBFloat16) {
    cell(reinterpret_cast<const c10::BFloat16*>(gates.data_ptr()), gates.stride(0),
         c.data_ptr<float>(), c.stride(0), c_out.data_ptr<float>(), h_out.data_ptr<float>(),
         h_out.stride(0), N, H);
  } else {
    TORCH_CHECK(gates.scalar_type() == at::kFloat, "gates must be float32 or bfloat16");
    cell(gates.data_ptr<float>(), gates.stride(0), c.data_ptr<float>(), c.stride(0),
         c_out.data_ptr<float>(), h_out.data_ptr<float>(), h_out.stride(0), N, H);
  }
  return c_out;
}
"""

_built: Callable | None = None


def fused_lstm_cell() -> Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]:
    """`cell(gates, c, h_out) -> c'`, built (once per machine, cached) with the C++ compiler."""
    global _built
    if _built is None:
        from torch.utils.cpp_extension import load_inline

        try:
            module = load_inline(
                name="dreamfill_dream_cell_v1",
                cpp_sources=_SOURCE,
                functions=["lstm_cell"],
                extra_cflags=["-O3", "-march=native", "-fopenmp"],
            )
        except (RuntimeError, OSError) as err:
            raise ConfigError(
                "compile=True needs a working C++ compiler for the fused dream cell "
                f"({err}); use compile=False"
            ) from err
        _built = module.lstm_cell
    return _built
