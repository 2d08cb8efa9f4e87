// D-SSIM = 1 - sum_i w_i S_i / sum_i w_i for the CPU, forward and backward (gradient with respect
// to the prediction only; the photo is a constant). S is the SSIM map of
// sharpsplat.train.losses.ssim: a separable Gaussian window g (odd length K = 2R + 1), reflect
// padding (index -1 -> 1, as torch's "reflect"), C1 = 0.01^2, C2 = 0.03^2, per channel:
//   mu_x = g*x, mu_y = g*y, e_xx = g*(x x), e_yy = g*(y y), e_xy = g*(x y)
//   S = (2 mu_x mu_y + C1)(2 (e_xy - mu_x mu_y) + C2) / ((mu_x^2 + mu_y^2 + C1)(e_xx - mu_x^2 + e_yy - mu_y^2 + C2))
// Why: on the CPU the tensor version (banded matmuls or kornia's convolutions, with autograd)
// takes 21 ms forward + backward at 320x240, 445 ms at 960x720 (2 threads, bench_losses.py). Here each
// blur is a 1D pass along rows and one along columns. Rows are shared among OpenMP threads;
// sums are taken per row and added in row order, so results do not depend on the thread count.
// tests/train/test_fused_ssim.py checks values and gradients against the tensor version.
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

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

constexpr float kC1 = 0.01f * 0.01f, kC2 = 0.03f * 0.03f;
constexpr int kMaps = 5;  // mu_x, mu_y, e_xx, e_yy, e_xy
// Below this many pixels per image the threads' start-up costs more than they save.
constexpr int64_t kParallelPixels = 16384;

// The four factors of S = a1 a2 / (b1 b2) from one pixel's five moments.
struct SsimTerms {
  float a1, a2, b1, b2;
};
inline SsimTerms ssim_terms(float mx, float my, float exx, float eyy, float exy) {
  return {2.f * mx * my + kC1, 2.f * (exy - mx * my) + kC2, mx * mx + my * my + kC1,
          (exx - mx * mx) + (eyy - my * my) + kC2};
}

inline int reflect(int i, int n) { return i < 0 ? -i : (i > n - 1 ? 2 * (n - 1) - i : i); }

// The build's native float vector (GCC/Clang vector extensions), for the blurs' x loops.
#if defined(__AVX512F__)
constexpr int kVL = 16;
#elif defined(__AVX__)
constexpr int kVL = 8;
#else
constexpr int kVL = 4;
#endif
typedef float vfl __attribute__((vector_size(kVL * sizeof(float))));
inline vfl vload(const float* p) {
  vfl v;
  __builtin_memcpy(&v, p, sizeof v);
  return v;
}
inline void vstore(float* p, vfl v) { __builtin_memcpy(p, &v, sizeof v); }

// o[x] = sum over taps t, in order t = 0 .. T-1, of w[t] * src[t][x], for x in [0, n): every
// blur below is this with its own tap rows. Each output is summed in registers, starting from
// zero, tap by tap (one multiply-add each): the same float operations in the same order as
// adding each tap into o in memory, which the earlier loops did (and paid a load and a store
// of o per tap), so the results are bit for bit the same.
inline void taps_sum(float* o, int n, const float* const* src, const float* w, int T) {
  int x = 0;
  for (; x + 4 * kVL <= n; x += 4 * kVL) {  // four independent sums hide the FMA latency
    vfl a0 = {}, a1 = {}, a2 = {}, a3 = {};
    for (int t = 0; t < T; ++t) {
      const float* s = src[t] + x;
      const float wt = w[t];
      a0 += wt * vload(s);
      a1 += wt * vload(s + kVL);
      a2 += wt * vload(s + 2 * kVL);
      a3 += wt * vload(s + 3 * kVL);
    }
    vstore(o + x, a0);
    vstore(o + x + kVL, a1);
    vstore(o + x + 2 * kVL, a2);
    vstore(o + x + 3 * kVL, a3);
  }
  for (; x + kVL <= n; x += kVL) {
    vfl a = {};
    for (int t = 0; t < T; ++t) a += w[t] * vload(src[t] + x);
    vstore(o + x, a);
  }
  for (; x < n; ++x) {  // fmaf spelt out: a reduction over t may not be contracted
    float a = 0.f;
    for (int t = 0; t < T; ++t) a = __builtin_fmaf(w[t], src[t][x], a);
    o[x] = a;
  }
}

