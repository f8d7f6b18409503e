// Multi-scale deformable attention from raw sampling offsets and attention logits, forward only,
// float32 on the CPU. Per (sample, query, head) it takes the softmax of the L * P logits, places
// each point at its reference point plus its offset (in pixels of its level), and accumulates the
// four bilinear corners of every point, gathered from the value tensor in its natural (N, S, M, D)
// layout, weighted by the bilinear and attention weights: one pass, no sampled tensor. The
// semantics are those of common.perception.model.attention.deform_attend (softmax, then
// grid_sample(mode="bilinear", padding_mode="zeros", align_corners=False) per level and the
// weighted sum over levels and points).
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

constexpr int64_t kMaxPoints = 4096;  // L * P per head
constexpr int64_t kMaxChannels = 1024;  // D per head

void check(const torch::Tensor& t, const char* name, int64_t dim) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be on the CPU");
  TORCH_CHECK(t.scalar_type() == torch::kFloat32, name, " must be float32");
  TORCH_CHECK(t.dim() == dim, name, " must have ", dim, " dimensions, got ", t.dim());
}

struct Geometry {
  int64_t m, nl, p, lr, z;
  const int64_t* hw;     // (L, 2): h, w per level
  const int64_t* start;  // (L): the level's first row in S
};

// One (sample, query, head). D: the head's channel count as a compile-time constant for the
// common widths (the channel loop vectorises), or 0 for any width (d_rt). First the softmax and
// every point's pixel coordinates (loops without branches, which the compiler vectorises), then
// per point its four corners: without bounds checks where all four are inside the level.
template <int D>
void attend(const Geometry& g, int64_t d_rt, int64_t h, const float* __restrict__ vb,
            const float* __restrict__ ref, const float* __restrict__ off,
            const float* __restrict__ logits, float* __restrict__ out) {
  const int64_t d = D > 0 ? D : d_rt;
  const int64_t row_stride = g.m * d;
  const int64_t lp = g.nl * g.p;
  alignas(32) float w[kMaxPoints];
  alignas(32) float px[kMaxPoints];
  alignas(32) float py[kMaxPoints];
  float top = logits[0];
  for (int64_t i = 1; i < lp; ++i) top = std::max(top, logits[i]);
  float sum = 0.0f;
  for (int64_t i = 0; i < lp; ++i) {
    w[i] = std::exp(logits[i] - top);
    sum += w[i];
  }
  // The points' pixel coordinates, level by level (a loop the compiler vectorises).
  for (int64_t l = 0; l < g.nl; ++l) {
    const float fw = static_cast<float>(g.hw[2 * l + 1]), fh = static_cast<float>(g.hw[2 * l]);
    const float* __restrict__ rl = ref + (g.lr == 1 ? 0 : l) * g.z * 2;
    const float* __restrict__ ol = off + 2 * l * g.p;
    float* __restrict__ xl = px + l * g.p;
    float* __restrict__ yl = py + l * g.p;
    for (int64_t k0 = 0; k0 < g.p; k0 += g.z) {  // point k uses anchor k % Z (Z divides P)
      for (int64_t zi = 0; zi < g.z; ++zi) {
        const int64_t k = k0 + zi;
        xl[k] = (rl[2 * zi] + ol[2 * k] / fw) * fw - 0.5f;
        yl[k] = (rl[2 * zi + 1] + ol[2 * k + 1] / fh) * fh - 0.5f;
      }
    }
  }
  float acc[D > 0 ? D : kMaxChannels];
  for (int64_t j = 0; j < d; ++j) acc[j] = 0.0f;
  for (int64_t l = 0; l < g.nl; ++l) {
    const int64_t hh = g.hw[2 * l], ww = g.hw[2 * l + 1];
    const float fw = static_cast<float>(ww), fh = static_cast<float>(hh);
    const float* __restrict__ vl = vb + g.start[l] * row_stride + h * d;
    for (int64_t k = 0; k < g.p; ++k) {
      const int64_t pt = l * g.p + k;
      const float x = px[pt], y = py[pt];
      const float xf = std::floor(x), yf = std::floor(y);
      if (!(xf >= -1.0f && xf < fw && yf >= -1.0f && yf < fh)) {
        continue;  // all four corners outside (or a NaN coordinate): contributes zero
      }
      const float a = w[pt] / sum;
      const float fx = x - xf, fy = y - yf;
      const int64_t x0 = static_cast<int64_t>(xf), y0 = static_cast<int64_t>(yf);
      const float c00 = (1.0f - fx) * (1.0f - fy) * a, c01 = fx * (1.0f - fy) * a;
      const float c10 = (1.0f - fx) * fy * a, c11 = fx * fy * a;
      if (x0 >= 0 && x0 + 1 < ww && y0 >= 0 && y0 + 1 < hh) {  // all four inside: no checks
        const float* __restrict__ r0 = vl + (y0 * ww + x0) * row_stride;
        const float* __restrict__ r1 = r0 + ww * row_stride;
        for (int64_t j = 0; j < d; ++j) {
          acc[j] += c00 * r0[j] + c01 * r0[row_stride + j] + c10 * r1[j] + c11 * r1[row_stride + j];
        }
        continue;
      }
      const float cw[4] = {c00, c01, c10, c11};
      for (int c = 0; c < 4; ++c) {
        const int64_t xi = x0 + (c & 1), yi = y0 + (c >> 1);
        if (xi < 0 || xi >= ww || yi < 0 || yi >= hh) continue;
        const float* __restrict__ row = vl + (yi * ww + xi) * row_stride;
        const float cwc = cw[c];
        for (int64_t j = 0; j < d; ++j) acc[j] += cwc * row[j];
      }
    }
  }
  for (int64_t j = 0; j < d; ++j) out[h * d + j] = acc[j];
}

}  // namespace

