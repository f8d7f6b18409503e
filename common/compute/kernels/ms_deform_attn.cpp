// Multi-scale deformable attention, forward only, float32 on the CPU: one pass over the sampling
// points that gathers the four bilinear corners of each point from the value tensor in its natural
// (N, S, M, D) layout and accumulates them weighted by the bilinear and attention weights.
// Semantics are those of grid_sample(mode="bilinear", padding_mode="zeros", align_corners=False)
// per level followed by the weighted sum over levels and points (the pure-torch reference in
// common/perception/model/attention.py), without materialising the sampled tensor.
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <cmath>
#include <vector>

namespace {

void check(const torch::Tensor& t, const char* name, int64_t dim) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be on the CPU");
  TORCH_CHECK(t.scalar_type() == torch::kFloat32, name, " must be float32");
  TORCH_CHECK(t.dim() == dim, name, " must have ", dim, " dimensions, got ", t.dim());
}

struct Geometry {
  int64_t q, m, nl, p, s;
  const int64_t* hw;     // (L, 2): h, w per level
  const int64_t* start;  // (L): the level's first row in S
};

// One (sample, query, head): every level and point, accumulated in registers. D is the head's
// channel count: a compile-time constant for the common sizes (so the channel loop vectorises),
// or 0 for any size (given at run time in d).
template <int D>
void attend(const Geometry& g, int64_t d_rt, int64_t h, const float* __restrict__ vb,
            const float* __restrict__ loc, const float* __restrict__ aw,
            float* __restrict__ out) {
  const int64_t d = D > 0 ? D : d_rt;
  const int64_t row_stride = g.m * d;
  {
    float acc[D > 0 ? D : 1024];
    for (int64_t j = 0; j < d; ++j) acc[j] = 0.0f;
    const int64_t point0 = h * g.nl * g.p;
    for (int64_t l = 0; l < g.nl; ++l) {
      const int64_t hh = g.hw[2 * l], ww = g.hw[2 * l + 1];
      const float fw = static_cast<float>(ww), fh = static_cast<float>(hh);
      const float* __restrict__ vl = vb + g.start[l] * row_stride + h * d;
      for (int64_t k = 0; k < g.p; ++k) {
        const int64_t pt = point0 + l * g.p + k;
        const float x = loc[2 * pt] * fw - 0.5f;
        const float y = loc[2 * pt + 1] * fh - 0.5f;
        const float xf = std::floor(x), yf = std::floor(y);
        if (!(xf >= -1.0f && xf < fw && yf >= -1.0f && yf < fh)) {
          continue;  // all four corners outside (or a NaN coordinate): contributes zero
        }
        const float a = aw[pt];
        const float fx = x - xf, fy = y - yf;
        const int64_t x0 = static_cast<int64_t>(xf), y0 = static_cast<int64_t>(yf);
        const float cw[4] = {(1.0f - fx) * (1.0f - fy) * a, fx * (1.0f - fy) * a,
                             (1.0f - fx) * fy * a, fx * fy * a};
        for (int c = 0; c < 4; ++c) {
          const int64_t xi = x0 + (c & 1), yi = y0 + (c >> 1);
          if (xi < 0 || xi >= ww || yi < 0 || yi >= hh) continue;
          const float* __restrict__ row = vl + (yi * ww + xi) * row_stride;
          const float w = cw[c];
          for (int64_t j = 0; j < d; ++j) acc[j] += w * row[j];
        }
      }
    }
    for (int64_t j = 0; j < d; ++j) out[h * d + j] = acc[j];
  }
}

}  // namespace

torch::Tensor ms_deform_attn_forward(torch::Tensor value, torch::Tensor shapes,
                                     torch::Tensor locations, torch::Tensor weights) {
  check(value, "value", 4);
  check(locations, "locations", 6);
  check(weights, "weights", 5);
  TORCH_CHECK(shapes.scalar_type() == torch::kInt64 && shapes.dim() == 2 && shapes.size(1) == 2,
              "shapes must be an int64 (L, 2) tensor of (h, w)");
  value = value.contiguous();
  locations = locations.contiguous();
  weights = weights.contiguous();
  shapes = shapes.contiguous();
  const int64_t n = value.size(0), s = value.size(1), m = value.size(2), d = value.size(3);
  const int64_t q = locations.size(1), nl = locations.size(3), p = locations.size(4);
  TORCH_CHECK(locations.size(0) == n && locations.size(2) == m && locations.size(5) == 2,
              "locations must be (N, Q, M, L, P, 2) matching value (N, S, M, D)");
  TORCH_CHECK(weights.size(0) == n && weights.size(1) == q && weights.size(2) == m &&
                  weights.size(3) == nl && weights.size(4) == p,
              "weights must be (N, Q, M, L, P) matching locations");
  TORCH_CHECK(shapes.size(0) == nl, "shapes must have one row per level");
  const int64_t* hw = shapes.data_ptr<int64_t>();
  std::vector<int64_t> start(nl);
  int64_t total = 0;
  for (int64_t l = 0; l < nl; ++l) {
    TORCH_CHECK(hw[2 * l] > 0 && hw[2 * l + 1] > 0, "level sizes must be positive");
    start[l] = total;
    total += hw[2 * l] * hw[2 * l + 1];
  }
  TORCH_CHECK(total == s, "spatial shapes cover ", total, " values, value has ", s);

  TORCH_CHECK(d >= 1 && d <= 1024, "the head's channel count must be 1..1024, got ", d);
  auto out = torch::empty({n, q, m * d}, value.options());
  const float* v = value.data_ptr<float>();
  const float* loc = locations.data_ptr<float>();
  const float* aw = weights.data_ptr<float>();
  float* o = out.data_ptr<float>();
  const Geometry g{q, m, nl, p, s, hw, start.data()};
  const int64_t per_query = m * nl * p;

  at::parallel_for(0, n * q, 1, [&](int64_t begin, int64_t end) {
    for (int64_t nq = begin; nq < end; ++nq) {
      const float* vb = v + (nq / q) * s * m * d;
      const float* lq = loc + nq * per_query * 2;
      const float* aq = aw + nq * per_query;
      float* oq = o + nq * m * d;
      for (int64_t h = 0; h < m; ++h) {
        switch (d) {
          case 16: attend<16>(g, d, h, vb, lq, aq, oq); break;
          case 32: attend<32>(g, d, h, vb, lq, aq, oq); break;
          case 64: attend<64>(g, d, h, vb, lq, aq, oq); break;
          default: attend<0>(g, d, h, vb, lq, aq, oq); break;
        }
      }
    }
  });
  return out;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, mod) {
  mod.def("forward", &ms_deform_attn_forward,
          "multi-scale deformable attention, float32 CPU forward");
}