constexpr int kMaxTaps = 64;  // window <= 63 (checked)

// One output row y of the column (vertical) blur of `m` maps laid out [m][H][W], reflect padding.
inline void blur_column_row(const float* src, float* dst, int m, int H, int W, int y,
                            const float* g, int R) {
  const float* rows[kMaxTaps];
  for (int c = 0; c < m; ++c) {
    for (int k = -R; k <= R; ++k) rows[k + R] = src + ((size_t)c * H + reflect(y + k, H)) * W;
    taps_sum(dst + ((size_t)c * H + y) * W, W, rows, g, 2 * R + 1);
  }
}

void check(const at::Tensor& pred, const at::Tensor& target, const at::Tensor& weight,
           const at::Tensor& kernel) {
  TORCH_CHECK(pred.dim() == 4 && pred.scalar_type() == at::kFloat && pred.is_contiguous(),
              "pred must be contiguous float32 [B, C, H, W]");
  TORCH_CHECK(target.sizes() == pred.sizes() && target.scalar_type() == at::kFloat &&
                  target.is_contiguous(),
              "target must be contiguous float32 like pred");
  TORCH_CHECK(weight.numel() == 0 ||
                  (weight.scalar_type() == at::kFloat && weight.is_contiguous() &&
                   weight.numel() == pred.size(0) * pred.size(2) * pred.size(3)),
              "weight must be empty or contiguous float32 [B, 1, H, W]");
  TORCH_CHECK(kernel.dim() == 1 && kernel.size(0) % 2 == 1 && kernel.size(0) < kMaxTaps &&
                  kernel.scalar_type() == at::kFloat,
              "kernel must be an odd-length float32 vector (at most 63 taps)");
  const int R = (int)kernel.size(0) / 2;
  TORCH_CHECK(pred.size(2) > R && pred.size(3) > R, "image smaller than the window's radius");
}

// S along one row (pixels r0 .. r0 + W - 1) of one channel's moments mp [5][H][W] -> out [W]:
// row pointers (restrict), so the compiler vectorises the loop.
inline void ssim_row(const float* __restrict mp, float* __restrict out, int64_t HW, size_t r0,
                     int W) {
  const float* __restrict pmx = mp + r0;
  const float* __restrict pmy = mp + HW + r0;
  const float* __restrict pxx = mp + 2 * HW + r0;
  const float* __restrict pyy = mp + 3 * HW + r0;
  const float* __restrict pxy = mp + 4 * HW + r0;
  for (int x = 0; x < W; ++x) {
    const auto [a1, a2, b1, b2] = ssim_terms(pmx[x], pmy[x], pxx[x], pyy[x], pxy[x]);
    out[x] = a1 * a2 / (b1 * b2);
  }
}

// d loss / d (mu_x, e_xx, e_xy) along one row (pixels r0 .. r0 + W - 1) of one channel, from its
// moments mp [5][H][W] and d loss / d S (per pixel with a mask, else gs_all). A function of its
// own, restrict-qualified and without a branch inside, so the compiler vectorises it.
template <bool MASK>
inline void grad_moments_row(const float* __restrict mp, float* __restrict dc,
                             const float* __restrict gsr, float gs_all, int64_t HW, size_t r0,
                             int W) {
  // The five moment rows and three output rows as their own pointers (the vectoriser gives up
  // on the combined indexing).
  const float* __restrict pmx = mp + r0;
  const float* __restrict pmy = mp + HW + r0;
  const float* __restrict pxx = mp + 2 * HW + r0;
  const float* __restrict pyy = mp + 3 * HW + r0;
  const float* __restrict pxy = mp + 4 * HW + r0;
  float* __restrict o0 = dc + r0;
  float* __restrict o1 = dc + HW + r0;
  float* __restrict o2 = dc + 2 * HW + r0;
  for (int x = 0; x < W; ++x) {
    const float mx = pmx[x], my = pmy[x];
    const auto [a1, a2, b1, b2] = ssim_terms(mx, my, pxx[x], pyy[x], pxy[x]);
    const float den = b1 * b2;
    const float s = a1 * a2 / den;
    const float gs = MASK ? gsr[x] : gs_all;
    o0[x] = gs * (2.f * my * (a2 - a1) / den - 2.f * mx * s * (1.f / b1 - 1.f / b2));
    o1[x] = gs * (-s / b2);
    o2[x] = gs * (2.f * a1 / den);
  }
}

