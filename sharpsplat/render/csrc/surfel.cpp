// 2DGS surfel rasterizer for the 'cpu' backend: forward and backward of the compositing of
// image-space surfel geometry (sharpsplat/render/surfel.py: surfel_geometry, whose formulas
// this file evaluates per pixel, and whose gradients PyTorch autograd carries on to the means,
// rotations and scales).
//
// Per pixel and surfel (d = ((x - cx) / fx, (y - cy) / fy, 1)):
//   lambda = c.n / d.n;  u = lambda d.U - c.U;  v = lambda d.V - c.V
//   rho3 = u^2 + v^2 (inf if |d.n| <= eps or lambda <= 0);  rho2 = 2 |pixel - mu|^2
//   alpha = min(alpha_max, o exp(-min(rho3, rho2) / 2)), skipped below 1/255
//   z = lambda (rho3 <= rho2) or c_z
// Features are composited front to back in the centres' depth order (stable), stopping before
// transmittance would fall below T_MIN; outputs the features, alpha, expected depth and the
// median depth (the z where transmittance first falls to 0.5 or below), and sum(w z^2) (with
// alpha and sum(w z) it gives the depth distortion sum_ij w_i w_j (z_i - z_j)^2 / 2).
//
// Tiles run in parallel; within a tile each surfel visits the pixels of its box (surfel-major,
// front to back in the forward, back to front in the backward). The backward accumulates into
// per-thread buffers (static round-robin tiles) summed in thread order, so gradients are
// bitwise reproducible for a thread count.

#include <torch/extension.h>
#include <omp.h>

#include <algorithm>
#include <cstring>
#include <cmath>
#include <numeric>
#include <vector>

