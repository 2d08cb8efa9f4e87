// The edge-alignment loss L = sum_i w_i |E_i - T_i| / sum_i w_i, with
// E = Sobel magnitude of gray(render) / max(max_i magnitude, min_scale), in two fused passes
// (forward, backward) for the CPU. Same definition as sharpsplat.edges.maps.image_edges with
// normalize="max" (BT.601 gray, kornia's normalised Sobel with a replicated border,
// sqrt(gx^2 + gy^2 + 1e-12) - 1e-6, gradient through the maximum as torch.amax gives it).
// Why: on the CPU the same loss as ~40 tensor ops cost ~7 ms per 320x240 training step, most of
// it per-op overhead rather than arithmetic. tests/train checks it against the tensor version.
// Rows are shared among OpenMP threads; sums are taken per row and then added in row order, so
// the result does not depend on the thread count.
// The tensor type, the few factories used, the thread count and operator registration, each
// from its own header: registered as torch.ops operators (TORCH_LIBRARY) instead of a pybind11
// module, nothing of pybind11, Python's headers or ATen's full operator set is parsed, which
// took most of each extension's compile time (docs/rendering.md).
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/empty_like.h>
#include <ATen/ops/from_blob.h>
#include <ATen/ops/full.h>
#include <ATen/ops/ones.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

// Below this many pixels per image the threads' start-up costs more than they save.
constexpr int64_t kParallelPixels = 16384;

constexpr float kEps = 1e-12f;
constexpr float kW[3] = {0.299f, 0.587f, 0.114f};  // BT.601, as kornia.color.rgb_to_grayscale

inline int clampi(int v, int hi) { return v < 0 ? 0 : (v > hi ? hi : v); }

// kornia's normalised Sobel pair at (y, x) of g [H, W], replicated border.
inline void sobel_at(const float* g, int H, int W, int y, int x, float& gx, float& gy) {
  const int ym = clampi(y - 1, H - 1), yp = clampi(y + 1, H - 1);
  const int xm = clampi(x - 1, W - 1), xp = clampi(x + 1, W - 1);
  const float* a = g + (size_t)ym * W;
  const float* b = g + (size_t)y * W;
  const float* c = g + (size_t)yp * W;
  gx = 0.125f * ((a[xp] - a[xm]) + 2.f * (b[xp] - b[xm]) + (c[xp] - c[xm]));
  gy = 0.125f * ((c[xm] - a[xm]) + 2.f * (c[x] - a[x]) + (c[xp] - a[xp]));
}

// Gray row y of the RGB planes rb [3, H, W] into out [W] (BT.601).
inline void gray_row(const float* rb, int64_t HW, int W, int y, float* out) {
  const float* r0 = rb + (size_t)y * W;
  for (int x = 0; x < W; ++x) out[x] = kW[0] * r0[x] + kW[1] * r0[HW + x] + kW[2] * r0[2 * HW + x];
}

void check(const at::Tensor& render, const at::Tensor& target, const at::Tensor& weight) {
  TORCH_CHECK(render.dim() == 4 && render.size(1) == 3, "render must be [B, 3, H, W]");
  TORCH_CHECK(render.scalar_type() == at::kFloat && render.is_contiguous(),
              "render must be contiguous float32");
  TORCH_CHECK(target.scalar_type() == at::kFloat && target.is_contiguous() &&
                  target.numel() == render.numel() / 3,
              "target must be contiguous float32 [B, 1, H, W]");
  TORCH_CHECK(weight.numel() == 0 || (weight.scalar_type() == at::kFloat &&
                                      weight.is_contiguous() && weight.numel() == target.numel()),
              "weight must be empty or contiguous float32 [B, 1, H, W]");
}

}  // namespace