double weight_sum(const float* w, int64_t B, int64_t C, int64_t HW) {
  if (!w) return (double)(B * C * HW);
  double s = 0.0;
  for (int64_t i = 0; i < B * HW; ++i) s += w[i];
  return std::max(s * (double)C, 1.0);
}

}  // namespace

// Returns (loss [], maps [B, C, 5, H, W]): the five blurred moments, kept for the backward pass.
std::vector<at::Tensor> dssim_forward(at::Tensor pred, at::Tensor target,
                                      at::Tensor weight, at::Tensor kernel) {
  check(pred, target, weight, kernel);
  const int B = (int)pred.size(0), C = (int)pred.size(1), H = (int)pred.size(2),
            W = (int)pred.size(3);
  const int64_t HW = (int64_t)H * W;
  const int R = (int)kernel.size(0) / 2;
  const float* g = kernel.data_ptr<float>();
  const bool par = HW >= kParallelPixels;
  auto f32 = at::TensorOptions().dtype(at::kFloat);
  auto maps = at::empty({B, C, kMaps, H, W}, f32);
  // Row-blurred moments of every channel of one image, [C][5][H][W]. Each parallel loop runs
  // over all C x H rows at once: few barriers, which matters when other work shares the cores.
  // Reused across calls (every element is written before it is read; fresh pages cost more).
  // thread_local belongs to the calling thread: parallel regions use the pointer, not the name.
  static thread_local std::vector<float> rows_buf;
  rows_buf.resize((size_t)C * kMaps * HW);
  float* rows = rows_buf.data();
  std::vector<double> row_sum((size_t)C * H);
  std::vector<float> ssim_row_buf((size_t)(par ? omp_get_max_threads() : 1) * W);
  float* const ssim_buf = ssim_row_buf.data();
  const float* w = weight.numel() ? weight.data_ptr<float>() : nullptr;
  const int PW = W + 2 * R;
  double total = 0.0;
  for (int b = 0; b < B; ++b) {
    const float* xb = pred.data_ptr<float>() + (size_t)b * C * HW;
    const float* yb = target.data_ptr<float>() + (size_t)b * C * HW;
    float* mb = maps.data_ptr<float>() + (size_t)b * C * kMaps * HW;
    const float* wb = w ? w + (size_t)b * HW : nullptr;
    // Along rows: the five products of a row, reflect-padded, then the 1D window.
#pragma omp parallel if (par)
    {
      std::vector<float> pad((size_t)kMaps * PW);
#pragma omp for schedule(static)
      for (int cy = 0; cy < C * H; ++cy) {
        const int c = cy / H, y = cy % H;
        const float* xr = xb + (size_t)c * HW + (size_t)y * W;
        const float* yr = yb + (size_t)c * HW + (size_t)y * W;
        // padded entry i is pixel reflect(i - R): the R entries at each end by reflection, the
        // W between them straight (a loop without indirection, which vectorises)
        float* __restrict p0 = pad.data();
        auto end_entry = [&](int i) {
          const int j = reflect(i - R, W);
          const float a = xr[j], t = yr[j];
          p0[i] = a;
          p0[PW + i] = t;
          p0[2 * PW + i] = a * a;
          p0[3 * PW + i] = t * t;
          p0[4 * PW + i] = a * t;
        };
        for (int i = 0; i < R; ++i) end_entry(i);
        for (int i = R + W; i < PW; ++i) end_entry(i);
        for (int x = 0; x < W; ++x) {
          const float a = xr[x], t = yr[x];
          p0[R + x] = a;
          p0[PW + R + x] = t;
          p0[2 * PW + R + x] = a * a;
          p0[3 * PW + R + x] = t * t;
          p0[4 * PW + R + x] = a * t;
        }
        for (int m = 0; m < kMaps; ++m) {
          const float* pm = pad.data() + (size_t)m * PW;
          const float* taps[kMaxTaps];
          for (int k = 0; k <= 2 * R; ++k) taps[k] = pm + k;
          taps_sum(rows + (((size_t)c * kMaps + m) * H + y) * W, W, taps, g, 2 * R + 1);
        }
      }
    }
    // Along columns, then the SSIM of that row (its blurred moments are kept for backward).
#pragma omp parallel for schedule(static) if (par)
    for (int cy = 0; cy < C * H; ++cy) {
      const int c = cy / H, y = cy % H;
      float* mp = mb + (size_t)c * kMaps * HW;
      blur_column_row(rows + (size_t)c * kMaps * HW, mp, kMaps, H, W, y, g, R);
      float* srow = ssim_buf + (size_t)omp_get_thread_num() * W;
      ssim_row(mp, srow, HW, (size_t)y * W, W);  // vectorised; the sum below stays in order
      double s = 0.0;
      for (int x = 0; x < W; ++x) s += wb ? (double)wb[(size_t)y * W + x] * srow[x] : srow[x];
      row_sum[cy] = s;
    }
    for (int cy = 0; cy < C * H; ++cy) total += row_sum[cy];  // in order: thread-count independent
  }
  const double mean = total / weight_sum(w, B, C, HW);
  return {at::full({}, (float)(1.0 - mean), f32), maps};
}