namespace {

constexpr int TILE = 16;
constexpr int GD = 15;  // geometry columns: n(3) U(3) V(3) cn cU cV mu(2) cz
constexpr float ALPHA_MIN = 1.f / 255.f;
constexpr float T_MIN = 1e-4f;
constexpr float PARALLEL_EPS = 1e-10f;
constexpr float MEDIAN_T = 0.5f;

struct Bins {
  std::vector<int32_t> order;    // [V] surfel id at each depth-sorted position
  std::vector<int32_t> offsets;  // [n_tiles + 1]
  std::vector<int32_t> ids;      // depth-sorted positions per tile
};

// Surfels with a non-empty tile rectangle, sorted by centre depth (stable), binned per tile.
Bins bin(const float* geom, const int32_t* rect, int64_t N, int tiles_x, int tiles_y) {
  Bins b;
  for (int64_t i = 0; i < N; ++i)
    if (rect[4 * i + 1] > rect[4 * i] && rect[4 * i + 3] > rect[4 * i + 2]) b.order.push_back((int32_t)i);
  // Stable LSD radix sort on the depth's float bits (monotone: every binned depth is > near > 0),
  // the order std::stable_sort by depth gives, in O(n).
  {
    const size_t n = b.order.size();
    std::vector<uint32_t> key(n), key2(n);
    std::vector<int32_t> ids2(n);
    for (size_t k = 0; k < n; ++k) std::memcpy(&key[k], &geom[(size_t)b.order[k] * GD + 14], 4);
    for (int shift = 0; shift < 32; shift += 11) {
      std::vector<size_t> cnt(2049, 0);
      for (size_t k = 0; k < n; ++k) ++cnt[((key[k] >> shift) & 2047u) + 1];
      for (int v = 0; v < 2048; ++v) cnt[v + 1] += cnt[v];
      for (size_t k = 0; k < n; ++k) {
        const size_t dst = cnt[(key[k] >> shift) & 2047u]++;
        key2[dst] = key[k];
        ids2[dst] = b.order[k];
      }
      key.swap(key2);
      b.order.swap(ids2);
    }
  }
  const int n_tiles = tiles_x * tiles_y;
  std::vector<int64_t> count(n_tiles + 1, 0);
  for (int32_t i : b.order) {
    const int32_t* r = rect + 4 * i;
    for (int ty = r[2]; ty < r[3]; ++ty)
      for (int tx = r[0]; tx < r[1]; ++tx) ++count[ty * tiles_x + tx + 1];
  }
  for (int t = 0; t < n_tiles; ++t) count[t + 1] += count[t];
  TORCH_CHECK(count[n_tiles] < INT32_MAX, "too many tile-surfel intersections");
  b.offsets.assign(count.begin(), count.end());
  b.ids.resize(count[n_tiles]);
  std::vector<int64_t> cur(count.begin(), count.end() - 1);
  for (size_t s = 0; s < b.order.size(); ++s) {
    const int32_t* r = rect + 4 * b.order[s];
    for (int ty = r[2]; ty < r[3]; ++ty)
      for (int tx = r[0]; tx < r[1]; ++tx) b.ids[cur[ty * tiles_x + tx]++] = (int32_t)s;
  }
  return b;
}

// One surfel at one pixel: alpha before the cap test (pre), the capped alpha, depth, and
// what the backward needs to route gradients.
struct Eval {
  float alpha, z;
  bool use3, capped;
  float lam, dn, dU, dV, u, v, ex, ey, G;
};

// thr = 2 ln(255 o): alpha >= 1/255 exactly when rho <= thr, so larger rho skips the exp
// (alpha is then set below ALPHA_MIN, as the exp would have made it).
inline Eval eval_at(const float* g, float o, float thr, float px, float py, float dx, float dy, float amax) {
  Eval e;
  e.dn = dx * g[0] + dy * g[1] + g[2];
  e.dU = dx * g[3] + dy * g[4] + g[5];
  e.dV = dx * g[6] + dy * g[7] + g[8];
  bool hit = std::fabs(e.dn) > PARALLEL_EPS;
  e.lam = g[9] / (hit ? e.dn : 1.f);
  hit = hit && e.lam > 0.f;
  e.u = e.lam * e.dU - g[10];
  e.v = e.lam * e.dV - g[11];
  const float rho3 = hit ? e.u * e.u + e.v * e.v : INFINITY;
  e.ex = px - g[12];
  e.ey = py - g[13];
  const float rho2 = 2.f * (e.ex * e.ex + e.ey * e.ey);
  e.use3 = rho3 <= rho2;
  const float rho = e.use3 ? rho3 : rho2;
  e.z = e.use3 ? e.lam : g[14];
  if (!(rho <= thr + 1e-3f)) {  // margin: the exp decides near the threshold, as in the reference
    e.G = 0.f;
    e.capped = false;
    e.alpha = 0.f;
    return e;
  }
  e.G = std::exp(-0.5f * rho);
  const float a = o * e.G;
  e.capped = a > amax;
  e.alpha = e.capped ? amax : a;
  return e;
}

// One packed row per surfel of a tile: geometry, opacity, 1/255 threshold, pixel box.
constexpr int ROW = GD + 6;

inline void pack_row(float* row, int32_t i, const float* gp, const float* op, const float* bx) {
  std::copy(gp + (size_t)i * GD, gp + (size_t)(i + 1) * GD, row);
  row[GD] = op[i];
  row[GD + 1] = 2.f * std::log(255.f * op[i]);
  std::copy(bx + (size_t)i * 4, bx + (size_t)i * 4 + 4, row + GD + 2);
}

// The tile pixels [c0, c1) x [r0, r1) whose centres lie in the surfel's box (outside it its
// alpha is below 1/255), clipped to the tile [x0, xe) x [y0, ye).
inline void box_span(const float* row, int x0, int xe, int y0, int ye, int& c0, int& c1, int& r0, int& r1) {
  // pixel centre x + 0.5 in [bx0, bx1]  <=>  x in [ceil(bx0 - 0.5), floor(bx1 - 0.5)]
  c0 = std::max(x0, (int)std::ceil(std::max(row[GD + 2] - 0.5f, -1e9f)));
  c1 = std::min(xe, (int)std::floor(std::min(row[GD + 3] - 0.5f, 1e9f)) + 1);
  r0 = std::max(y0, (int)std::ceil(std::max(row[GD + 4] - 0.5f, -1e9f)));
  r1 = std::min(ye, (int)std::floor(std::min(row[GD + 5] - 0.5f, 1e9f)) + 1);
}


}  // namespace