// Returns (loss [], gray [B, H, W], magnitude [B, H, W], scale [B], peak [B]), scale =
// max(peak, min_scale). The backward pass takes the magnitudes as they were, so it finds the
// pixels at the maximum by equality with the very values the maximum was taken over.
std::vector<at::Tensor> edge_loss_forward(at::Tensor render, at::Tensor target,
                                          at::Tensor weight, double min_scale) {
  check(render, target, weight);
  const int B = (int)render.size(0), H = (int)render.size(2), W = (int)render.size(3);
  const int64_t HW = (int64_t)H * W;
  auto f32 = at::TensorOptions().dtype(at::kFloat);
  auto gray = at::empty({B, H, W}, f32);
  auto scale = at::empty({B}, f32);
  auto peak = at::empty({B}, f32);
  auto mags = at::empty({B, H, W}, f32);
  const float* r = render.data_ptr<float>();
  const float* t = target.data_ptr<float>();
  const float* w = weight.numel() ? weight.data_ptr<float>() : nullptr;
  const float root_eps = std::sqrt(kEps);
  const bool par = HW >= kParallelPixels;
  std::vector<float> row_max((size_t)H);
  std::vector<double> row_total((size_t)H), row_w((size_t)H);
  double total = 0.0, wsum = 0.0;
  for (int b = 0; b < B; ++b) {
    float* g = gray.data_ptr<float>() + b * HW;
    float* mag = mags.data_ptr<float>() + b * HW;
    const float* rb = r + b * 3 * HW;
    // Each row computes the gray of its three rows itself (cheap), so gray and magnitude need
    // one parallel loop, not two: fewer barriers, which matters when other work shares the cores.
#pragma omp parallel if (par)
    {
      std::vector<float> rows3((size_t)3 * W);
#pragma omp for schedule(static)
      for (int y = 0; y < H; ++y) {
        float* a = rows3.data();
        float* c = a + W;
        float* e = c + W;
        gray_row(rb, HW, W, std::max(y - 1, 0), a);
        gray_row(rb, HW, W, y, c);
        gray_row(rb, HW, W, std::min(y + 1, H - 1), e);
        std::copy(c, c + W, g + (size_t)y * W);  // kept for the backward pass
        float mm = 0.f;
        for (int x = 0; x < W; ++x) {
          // The three rows as a 3-row image: sobel_at's row 1 is row y, borders replicated.
          const int xm = x > 0 ? x - 1 : 0, xp = x < W - 1 ? x + 1 : W - 1;
          const float gx = 0.125f * ((a[xp] - a[xm]) + 2.f * (c[xp] - c[xm]) + (e[xp] - e[xm]));
          const float gy = 0.125f * ((e[xm] - a[xm]) + 2.f * (e[x] - a[x]) + (e[xp] - a[xp]));
          const float m = std::sqrt(gx * gx + gy * gy + kEps) - root_eps;
          mag[(size_t)y * W + x] = m;
          mm = std::max(mm, m);
        }
        row_max[y] = mm;
      }
    }
    const float m_max = *std::max_element(row_max.begin(), row_max.end());
    const float s = std::max(m_max, (float)min_scale);
    peak.data_ptr<float>()[b] = m_max;
    scale.data_ptr<float>()[b] = s;
    const float* tb = t + b * HW;
    const float* wb = w ? w + b * HW : nullptr;
#pragma omp parallel for schedule(static) if (par)
    for (int y = 0; y < H; ++y) {
      double tot = 0.0, ws = 0.0;
      for (int64_t i = (int64_t)y * W; i < (int64_t)(y + 1) * W; ++i) {
        const float d = std::fabs(mag[i] / s - tb[i]);
        tot += wb ? (double)wb[i] * d : d;
        ws += wb ? wb[i] : 1.0;
      }
      row_total[y] = tot;
      row_w[y] = ws;
    }
    for (int y = 0; y < H; ++y) {  // in row order: independent of the thread count
      total += row_total[y];
      wsum += row_w[y];
    }
  }
  const double denom = w ? std::max(wsum, 1.0) : (double)B * HW;
  return {at::full({}, (float)(total / denom), f32), gray, mags, scale, peak};
}