torch::Tensor deform_attend_forward(torch::Tensor value, torch::Tensor shapes, torch::Tensor ref,
                                    torch::Tensor offsets, torch::Tensor logits) {
  check(value, "value", 4);
  check(ref, "ref", 5);
  check(offsets, "offsets", 6);
  check(logits, "logits", 4);
  TORCH_CHECK(shapes.scalar_type() == torch::kInt64 && shapes.dim() == 2 && shapes.size(1) == 2,
              "shapes must be an int64 (L, 2) tensor of (h, w)");
  value = value.contiguous();
  ref = ref.contiguous();
  offsets = offsets.contiguous();
  logits = logits.contiguous();
  shapes = shapes.contiguous();
  const int64_t n = value.size(0), s = value.size(1), m = value.size(2), d = value.size(3);
  const int64_t q = offsets.size(1), nl = offsets.size(3), p = offsets.size(4);
  const int64_t lr = ref.size(2), z = ref.size(3);
  TORCH_CHECK(offsets.size(0) == n && offsets.size(2) == m && offsets.size(5) == 2,
              "offsets must be (N, Q, M, L, P, 2) matching value (N, S, M, D)");
  TORCH_CHECK(ref.size(0) == n && ref.size(1) == q && (lr == 1 || lr == nl) && z >= 1 &&
                  p % z == 0 && ref.size(4) == 2,
              "ref must be (N, Q, 1 or L, Z, 2) with Z dividing the points");
  TORCH_CHECK(logits.size(0) == n && logits.size(1) == q && logits.size(2) == m &&
                  logits.size(3) == nl * p,
              "logits must be (N, Q, M, L * P) matching offsets");
  TORCH_CHECK(shapes.size(0) == nl, "shapes must have one row per level");
  TORCH_CHECK(nl * p >= 1 && nl * p <= kMaxPoints, "levels x points must be 1..", kMaxPoints);
  TORCH_CHECK(d >= 1 && d <= kMaxChannels, "the head's channels must be 1..", kMaxChannels);
  const int64_t* hw = shapes.data_ptr<int64_t>();
  std::vector<int64_t> start(nl);
  int64_t total = 0;
  for (int64_t l = 0; l < nl; ++l) {
    TORCH_CHECK(hw[2 * l] > 0 && hw[2 * l + 1] > 0, "level sizes must be positive");
    start[l] = total;
    total += hw[2 * l] * hw[2 * l + 1];
  }
  TORCH_CHECK(total == s, "spatial shapes cover ", total, " values, value has ", s);

  auto out = torch::empty({n, q, m * d}, value.options());
  const float* v = value.data_ptr<float>();
  const float* rf = ref.data_ptr<float>();
  const float* of = offsets.data_ptr<float>();
  const float* lg = logits.data_ptr<float>();
  float* o = out.data_ptr<float>();
  const Geometry g{m, nl, p, lr, z, hw, start.data()};

  at::parallel_for(0, n * q, 1, [&](int64_t begin, int64_t end) {
    for (int64_t nq = begin; nq < end; ++nq) {
      const float* vb = v + (nq / q) * s * m * d;
      const float* rq = rf + nq * lr * z * 2;
      float* oq = o + nq * m * d;
      for (int64_t h = 0; h < m; ++h) {
        const float* oh = of + (nq * m + h) * nl * p * 2;
        const float* lh = lg + (nq * m + h) * nl * p;
        switch (d) {
          case 16: attend<16>(g, d, h, vb, rq, oh, lh, oq); break;
          case 32: attend<32>(g, d, h, vb, rq, oh, lh, oq); break;
          case 64: attend<64>(g, d, h, vb, rq, oh, lh, oq); break;
          default: attend<0>(g, d, h, vb, rq, oh, lh, oq); break;
        }
      }
    }
  });
  return out;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, mod) {
  mod.def("forward", &deform_attend_forward,
          "deformable attention from offsets and logits, float32 CPU forward");
}