// -> feats [H, W, F], alpha [H, W], depth [H, W] expected, median [H, W], zz [H, W] = sum(w z^2),
// last [H, W] int32
// (list entries processed per pixel), tfinal [H, W], offsets, ids, order (for the backward).
std::vector<torch::Tensor> surfel_forward(torch::Tensor geom, torch::Tensor feats, torch::Tensor opac,
                                          torch::Tensor rect, torch::Tensor box, double fx, double fy, double cx, double cy,
                                          int64_t width, int64_t height, double alpha_max) {
  const int64_t N = geom.size(0);
  const int F = (int)feats.size(1);
  const int W = (int)width, H = (int)height;
  const int tiles_x = (W + TILE - 1) / TILE, tiles_y = (H + TILE - 1) / TILE;
  const float* gp = geom.data_ptr<float>();
  const float* fp = feats.data_ptr<float>();
  const float* op = opac.data_ptr<float>();
  const float* bx = box.data_ptr<float>();
  Bins b = bin(gp, rect.data_ptr<int32_t>(), N, tiles_x, tiles_y);
  auto f32 = torch::TensorOptions().dtype(torch::kFloat32);
  auto i32 = torch::TensorOptions().dtype(torch::kInt32);
  auto out = torch::zeros({H, W, F}, f32);
  auto alpha = torch::zeros({H, W}, f32);
  auto depth = torch::zeros({H, W}, f32);
  auto median = torch::zeros({H, W}, f32);
  auto zz = torch::zeros({H, W}, f32);
  auto last = torch::zeros({H, W}, i32);
  auto tfinal = torch::ones({H, W}, f32);
  float *oo = out.data_ptr<float>(), *oa = alpha.data_ptr<float>(), *od = depth.data_ptr<float>();
  float *om = median.data_ptr<float>(), *ot = tfinal.data_ptr<float>(), *oq = zz.data_ptr<float>();
  int32_t* ol = last.data_ptr<int32_t>();
  const float ifx = 1.f / (float)fx, ify = 1.f / (float)fy, fcx = (float)cx, fcy = (float)cy;
  const float amax = (float)alpha_max;
#pragma omp parallel for schedule(dynamic, 1)
  for (int tile = 0; tile < tiles_x * tiles_y; ++tile) {
    const int x0 = (tile % tiles_x) * TILE, y0 = (tile / tiles_x) * TILE;
    const int start = b.offsets[tile], n = b.offsets[tile + 1] - start;
    // The tile's surfels, contiguous: geometry, opacity, threshold, pixel box (rows of ROW).
    std::vector<float> tg((size_t)n * ROW);
    for (int k = 0; k < n; ++k) pack_row(tg.data() + (size_t)k * ROW, b.order[b.ids[start + k]], gp, op, bx);
    // Surfel-major over the tile (each surfel visits only the pixels of its box, in depth
    // order for every pixel); per-pixel state for the tile's TILE x TILE pixels.
    const int xe = std::min(x0 + TILE, W), ye = std::min(y0 + TILE, H);
    const int np = TILE * TILE;
    std::vector<float> acc((size_t)np * F, 0.f), T(np, 1.f), Z(np, 0.f), Q(np, 0.f), med(np, 0.f);
    std::vector<int32_t> lst(np, 0);
    std::vector<char> alive(np, 0), have_med(np, 0);
    int n_alive = 0;
    for (int y = y0; y < ye; ++y)
      for (int x = x0; x < xe; ++x) alive[(y - y0) * TILE + (x - x0)] = 1, ++n_alive;
    for (int k = 0; k < n && n_alive > 0; ++k) {
      const float* tk = tg.data() + (size_t)k * ROW;
      int c0, c1, r0, r1;
      box_span(tk, x0, xe, y0, ye, c0, c1, r0, r1);
      if (c0 >= c1 || r0 >= r1) continue;
      const int32_t i = b.order[b.ids[start + k]];
      const float* f = fp + (size_t)i * F;
      for (int y = r0; y < r1; ++y) {
        const float py = (float)y + 0.5f, dy = (py - fcy) * ify;
        for (int x = c0; x < c1; ++x) {
          const int p = (y - y0) * TILE + (x - x0);
          if (!alive[p]) continue;
          const float px = (float)x + 0.5f, dx = (px - fcx) * ifx;
          const Eval e = eval_at(tk, tk[GD], tk[GD + 1], px, py, dx, dy, amax);
          if (e.alpha < ALPHA_MIN) continue;
          const float testT = T[p] * (1.f - e.alpha);
          if (testT < T_MIN) {  // this pixel is done: nothing behind reaches it
            alive[p] = 0;
            --n_alive;
            continue;
          }
          const float w = e.alpha * T[p];
          float* a = acc.data() + (size_t)p * F;
          for (int c = 0; c < F; ++c) a[c] += w * f[c];
          Z[p] += w * e.z;
          Q[p] += w * e.z * e.z;
          T[p] = testT;
          lst[p] = k + 1;
          if (!have_med[p] && testT <= MEDIAN_T) {
            med[p] = e.z;
            have_med[p] = 1;
          }
        }
      }
    }
    for (int y = y0; y < ye; ++y)
      for (int x = x0; x < xe; ++x) {
        const int p = (y - y0) * TILE + (x - x0);
        const int64_t pix = (int64_t)y * W + x;
        for (int c = 0; c < F; ++c) oo[pix * F + c] = acc[(size_t)p * F + c];
        const float A = 1.f - T[p];
        oa[pix] = A;
        od[pix] = A > 0.f ? Z[p] / A : 0.f;
        om[pix] = med[p];
        oq[pix] = Q[p];
        ol[pix] = lst[p];
        ot[pix] = T[p];
      }
  }
  auto vec = [&](const std::vector<int32_t>& v) {
    return torch::from_blob((void*)v.data(), {(int64_t)v.size()}, i32).clone();
  };
  return {out, alpha, depth, median, zz, last, tfinal, vec(b.offsets), vec(b.ids), vec(b.order)};
}