// d loss / d pred [B, C, H, W] for the upstream gradient `grad` (0-dim).
at::Tensor dssim_backward(at::Tensor grad, at::Tensor pred, at::Tensor target,
                          at::Tensor weight, at::Tensor kernel, at::Tensor maps) {
  const int B = (int)pred.size(0), C = (int)pred.size(1), H = (int)pred.size(2),
            W = (int)pred.size(3);
  const int64_t HW = (int64_t)H * W;
  const int R = (int)kernel.size(0) / 2;
  const float* g = kernel.data_ptr<float>();
  const bool par = HW >= kParallelPixels;
  const float* w = weight.numel() ? weight.data_ptr<float>() : nullptr;
  const float G = grad.item<float>();
  const double wsum = weight_sum(w, B, C, HW);
  auto out = at::empty_like(pred);
  // d loss / d (mu_x, e_xx, e_xy) of every channel of one image, [C][3][H][W]; then their
  // adjoint column blurs. Loops run over all C x H rows at once (few barriers).
  // Reused across calls and wholly written before read (see the forward's rows).
  static thread_local std::vector<float> d_buf, cols_buf;
  d_buf.resize((size_t)C * 3 * HW);
  cols_buf.resize((size_t)C * 3 * HW);
  float* const d = d_buf.data();
  float* const cols = cols_buf.data();
  const int PW = W + 2 * R;
  for (int b = 0; b < B; ++b) {
    const float* xb = pred.data_ptr<float>() + (size_t)b * C * HW;
    const float* yb = target.data_ptr<float>() + (size_t)b * C * HW;
    const float* mb = maps.data_ptr<float>() + (size_t)b * C * kMaps * HW;
    const float* wb = w ? w + (size_t)b * HW : nullptr;
    float* ob = out.data_ptr<float>() + (size_t)b * C * HW;
    // d loss / d S per pixel: one value without a mask, else per pixel (the same expression
    // either way), taken out of the loop below so that loop is plain float and vectorises.
    const float gs_all = (float)(-(double)G * 1.f / wsum);
#pragma omp parallel if (par)
    {
      std::vector<float> gsrow(wb ? W : 0);
#pragma omp for schedule(static)
      for (int cy = 0; cy < C * H; ++cy) {
        const int c = cy / H, y = cy % H;
        const float* mp = mb + (size_t)c * kMaps * HW;
        float* dc = d + (size_t)c * 3 * HW;
        const size_t r0 = (size_t)y * W;
        if (wb)
          for (int x = 0; x < W; ++x) gsrow[x] = (float)(-(double)G * wb[r0 + x] / wsum);
        if (wb)
          grad_moments_row<true>(mp, dc, gsrow.data(), gs_all, HW, r0, W);
        else
          grad_moments_row<false>(mp, dc, nullptr, gs_all, HW, r0, W);
      }
    }
    // Adjoint of the column blur: row j gathers the window rows p with reflect(p) == j, i.e.
    // p = j, and p = -j (1 <= j <= R), p = 2(H-1) - j (H-1-R <= j <= H-2).
#pragma omp parallel for schedule(static) if (par)
    for (int cj = 0; cj < C * H; ++cj) {
      const int c = cj / H, j = cj % H;
      // The taps of row j, in the order they are summed: padded rows p = j, -j, 2(H-1) - j
      // in turn, each receiving g[k] d[y] from every output row y = p - k.
      int ys[3 * kMaxTaps], nt = 0;
      float ws[3 * kMaxTaps];
      const int srcs[3] = {j, -j, 2 * (H - 1) - j};
      for (int s = 0; s < 3; ++s) {
        if (s == 1 && !(j >= 1 && j <= R)) continue;
        if (s == 2 && !(j >= H - 1 - R && j <= H - 2)) continue;
        for (int k = -R; k <= R; ++k) {
          const int y = srcs[s] - k;
          if (y < 0 || y >= H) continue;
          ys[nt] = y;
          ws[nt++] = g[k + R];
        }
      }
      for (int m = 0; m < 3; ++m) {
        const float* dm = d + ((size_t)c * 3 + m) * HW;
        const float* taps[3 * kMaxTaps];
        for (int t = 0; t < nt; ++t) taps[t] = dm + (size_t)ys[t] * W;
        taps_sum(cols + ((size_t)c * 3 + m) * HW + (size_t)j * W, W, taps, ws, nt);
      }
    }
    // Adjoint of the row blur (scatter into a padded row, fold the reflection), then
    // d loss / d x = A(d mu_x) + 2 x A(d e_xx) + y A(d e_xy).
#pragma omp parallel if (par)
    {
      std::vector<float> pad((size_t)PW), adj((size_t)3 * W);
#pragma omp for schedule(static)
      for (int cy = 0; cy < C * H; ++cy) {
        const int c = cy / H, y = cy % H;
        for (int m = 0; m < 3; ++m) {
          const float* src = cols + ((size_t)c * 3 + m) * HW + (size_t)y * W;
          // Padded entry p received g[k] src[p - k] for k = 0 .. 2R (those with 0 <= p - k < W),
          // summed in that order: all taps for p in [2R, W), fewer at the two ends.
          const int lo = std::min(2 * R, W), hi = std::max(W, lo);
          if (hi > lo) {
            const float* taps[kMaxTaps];
            for (int k = 0; k <= 2 * R; ++k) taps[k] = src + lo - k;
            taps_sum(pad.data() + lo, hi - lo, taps, g, 2 * R + 1);
          }
          for (int p = 0; p < PW; ++p) {
            if (p >= lo && p < hi) continue;
            float a = 0.f;  // taps k with 0 <= p - k < W, ascending
            for (int k = std::max(0, p - W + 1), k1 = std::min(2 * R, p); k <= k1; ++k)
              a = __builtin_fmaf(g[k], src[p - k], a);
            pad[p] = a;
          }
          float* o = adj.data() + (size_t)m * W;
          for (int x = 0; x < W; ++x) o[x] = pad[x + R];
          for (int i = 0; i < R; ++i) o[reflect(i - R, W)] += pad[i];            // left ring
          for (int i = W + R; i < PW; ++i) o[reflect(i - R, W)] += pad[i];       // right ring
        }
        const size_t off = (size_t)c * HW + (size_t)y * W;
        const float* xr = xb + off;
        const float* yr = yb + off;
        float* orow = ob + off;
        for (int x = 0; x < W; ++x)
          orow[x] = adj[x] + 2.f * xr[x] * adj[W + x] + yr[x] * adj[2 * W + x];
      }
    }
  }
  return out;
}

TORCH_LIBRARY(TORCH_EXTENSION_NAME, m) {
  m.def("dssim_forward", &dssim_forward);
  m.def("dssim_backward", &dssim_backward);
}