// d loss / d render [B, 3, H, W] for the upstream gradient `grad` (a 0-dim tensor).
at::Tensor edge_loss_backward(at::Tensor grad, at::Tensor gray, at::Tensor mags,
                              at::Tensor target, at::Tensor weight, at::Tensor scale,
                              at::Tensor peak, double min_scale) {
  const int B = (int)gray.size(0), H = (int)gray.size(1), W = (int)gray.size(2);
  const int64_t HW = (int64_t)H * W;
  const float G = grad.item<float>();
  const float* t = target.data_ptr<float>();
  const float* w = weight.numel() ? weight.data_ptr<float>() : nullptr;
  double wsum = 0.0;
  if (w) {
    for (int64_t i = 0; i < (int64_t)B * HW; ++i) wsum += w[i];
    wsum = std::max(wsum, 1.0);
  } else {
    wsum = (double)B * HW;
  }
  const float root_eps = std::sqrt(kEps);
  const bool par = HW >= kParallelPixels;
  std::vector<double> row_dscale((size_t)H);
  std::vector<int64_t> row_ties((size_t)H);
  auto out = at::empty({B, 3, H, W}, at::TensorOptions().dtype(at::kFloat));
  // U, V: d loss / d gx, d gy, zero-padded by 2 so the adjoint stencil below needs no bounds
  // checks (the padding is never written, so it stays zero); P: d loss / d (gray padded by 1,
  // replicate), folded back onto gray afterwards.
  const int PW = W + 4, QW = W + 2;
  std::vector<float> U((size_t)(H + 4) * PW), V((size_t)(H + 4) * PW), P((size_t)(H + 2) * QW);
  for (int b = 0; b < B; ++b) {
    const float* g = gray.data_ptr<float>() + b * HW;
    const float* mag = mags.data_ptr<float>() + b * HW;
    const float* tb = t + b * HW;
    const float* wb = w ? w + b * HW : nullptr;
    const float s = scale.data_ptr<float>()[b], mx = peak.data_ptr<float>()[b];
    // d loss / d (gx, gy) through the direct term; the maximum's share is summed per row.
#pragma omp parallel for schedule(static) if (par)
    for (int y = 0; y < H; ++y) {
      double ds = 0.0;
      int64_t tie = 0;
      float* u = U.data() + (size_t)(y + 2) * PW + 2;
      float* v = V.data() + (size_t)(y + 2) * PW + 2;
      for (int x = 0; x < W; ++x) {
        const size_t i = (size_t)y * W + x;
        float gx, gy;
        sobel_at(g, H, W, y, x, gx, gy);
        const float root = std::sqrt(gx * gx + gy * gy + kEps);
        const float mi = mag[i];
        const float d = mi / s - tb[i];
        const float sign = (d > 0.f) - (d < 0.f);
        const float a = (float)(G * (wb ? wb[i] : 1.f) * sign / wsum);
        ds -= (double)a * mi / ((double)s * s);
        const float k = a / s / root;  // d loss / d m, over the root
        u[x] = 0.125f * k * gx;
        v[x] = 0.125f * k * gy;
        tie += (mi == mx);
      }
      row_dscale[y] = ds;
      row_ties[y] = tie;
    }
    double dscale = 0.0;
    int64_t ties = 0;
    for (int y = 0; y < H; ++y) {  // in row order: independent of the thread count
      dscale += row_dscale[y];
      ties += row_ties[y];
    }
    // torch: clamp_min passes the gradient where peak >= min_scale; amax shares it among ties.
    const float dpeak = (mx >= (float)min_scale && ties) ? (float)(dscale / ties) : 0.f;
    if (dpeak != 0.f) {  // the (usually one) pixels at the maximum
      for (int y = 0; y < H; ++y) {
        if (!row_ties[y]) continue;
        for (int x = 0; x < W; ++x) {
          const size_t i = (size_t)y * W + x;
          if (mag[i] != mx) continue;
          float gx, gy;
          sobel_at(g, H, W, y, x, gx, gy);
          const float k = dpeak / (mag[i] + root_eps);
          U[(size_t)(y + 2) * PW + x + 2] += 0.125f * k * gx;
          V[(size_t)(y + 2) * PW + x + 2] += 0.125f * k * gy;
        }
      }
    }
    // Adjoint of gx = sum_dy w (P[y+1+dy][x+2] - P[y+1+dy][x]), gy likewise over rows.
#pragma omp parallel for schedule(static) if (par)
    for (int Y = 0; Y < H + 2; ++Y) {
      const float* u0 = U.data() + (size_t)(Y + 1) * PW;  // U row Y - 1 (padded +2)
      const float* u1 = U.data() + (size_t)(Y) * PW;      // U row Y - 2
      const float* u2 = U.data() + (size_t)(Y + 2) * PW;  // U row Y
      const float* va = V.data() + (size_t)(Y) * PW;      // V row Y - 2
      const float* vb = V.data() + (size_t)(Y + 2) * PW;  // V row Y
      float* p = P.data() + (size_t)Y * QW;
      for (int X = 0; X < W + 2; ++X) {
        // U at (row, col) with col X - 2 -> padded index X; col X -> X + 2.
        const float cu_l = u1[X] + 2.f * u0[X] + u2[X];
        const float cu_r = u1[X + 2] + 2.f * u0[X + 2] + u2[X + 2];
        const float cv_a = va[X] + 2.f * va[X + 1] + va[X + 2];
        const float cv_b = vb[X] + 2.f * vb[X + 1] + vb[X + 2];
        p[X] = (cu_l - cu_r) + (cv_a - cv_b);
      }
    }
    // Replicate padding's adjoint: fold the outer ring onto the border pixels.
    for (int X = 0; X < QW; ++X) {
      P[(size_t)1 * QW + X] += P[X];
      P[(size_t)H * QW + X] += P[(size_t)(H + 1) * QW + X];
    }
    for (int Y = 1; Y <= H; ++Y) {
      P[(size_t)Y * QW + 1] += P[(size_t)Y * QW];
      P[(size_t)Y * QW + W] += P[(size_t)Y * QW + W + 1];
    }
    float* o = out.data_ptr<float>() + b * 3 * HW;
#pragma omp parallel for schedule(static) if (par)
    for (int y = 0; y < H; ++y)
      for (int x = 0; x < W; ++x) {
        const float gg = P[(size_t)(y + 1) * QW + x + 1];
        const size_t i = (size_t)y * W + x;
        o[i] = kW[0] * gg;
        o[HW + i] = kW[1] * gg;
        o[2 * HW + i] = kW[2] * gg;
      }
  }
  return out;
}

TORCH_LIBRARY(TORCH_EXTENSION_NAME, m) {
  m.def("edge_loss_forward", &edge_loss_forward);
  m.def("edge_loss_backward", &edge_loss_backward);
}