// -> v_geom [N, GD], v_feats [N, F], v_opac [N], given the output gradients v_feats_img
// [H, W, F], v_alpha [H, W], v_depth [H, W] (each may be empty: zeros).
std::vector<torch::Tensor> surfel_backward(torch::Tensor geom, torch::Tensor feats, torch::Tensor opac,
                                           torch::Tensor box, double fx, double fy, double cx, double cy, int64_t width,
                                           int64_t height, double alpha_max, torch::Tensor offsets,
                                           torch::Tensor ids, torch::Tensor order, torch::Tensor last,
                                           torch::Tensor tfinal, torch::Tensor depth_out,
                                           torch::Tensor v_img, torch::Tensor v_alpha, torch::Tensor v_depth,
                                           torch::Tensor v_zz) {
  const int64_t N = geom.size(0);
  const int F = (int)feats.size(1);
  const int W = (int)width, H = (int)height;
  const int tiles_x = (W + TILE - 1) / TILE, tiles_y = (H + TILE - 1) / TILE;
  const int64_t V = order.numel();
  const int NG = GD + F + 1;  // per-surfel slots: geometry, features, opacity
  const float* gp = geom.data_ptr<float>();
  const float* fp = feats.data_ptr<float>();
  const float* op = opac.data_ptr<float>();
  const float* bx = box.data_ptr<float>();
  const int32_t* offs = offsets.data_ptr<int32_t>();
  const int32_t* pid = ids.data_ptr<int32_t>();
  const int32_t* pord = order.data_ptr<int32_t>();
  const int32_t* plast = last.data_ptr<int32_t>();
  const float* pT = tfinal.data_ptr<float>();
  const float* pD = depth_out.data_ptr<float>();
  const float* gimg = v_img.numel() ? v_img.data_ptr<float>() : nullptr;
  const float* ga = v_alpha.numel() ? v_alpha.data_ptr<float>() : nullptr;
  const float* gd = v_depth.numel() ? v_depth.data_ptr<float>() : nullptr;
  const float* gq = v_zz.numel() ? v_zz.data_ptr<float>() : nullptr;
  const float ifx = 1.f / (float)fx, ify = 1.f / (float)fy, fcx = (float)cx, fcy = (float)cy;
  const float amax = (float)alpha_max;
  const int nt = omp_get_max_threads();
  std::vector<float> buf((size_t)nt * V * NG, 0.f);
  int team = nt;
#pragma omp parallel num_threads(nt)
  {
#pragma omp single nowait
    team = omp_get_num_threads();
    float* mine = buf.data() + (size_t)omp_get_thread_num() * V * NG;
    const int np = TILE * TILE;
    // per tile: the packed surfels (as the forward) and, per pixel, the output gradients and
    // the back-to-front state (T after the current surfel, features composited behind it)
    std::vector<float> tg, gC((size_t)np * F), B((size_t)np * F), T(np), Bz(np), Ba(np), Bq(np), gZ(np), gA(np),
        gQ(np);
    std::vector<int32_t> nl(np);
#pragma omp for schedule(static, 1)
    for (int tile = 0; tile < tiles_x * tiles_y; ++tile) {
      const int x0 = (tile % tiles_x) * TILE, y0 = (tile / tiles_x) * TILE;
      const int xe = std::min(x0 + TILE, W), ye = std::min(y0 + TILE, H);
      const int start = offs[tile];
      int n_max = 0;  // entries any pixel of the tile used
      for (int y = y0; y < ye; ++y)
        for (int x = x0; x < xe; ++x) {
          const int p = (y - y0) * TILE + (x - x0);
          const int64_t pix = (int64_t)y * W + x;
          nl[p] = plast[pix];
          n_max = std::max(n_max, nl[p]);
          for (int c = 0; c < F; ++c) {
            gC[(size_t)p * F + c] = gimg ? gimg[pix * F + c] : 0.f;
            B[(size_t)p * F + c] = 0.f;
          }
          // depth = Z / A: dL/dZ = gD / A; alpha's own gradient gets -gD depth / A
          const float A = 1.f - pT[pix], gD = gd ? gd[pix] : 0.f;
          gZ[p] = A > 0.f ? gD / A : 0.f;
          gA[p] = (ga ? ga[pix] : 0.f) - (A > 0.f ? gD * pD[pix] / A : 0.f);
          T[p] = pT[pix];
          gQ[p] = gq ? gq[pix] : 0.f;
          Bz[p] = Ba[p] = Bq[p] = 0.f;
        }
      if (n_max == 0) continue;
      tg.resize((size_t)n_max * ROW);
      for (int k = 0; k < n_max; ++k) pack_row(tg.data() + (size_t)k * ROW, pord[pid[start + k]], gp, op, bx);
      for (int k = n_max - 1; k >= 0; --k) {  // back to front, surfel-major
        const float* tk = tg.data() + (size_t)k * ROW;
        int c0, c1, r0, r1;
        box_span(tk, x0, xe, y0, ye, c0, c1, r0, r1);
        if (c0 >= c1 || r0 >= r1) continue;
        const int32_t s = pid[start + k];
        const float* f = fp + (size_t)pord[s] * F;
        float* acc = mine + (size_t)s * NG;
        for (int y = r0; y < r1; ++y) {
          const float py = (float)y + 0.5f, dy = (py - fcy) * ify;
          for (int x = c0; x < c1; ++x) {
            const int p = (y - y0) * TILE + (x - x0);
            if (k >= nl[p]) continue;  // behind this pixel's last contribution
            const float px = (float)x + 0.5f, dx = (px - fcx) * ifx;
            const Eval e = eval_at(tk, tk[GD], tk[GD + 1], px, py, dx, dy, amax);
            if (e.alpha < ALPHA_MIN) continue;
            const float om = 1.f - e.alpha;
            T[p] /= om;  // transmittance before this surfel
            const float Tp = T[p], w = e.alpha * Tp;
            float* Bp = B.data() + (size_t)p * F;
            const float* gCp = gC.data() + (size_t)p * F;
            float g_alpha = 0.f;
            for (int c = 0; c < F; ++c) {
              g_alpha += gCp[c] * Tp * (f[c] - Bp[c]);
              acc[GD + c] += gCp[c] * w;
              Bp[c] = e.alpha * f[c] + om * Bp[c];
            }
            const float z2 = e.z * e.z;
            g_alpha += gZ[p] * Tp * (e.z - Bz[p]) + gA[p] * Tp * (1.f - Ba[p]) + gQ[p] * Tp * (z2 - Bq[p]);
            const float g_z = gZ[p] * w + gQ[p] * w * 2.f * e.z;
            Bz[p] = e.alpha * e.z + om * Bz[p];
            Bq[p] = e.alpha * z2 + om * Bq[p];
            Ba[p] = e.alpha + om * Ba[p];
            // alpha = min(amax, o G), G = exp(-rho / 2)
            float g_rho = 0.f;
            if (!e.capped) {
              acc[GD + F] += g_alpha * e.G;
              g_rho = -0.5f * g_alpha * e.alpha;
            }
            if (e.use3) {
              const float g_u = g_rho * 2.f * e.u, g_v = g_rho * 2.f * e.v;
              const float g_lam = g_u * e.dU + g_v * e.dV + g_z;
              const float g_dU = g_u * e.lam, g_dV = g_v * e.lam;
              const float g_dn = -g_lam * e.lam / e.dn;
              acc[0] += g_dn * dx;
              acc[1] += g_dn * dy;
              acc[2] += g_dn;
              acc[3] += g_dU * dx;
              acc[4] += g_dU * dy;
              acc[5] += g_dU;
              acc[6] += g_dV * dx;
              acc[7] += g_dV * dy;
              acc[8] += g_dV;
              acc[9] += g_lam / e.dn;
              acc[10] -= g_u;
              acc[11] -= g_v;
            } else {
              acc[12] -= g_rho * 4.f * e.ex;
              acc[13] -= g_rho * 4.f * e.ey;
              acc[14] += g_z;
            }
          }
        }
      }
    }
  }
  auto f32 = torch::TensorOptions().dtype(torch::kFloat32);
  auto v_geom = torch::zeros({N, GD}, f32);
  auto v_feats = torch::zeros({N, F}, f32);
  auto v_opac = torch::zeros({N}, f32);
  float *og = v_geom.data_ptr<float>(), *of = v_feats.data_ptr<float>(), *oo = v_opac.data_ptr<float>();
  for (int64_t s = 0; s < V; ++s) {
    const int64_t i = pord[s];
    for (int t = 0; t < team; ++t) {
      const float* b = buf.data() + ((size_t)t * V + s) * NG;
      for (int c = 0; c < GD; ++c) og[i * GD + c] += b[c];
      for (int c = 0; c < F; ++c) of[i * F + c] += b[GD + c];
      oo[i] += b[GD + F];
    }
  }
  return {v_geom, v_feats, v_opac};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("surfel_forward", &surfel_forward, "2DGS surfel compositing, forward");
  m.def("surfel_backward", &surfel_backward, "2DGS surfel compositing, backward");
}
