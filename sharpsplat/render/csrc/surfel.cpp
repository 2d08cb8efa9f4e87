// 2DGS surfel rasterizer for the 'cpu' backend: forward and backward of the compositing of
// image-space surfel geometry (sharpsplat/render/surfel.py: surfel_geometry, whose formulas
// this file evaluates per pixel), and of the setup that computes that geometry and each
// surfel's footprint from its mean, rotation and scales (at the end of the file).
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
// front to back in the forward, back to front in the backward), LANES pixels of a tile row at
// a time (one native vector, simd.h; pixels outside the box or the image are masked off). The
// backward accumulates per surfel and tile in vectors, sums them horizontally once, into
// per-thread buffers (static round-robin tiles) summed in thread order, so gradients are
// bitwise reproducible for a thread count.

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
#include <cstring>
#include <cmath>
#include <numeric>
#include <vector>

#define SHARPSPLAT_SIMD 1  // native vectors (GCC/Clang vector extensions) for the pixel loops
#include "simd.h"
#include "quat.h"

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

constexpr int SEGS = TILE / LANES;  // vectors per tile row
constexpr int MAXSEG = TILE * SEGS;
constexpr int FMAX = 16;  // feature channels composited at most (colour + normal = 6 here)

// One surfel at a segment of LANES pixels of one row: the capped alpha, depth, and what the
// backward needs to route gradients; masks are -1 / 0 lanes.
struct Eval {
  vf alpha, z, lam, dn, dU, dV, u, v, ex, G;
  vi use3, capped;
};

// thr = 2 ln(255 o): alpha >= 1/255 exactly when rho <= thr, so larger rho gets G = 0 (alpha
// below ALPHA_MIN, as the exp would have made it). px, dx per lane; py, dy the row's.
inline Eval eval_at(const float* g, float o, float thr, vf px, float py, vf dx, float dy, float amax) {
  Eval e;
  e.dn = dx * g[0] + dy * g[1] + g[2];
  e.dU = dx * g[3] + dy * g[4] + g[5];
  e.dV = dx * g[6] + dy * g[7] + g[8];
  vi hit = vabs(e.dn) > PARALLEL_EPS;
  e.lam = g[9] / sel(hit, e.dn, splat(1.f));
  hit = hit & (e.lam > 0.f);
  e.u = e.lam * e.dU - g[10];
  e.v = e.lam * e.dV - g[11];
  const vf rho3 = sel(hit, e.u * e.u + e.v * e.v, splat(INFINITY));
  e.ex = px - g[12];
  const float ey = py - g[13];
  const vf rho2 = 2.f * (e.ex * e.ex + ey * ey);
  e.use3 = rho3 <= rho2;
  const vf rho = sel(e.use3, rho3, rho2);
  e.z = sel(e.use3, e.lam, splat(g[14]));
  const vi in = rho <= thr + 1e-3f;  // margin: the exp decides near the threshold, as in the reference
  e.G = sel(in, vexp(-0.5f * rho), splat(0.f));
  const vf a = o * e.G;
  e.capped = in & (a > amax);
  e.alpha = sel(e.capped, splat(amax), a);
  return e;
}

// Pixel columns of the tile's segments: centres, camera-ray x, column index, inside the image.
struct Columns {
  vf px[SEGS], dx[SEGS];
  vi xi[SEGS], inside[SEGS];
  Columns(int x0, int W, float fcx, float ifx) {
    for (int q = 0; q < SEGS; ++q)
      for (int l = 0; l < LANES; ++l) {
        const int x = x0 + q * LANES + l;
        px[q][l] = (float)x + 0.5f;
        dx[q][l] = (px[q][l] - fcx) * ifx;
        xi[q][l] = x;
        inside[q][l] = x < W ? -1 : 0;
      }
  }
  // lanes of segment q with a column in [c0, c1)
  vi span(int q, int c0, int c1) const { return (xi[q] >= c0) & (xi[q] < c1); }
};

// One packed row per surfel of a tile: geometry, opacity, 1/255 threshold, pixel box.
constexpr int ROW = GD + 6;

inline void pack_row(float* row, int32_t i, const float* gp, const float* op, const float* bx) {
  std::copy(gp + (size_t)i * GD, gp + (size_t)(i + 1) * GD, row);
  row[GD] = op[i];
  row[GD + 1] = 2.f * std::log(255.f * op[i]);
  std::copy(bx + (size_t)i * 4, bx + (size_t)i * 4 + 4, row + GD + 2);
}

// Surfel i's inputs, ahead of pack_row and the feature reads: a tile's list visits them in
// random order (a cache miss each), so the loops fetch the entry eight places ahead.
inline void prefetch_inputs(int32_t i, const float* gp, const float* op, const float* bx, const float* fp, int F) {
  __builtin_prefetch(gp + (size_t)i * GD);
  __builtin_prefetch(gp + (size_t)i * GD + GD - 1);  // 60 bytes: can span two lines
  __builtin_prefetch(op + i);
  __builtin_prefetch(bx + (size_t)i * 4);
  __builtin_prefetch(fp + (size_t)i * F);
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
std::vector<at::Tensor> surfel_forward(at::Tensor geom, at::Tensor feats, at::Tensor opac,
                                       at::Tensor rect, at::Tensor box, double fx, double fy, double cx, double cy,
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
  auto f32 = at::TensorOptions().dtype(at::kFloat);
  auto i32 = at::TensorOptions().dtype(at::kInt);
  auto out = at::zeros({H, W, F}, f32);
  auto alpha = at::zeros({H, W}, f32);
  auto depth = at::zeros({H, W}, f32);
  auto median = at::zeros({H, W}, f32);
  auto zz = at::zeros({H, W}, f32);
  auto last = at::zeros({H, W}, i32);
  auto tfinal = at::ones({H, W}, f32);
  float *oo = out.data_ptr<float>(), *oa = alpha.data_ptr<float>(), *od = depth.data_ptr<float>();
  float *om = median.data_ptr<float>(), *ot = tfinal.data_ptr<float>(), *oq = zz.data_ptr<float>();
  int32_t* ol = last.data_ptr<int32_t>();
  const float ifx = 1.f / (float)fx, ify = 1.f / (float)fy, fcx = (float)cx, fcy = (float)cy;
  const float amax = (float)alpha_max;
  TORCH_CHECK(F <= FMAX, "at most ", FMAX, " surfel feature channels, got ", F);
#pragma omp parallel num_threads(at::get_num_threads())
  {
    std::vector<float> tg;
#pragma omp for schedule(dynamic, 1)
    for (int tile = 0; tile < tiles_x * tiles_y; ++tile) {
      const int x0 = (tile % tiles_x) * TILE, y0 = (tile / tiles_x) * TILE;
      const int start = b.offsets[tile], n = b.offsets[tile + 1] - start;
      // The tile's surfels, contiguous: geometry, opacity, threshold, pixel box (rows of ROW).
      tg.resize((size_t)n * ROW);
      for (int k = 0; k < n; ++k) {
        if (k + 8 < n) prefetch_inputs(b.order[b.ids[start + k + 8]], gp, op, bx, fp, F);
        pack_row(tg.data() + (size_t)k * ROW, b.order[b.ids[start + k]], gp, op, bx);
      }
      const int xe = std::min(x0 + TILE, W), ye = std::min(y0 + TILE, H), rows = ye - y0;
      const Columns col(x0, W, fcx, ifx);
      // Per segment (row (s / SEGS), columns of segment s % SEGS): the compositing state.
      vf T[MAXSEG], Z[MAXSEG], Q[MAXSEG], med[MAXSEG], acc[MAXSEG * FMAX];
      vi lst[MAXSEG], alive[MAXSEG], have_med[MAXSEG];
      bool seg_alive[MAXSEG];
      int n_alive = 0;
      for (int sg = 0; sg < rows * SEGS; ++sg) {
        T[sg] = splat(1.f);
        Z[sg] = Q[sg] = med[sg] = splat(0.f);
        for (int c = 0; c < F; ++c) acc[sg * FMAX + c] = splat(0.f);
        lst[sg] = have_med[sg] = splati(0);
        alive[sg] = col.inside[sg % SEGS];
        seg_alive[sg] = any(alive[sg]);
        n_alive += seg_alive[sg];
      }
      // Surfel-major over the tile: each surfel visits only the segments of its box, in depth
      // order for every pixel.
      for (int k = 0; k < n && n_alive > 0; ++k) {
        const float* tk = tg.data() + (size_t)k * ROW;
        int c0, c1, r0, r1;
        box_span(tk, x0, xe, y0, ye, c0, c1, r0, r1);
        if (c0 >= c1 || r0 >= r1) continue;
        const float* f = fp + (size_t)b.order[b.ids[start + k]] * F;
        const int q0 = (c0 - x0) / LANES, q1 = (c1 - 1 - x0) / LANES;
        for (int y = r0; y < r1; ++y) {
          const float py = (float)y + 0.5f, dy = (py - fcy) * ify;
          for (int q = q0; q <= q1; ++q) {
            const int sg = (y - y0) * SEGS + q;
            if (!seg_alive[sg]) continue;
            const Eval e = eval_at(tk, tk[GD], tk[GD + 1], col.px[q], py, col.dx[q], dy, amax);
            const vi valid = alive[sg] & col.span(q, c0, c1) & (e.alpha >= ALPHA_MIN);
            if (!any(valid)) continue;
            const vf testT = T[sg] * (1.f - e.alpha);
            const vi stop = valid & (testT < T_MIN);  // these pixels are done: nothing behind reaches them
            const vi contrib = valid & ~stop;
            const vf w = sel(contrib, e.alpha * T[sg], splat(0.f));
            const vf z = sel(contrib, e.z, splat(0.f));  // 0 where w is (never 0 * a huge z)
            for (int c = 0; c < F; ++c) acc[sg * FMAX + c] += w * f[c];
            Z[sg] += w * z;
            Q[sg] += w * z * z;
            T[sg] = sel(contrib, testT, T[sg]);
            lst[sg] = sel(contrib, splati(k + 1), lst[sg]);
            const vi first_med = contrib & ~have_med[sg] & (testT <= MEDIAN_T);
            med[sg] = sel(first_med, e.z, med[sg]);
            have_med[sg] |= first_med;
            if (any(stop)) {
              alive[sg] &= ~stop;
              if (!any(alive[sg])) {
                seg_alive[sg] = false;
                --n_alive;
              }
            }
          }
        }
      }
      for (int sg = 0; sg < rows * SEGS; ++sg) {
        const int y = y0 + sg / SEGS, xs = x0 + (sg % SEGS) * LANES;
        for (int l = 0; l < LANES && xs + l < xe; ++l) {
          const int64_t pix = (int64_t)y * W + xs + l;
          for (int c = 0; c < F; ++c) oo[pix * F + c] = acc[sg * FMAX + c][l];
          const float A = 1.f - T[sg][l];
          oa[pix] = A;
          od[pix] = A > 0.f ? Z[sg][l] / A : 0.f;
          om[pix] = med[sg][l];
          oq[pix] = Q[sg][l];
          ol[pix] = lst[sg][l];
          ot[pix] = T[sg][l];
        }
      }
    }
  }
  auto vec = [&](const std::vector<int32_t>& v) {
    return at::from_blob((void*)v.data(), {(int64_t)v.size()}, i32).clone();
  };
  return {out, alpha, depth, median, zz, last, tfinal, vec(b.offsets), vec(b.ids), vec(b.order)};
}

// -> v_geom [N, GD], v_feats [N, F], v_opac [N], given the output gradients v_feats_img
// [H, W, F], v_alpha [H, W], v_depth [H, W] (each may be empty: zeros).
std::vector<at::Tensor> surfel_backward(at::Tensor geom, at::Tensor feats, at::Tensor opac,
                                        at::Tensor box, double fx, double fy, double cx, double cy, int64_t width,
                                        int64_t height, double alpha_max, at::Tensor offsets,
                                        at::Tensor ids, at::Tensor order, at::Tensor last,
                                        at::Tensor tfinal, at::Tensor depth_out,
                                        at::Tensor v_img, at::Tensor v_alpha, at::Tensor v_depth,
                                        at::Tensor v_zz) {
  const int64_t N = geom.size(0);
  const int F = (int)feats.size(1);
  const int W = (int)width, H = (int)height;
  const int tiles_x = (W + TILE - 1) / TILE, tiles_y = (H + TILE - 1) / TILE;
  const int64_t V = order.numel();
  TORCH_CHECK(F <= FMAX, "at most ", FMAX, " surfel feature channels, got ", F);
  const int NG = GD + 1 + F;  // per-surfel slots: geometry, opacity, features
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
  const int nt = at::get_num_threads();  // torch's count, as rasterizer_impl.h's backward
  // Per-thread accumulators, reused across calls (fresh pages cost more than zeroing; the
  // parallel region uses the pointer, thread_local belongs to the calling thread).
  static thread_local std::vector<float> buf_store;
  buf_store.resize((size_t)nt * V * NG);
  float* bufp = buf_store.data();
  int team = nt;
#pragma omp parallel num_threads(nt)
  {
#pragma omp single nowait
    team = omp_get_num_threads();
    float* mine = bufp + (size_t)omp_get_thread_num() * V * NG;
    std::fill(mine, mine + (size_t)V * NG, 0.f);
    std::vector<float> tg;
#pragma omp for schedule(static, 1)
    for (int tile = 0; tile < tiles_x * tiles_y; ++tile) {
      const int x0 = (tile % tiles_x) * TILE, y0 = (tile / tiles_x) * TILE;
      const int xe = std::min(x0 + TILE, W), ye = std::min(y0 + TILE, H), rows = ye - y0;
      const int start = offs[tile];
      const Columns col(x0, W, fcx, ifx);
      // per segment: the output gradients and the back-to-front state (T after the current
      // surfel, features / depth / alpha composited behind it)
      vf gC[MAXSEG * FMAX], B[MAXSEG * FMAX], T[MAXSEG], Bz[MAXSEG], Ba[MAXSEG], Bq[MAXSEG], gZ[MAXSEG],
          gA[MAXSEG], gQ[MAXSEG];
      vi nl[MAXSEG];
      int n_max = 0;  // entries any pixel of the tile used
      for (int sg = 0; sg < rows * SEGS; ++sg) {
        const int y = y0 + sg / SEGS, xs = x0 + (sg % SEGS) * LANES;
        for (int l = 0; l < LANES; ++l) {
          const int x = xs + l;
          for (int c = 0; c < F; ++c) B[sg * FMAX + c][l] = 0.f;
          Bz[sg][l] = Ba[sg][l] = Bq[sg][l] = 0.f;
          if (x >= xe) {  // outside the image: never valid
            nl[sg][l] = 0;
            T[sg][l] = 1.f;
            gZ[sg][l] = gA[sg][l] = gQ[sg][l] = 0.f;
            for (int c = 0; c < F; ++c) gC[sg * FMAX + c][l] = 0.f;
            continue;
          }
          const int64_t pix = (int64_t)y * W + x;
          nl[sg][l] = plast[pix];
          n_max = std::max(n_max, (int)plast[pix]);
          for (int c = 0; c < F; ++c) gC[sg * FMAX + c][l] = gimg ? gimg[pix * F + c] : 0.f;
          // depth = Z / A: dL/dZ = gD / A; alpha's own gradient gets -gD depth / A
          const float A = 1.f - pT[pix], gDp = gd ? gd[pix] : 0.f;
          gZ[sg][l] = A > 0.f ? gDp / A : 0.f;
          gA[sg][l] = (ga ? ga[pix] : 0.f) - (A > 0.f ? gDp * pD[pix] / A : 0.f);
          T[sg][l] = pT[pix];
          gQ[sg][l] = gq ? gq[pix] : 0.f;
        }
      }
      if (n_max == 0) continue;
      tg.resize((size_t)n_max * ROW);
      for (int k = 0; k < n_max; ++k) {
        if (k + 8 < n_max) prefetch_inputs(pord[pid[start + k + 8]], gp, op, bx, fp, F);
        pack_row(tg.data() + (size_t)k * ROW, pord[pid[start + k]], gp, op, bx);
      }
      for (int k = n_max - 1; k >= 0; --k) {  // back to front, surfel-major
        // the sums land at scattered slots of the buffer: fetch a few entries ahead
        if (k >= 8) __builtin_prefetch(mine + (size_t)pid[start + k - 8] * NG, 1);
        const float* tk = tg.data() + (size_t)k * ROW;
        int c0, c1, r0, r1;
        box_span(tk, x0, xe, y0, ye, c0, c1, r0, r1);
        if (c0 >= c1 || r0 >= r1) continue;
        const int32_t s = pid[start + k];
        const float* f = fp + (size_t)pord[s] * F;
        const int q0 = (c0 - x0) / LANES, q1 = (c1 - 1 - x0) / LANES;
        // this surfel's sums over the tile, by lane: geometry (15), opacity, features
        vf acc[GD + 1], accf[FMAX];
        for (int j = 0; j <= GD; ++j) acc[j] = splat(0.f);
        for (int c = 0; c < F; ++c) accf[c] = splat(0.f);
        bool touched = false;
        for (int y = r0; y < r1; ++y) {
          const float py = (float)y + 0.5f, dy = (py - fcy) * ify;
          for (int q = q0; q <= q1; ++q) {
            const int sg = (y - y0) * SEGS + q;
            const Eval e = eval_at(tk, tk[GD], tk[GD + 1], col.px[q], py, col.dx[q], dy, amax);
            const vi valid = col.span(q, c0, c1) & (splati(k) < nl[sg]) & (e.alpha >= ALPHA_MIN);
            if (!any(valid)) continue;
            touched = true;
            const vf om = 1.f - e.alpha;
            T[sg] = sel(valid, T[sg] / om, T[sg]);  // transmittance before this surfel
            const vf Tp = T[sg], w = sel(valid, e.alpha * Tp, splat(0.f));
            vf g_alpha = splat(0.f);
            for (int c = 0; c < F; ++c) {
              vf& Bc = B[sg * FMAX + c];
              const vf gc = gC[sg * FMAX + c];
              g_alpha += gc * Tp * (f[c] - Bc);
              accf[c] += gc * w;
              Bc = sel(valid, e.alpha * f[c] + om * Bc, Bc);
            }
            const vf z = sel(valid, e.z, splat(0.f)), z2 = z * z;
            g_alpha += gZ[sg] * Tp * (z - Bz[sg]) + gA[sg] * Tp * (1.f - Ba[sg]) + gQ[sg] * Tp * (z2 - Bq[sg]);
            g_alpha = sel(valid, g_alpha, splat(0.f));
            const vf g_z = gZ[sg] * w + gQ[sg] * w * 2.f * z;
            Bz[sg] = sel(valid, e.alpha * z + om * Bz[sg], Bz[sg]);
            Bq[sg] = sel(valid, e.alpha * z2 + om * Bq[sg], Bq[sg]);
            Ba[sg] = sel(valid, e.alpha + om * Ba[sg], Ba[sg]);
            // alpha = min(amax, o G), G = exp(-rho / 2): a capped alpha passes no gradient
            const vf g_free = sel(e.capped, splat(0.f), g_alpha);
            acc[GD] += g_free * e.G;
            const vf g_rho = -0.5f * g_free * e.alpha;
            // rho = u^2 + v^2 where the ray-plane value wins (use3), else the low-pass 2|px - mu|^2;
            // each branch's factors are zeroed on the other's lanes (never 0 * inf there)
            const vi m3 = valid & e.use3, m2 = valid & ~e.use3;
            const vf g_u = sel(m3, g_rho * 2.f * e.u, splat(0.f)), g_v = sel(m3, g_rho * 2.f * e.v, splat(0.f));
            const vf g_lam = g_u * e.dU + g_v * e.dV + sel(m3, g_z, splat(0.f));
            const vf g_dU = g_u * e.lam, g_dV = g_v * e.lam;
            const vf dn = sel(m3, e.dn, splat(1.f));
            const vf g_dn = -g_lam * e.lam / dn;
            const vf dx = col.dx[q];
            acc[0] += g_dn * dx;
            acc[1] += g_dn * dy;
            acc[2] += g_dn;
            acc[3] += g_dU * dx;
            acc[4] += g_dU * dy;
            acc[5] += g_dU;
            acc[6] += g_dV * dx;
            acc[7] += g_dV * dy;
            acc[8] += g_dV;
            acc[9] += g_lam / dn;
            acc[10] -= g_u;
            acc[11] -= g_v;
            const vf g_r2 = sel(m2, g_rho, splat(0.f));
            acc[12] -= g_r2 * 4.f * e.ex;
            acc[13] -= g_r2 * 4.f * (py - tk[13]);
            acc[14] += sel(m2, g_z, splat(0.f));
          }
        }
        if (!touched) continue;
        float* dst = mine + (size_t)s * NG;
        add_hsums<GD + 1>(dst, acc);
        for (int c = 0; c < F; ++c) dst[GD + 1 + c] += hsum(accf[c]);
      }
    }
  }
  auto f32 = at::TensorOptions().dtype(at::kFloat);
  auto v_geom = at::zeros({N, GD}, f32);
  auto v_feats = at::zeros({N, F}, f32);
  auto v_opac = at::zeros({N}, f32);
  float *og = v_geom.data_ptr<float>(), *of = v_feats.data_ptr<float>(), *oo = v_opac.data_ptr<float>();
#pragma omp parallel for schedule(static) if (V > 20000)
  for (int64_t s = 0; s < V; ++s) {
    const int64_t i = pord[s];
    for (int t = 0; t < team; ++t) {  // in thread order: the same sums every run
      const float* b = bufp + ((size_t)t * V + s) * NG;
      for (int c = 0; c < GD; ++c) og[i * GD + c] += b[c];
      oo[i] += b[GD];
      for (int c = 0; c < F; ++c) of[i * F + c] += b[GD + 1 + c];
    }
  }
  return {v_geom, v_feats, v_opac};
}

// ---------------------------------------------------------------------------------------------
// Setup: world surfels -> the image-space geometry above and each surfel's footprint, the
// formulas of surfel.py's camera_frame, surfel_geometry and surfel_footprint in one pass per
// surfel (their PyTorch versions stay the reference backend's), with a hand-written backward.
// ---------------------------------------------------------------------------------------------

namespace {

struct V3 {
  float x, y, z;
};
inline V3 operator+(V3 a, V3 b) { return {a.x + b.x, a.y + b.y, a.z + b.z}; }
inline V3 operator*(float s, V3 a) { return {s * a.x, s * a.y, s * a.z}; }
inline float dot(V3 a, V3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
inline V3 cross(V3 a, V3 b) { return {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x}; }

struct Setup {  // one surfel in the camera frame
  float R[3][3], qn[4], qnorm;
  V3 tu, tv, tw;  // rotation columns (world)
  V3 c, Ru, Rv, w, a, b, n, U, V;
  float nn, nnz, zs;
};

inline V3 rot(const float R[3][3], V3 v) {
  return {R[0][0] * v.x + R[0][1] * v.y + R[0][2] * v.z, R[1][0] * v.x + R[1][1] * v.y + R[1][2] * v.z,
          R[2][0] * v.x + R[2][1] * v.y + R[2][2] * v.z};
}
inline V3 rot_t(const float R[3][3], V3 v) {
  return {R[0][0] * v.x + R[1][0] * v.y + R[2][0] * v.z, R[0][1] * v.x + R[1][1] * v.y + R[2][1] * v.z,
          R[0][2] * v.x + R[1][2] * v.y + R[2][2] * v.z};
}

inline Setup setup(const float* vm, const float* p, const float* q, const float* s2) {
  Setup S;
  for (int r = 0; r < 3; ++r)
    for (int k = 0; k < 3; ++k) S.R[r][k] = vm[4 * r + k];
  S.qnorm = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
  for (int k = 0; k < 4; ++k) S.qn[k] = q[k] / S.qnorm;
  float r[3][3];
  quat::to_rot(S.qn[0], S.qn[1], S.qn[2], S.qn[3], r);
  S.tu = {r[0][0], r[1][0], r[2][0]};
  S.tv = {r[0][1], r[1][1], r[2][1]};
  S.tw = {r[0][2], r[1][2], r[2][2]};
  S.c = rot(S.R, {p[0], p[1], p[2]}) + V3{vm[3], vm[7], vm[11]};
  S.Ru = rot(S.R, S.tu);
  S.Rv = rot(S.R, S.tv);
  S.w = rot(S.R, S.tw);
  S.a = s2[0] * S.Ru;
  S.b = s2[1] * S.Rv;
  S.n = cross(S.a, S.b);
  S.nn = dot(S.n, S.n);
  S.nnz = S.nn > 0.f ? S.nn : 1.f;  // degenerate: culled by the footprint
  S.U = (1.f / S.nnz) * cross(S.b, S.n);
  S.V = (1.f / S.nnz) * cross(S.n, S.a);
  S.zs = std::abs(S.c.z) > 0.f ? S.c.z : 1.f;
  return S;
}

}  // namespace

// means [N,3], quats [N,4], scales [N,2], opacities [N], viewmat [4,4], K [3,3] (float32) ->
// geom [N,15], normals [N,3] (facing the camera), radius [N] (float), rect [N,4] (int32
// tiles), box [N,4] (pixels, with the 0.01 px margins of surfel_footprint)
std::vector<at::Tensor> surfel_setup_forward(at::Tensor means, at::Tensor quats, at::Tensor scales,
                                             at::Tensor opacities, at::Tensor viewmat, at::Tensor K,
                                             int64_t width, int64_t height, double near_plane,
                                             double far_plane) {
  const int64_t N = means.size(0);
  auto f32 = at::TensorOptions().dtype(at::kFloat);
  auto geom = at::empty({N, GD}, f32), normals = at::empty({N, 3}, f32);
  auto radius = at::empty({N}, f32), box = at::empty({N, 4}, f32);
  auto rect = at::empty({N, 4}, at::TensorOptions().dtype(at::kInt));
  const float* vm = viewmat.data_ptr<float>();
  const float* pk = K.data_ptr<float>();
  const float fx = pk[0], fy = pk[4], cx = pk[2], cy = pk[5];
  const float* pm = means.data_ptr<float>();
  const float* pq = quats.data_ptr<float>();
  const float* ps = scales.data_ptr<float>();
  const float* po = opacities.data_ptr<float>();
  float *og = geom.data_ptr<float>(), *on = normals.data_ptr<float>();
  float *orad = radius.data_ptr<float>(), *obox = box.data_ptr<float>();
  int32_t* orect = rect.data_ptr<int32_t>();
  const float fnear = (float)near_plane, ffar = (float)far_plane;
  const int W = (int)width, H = (int)height;
  const int tiles_x = (W + TILE - 1) / TILE, tiles_y = (H + TILE - 1) / TILE;
#pragma omp parallel for schedule(static) if (N > 20000)
  for (int64_t i = 0; i < N; ++i) {
    const Setup S = setup(vm, pm + 3 * i, pq + 4 * i, ps + 2 * i);
    const float mux = fx * S.c.x / S.zs + cx, muy = fy * S.c.y / S.zs + cy;
    float* g = og + i * GD;
    const V3 cols[3] = {S.n, S.U, S.V};
    for (int k = 0; k < 3; ++k) {
      g[3 * k] = cols[k].x;
      g[3 * k + 1] = cols[k].y;
      g[3 * k + 2] = cols[k].z;
    }
    g[9] = dot(S.c, S.n);
    g[10] = dot(S.c, S.U);
    g[11] = dot(S.c, S.V);
    g[12] = mux;
    g[13] = muy;
    g[14] = S.c.z;
    const float flip = dot(S.w, S.c) > 0.f ? -1.f : 1.f;
    on[3 * i] = S.w.x * flip;
    on[3 * i + 1] = S.w.y * flip;
    on[3 * i + 2] = S.w.z * flip;
    // Footprint: the projected square [-k, k]^2 of the plane (k: alpha 1/255 at opacity o)
    // united with the low-pass disk of radius sqrt(ln(255 o)); the whole image when a corner
    // is behind the near plane.
    const float lg = std::log(255.f * std::max(po[i], 1e-30f));
    const float k = std::sqrt(2.f * std::max(lg, 0.f)), r2 = std::sqrt(std::max(lg, 0.f));
    float x0 = mux - r2, x1 = mux + r2, y0 = muy - r2, y1 = muy + r2;
    bool behind = false;
    for (int sa = -1; sa <= 1; sa += 2)
      for (int sb = -1; sb <= 1; sb += 2) {
        const V3 corner = S.c + k * ((float)sa * S.a + (float)sb * S.b);
        if (corner.z <= fnear) {
          behind = true;
          continue;
        }
        const float px = fx * corner.x / corner.z + cx, py = fy * corner.y / corner.z + cy;
        x0 = std::min(x0, px);
        x1 = std::max(x1, px);
        y0 = std::min(y0, py);
        y1 = std::max(y1, py);
      }
    if (behind) {
      x0 = 0.f;
      y0 = 0.f;
      x1 = (float)W;
      y1 = (float)H;
    }
    const bool ok = S.c.z > fnear && S.c.z < ffar && lg > 0.f && S.nn > 0.f;
    const float tx0 = std::min(std::max(std::floor(x0 / TILE), 0.f), (float)tiles_x);
    const float tx1 = std::min(std::max(std::ceil(x1 / TILE), 0.f), (float)tiles_x);
    const float ty0 = std::min(std::max(std::floor(y0 / TILE), 0.f), (float)tiles_y);
    const float ty1 = std::min(std::max(std::ceil(y1 / TILE), 0.f), (float)tiles_y);
    const bool hit = ok && tx1 > tx0 && ty1 > ty0;
    orad[i] = hit ? std::min(std::max(std::ceil(0.5f * std::max(x1 - x0, y1 - y0)), 1.f), 1e9f) : 0.f;
    int32_t* r = orect + 4 * i;
    r[0] = hit ? (int32_t)tx0 : 0;
    r[1] = hit ? (int32_t)tx1 : 0;
    r[2] = hit ? (int32_t)ty0 : 0;
    r[3] = hit ? (int32_t)ty1 : 0;
    float* bx = obox + 4 * i;
    bx[0] = x0 - 0.01f;
    bx[1] = x1 + 0.01f;
    bx[2] = y0 - 0.01f;
    bx[3] = y1 + 0.01f;
  }
  return {geom, normals, radius, rect, box};
}

// Gradients of geom [N,15] and normals [N,3] (either may be empty = zeros) -> means [N,3],
// quats [N,4], scales [N,2], and means2d [N,2]: the screen-space shift of each surfel that
// surfel.py's rasterize_surfels applies (zero in value; its gradient is what densification
// thresholds).
std::vector<at::Tensor> surfel_setup_backward(at::Tensor means, at::Tensor quats, at::Tensor scales,
                                              at::Tensor viewmat, at::Tensor K, at::Tensor v_geom,
                                              at::Tensor v_normals) {
  const int64_t N = means.size(0);
  auto f32 = at::TensorOptions().dtype(at::kFloat);
  auto v_means = at::zeros({N, 3}, f32), v_quats = at::zeros({N, 4}, f32);
  auto v_scales = at::zeros({N, 2}, f32), v_m2 = at::zeros({N, 2}, f32);
  const float* vm = viewmat.data_ptr<float>();
  const float* pk = K.data_ptr<float>();
  const float fx = pk[0], fy = pk[4];
  const float* pm = means.data_ptr<float>();
  const float* pq = quats.data_ptr<float>();
  const float* ps = scales.data_ptr<float>();
  const float* gg = v_geom.numel() ? v_geom.data_ptr<float>() : nullptr;
  const float* gnrm = v_normals.numel() ? v_normals.data_ptr<float>() : nullptr;
  float *om = v_means.data_ptr<float>(), *oq = v_quats.data_ptr<float>();
  float *os = v_scales.data_ptr<float>(), *o2 = v_m2.data_ptr<float>();
#pragma omp parallel for schedule(static) if (N > 20000)
  for (int64_t i = 0; i < N; ++i) {
    const Setup S = setup(vm, pm + 3 * i, pq + 4 * i, ps + 2 * i);
    const float* g = gg ? gg + i * GD : nullptr;
    V3 gn{0, 0, 0}, gU{0, 0, 0}, gV{0, 0, 0}, gc{0, 0, 0}, ga{0, 0, 0}, gb{0, 0, 0}, gw{0, 0, 0};
    if (g != nullptr) {
      gn = {g[0], g[1], g[2]};
      gU = {g[3], g[4], g[5]};
      gV = {g[6], g[7], g[8]};
      // c.n, c.U, c.V
      gc = g[9] * S.n + g[10] * S.U + g[11] * S.V;
      gn = gn + g[9] * S.c;
      gU = gU + g[10] * S.c;
      gV = gV + g[11] * S.c;
      // mu = (fx c.x / zs + cx, fy c.y / zs + cy), zs = c.z (or 1 where c.z = 0)
      gc.x += g[12] * fx / S.zs;
      gc.y += g[13] * fy / S.zs;
      if (std::abs(S.c.z) > 0.f) gc.z -= (g[12] * fx * S.c.x + g[13] * fy * S.c.y) / (S.zs * S.zs);
      gc.z += g[14];
      // U = (b x n) / nn, V = (n x a) / nn (nn constant where degenerate)
      const V3 gX = (1.f / S.nnz) * gU, gY = (1.f / S.nnz) * gV;
      gb = gb + cross(S.n, gX);
      gn = gn + cross(gX, S.b);
      gn = gn + cross(S.a, gY);
      ga = ga + cross(gY, S.n);
      if (S.nn > 0.f) {
        const float gnn = -(dot(gU, S.U) + dot(gV, S.V)) / S.nnz;
        gn = gn + (2.f * gnn) * S.n;
      }
      // n = a x b
      ga = ga + cross(S.b, gn);
      gb = gb + cross(gn, S.a);
    }
    if (gnrm != nullptr) {
      const float flip = dot(S.w, S.c) > 0.f ? -1.f : 1.f;
      gw = flip * V3{gnrm[3 * i], gnrm[3 * i + 1], gnrm[3 * i + 2]};
    }
    // a = s_u R t_u, b = s_v R t_v, w = R t_w, c = R p + t
    os[2 * i] = dot(ga, S.Ru);
    os[2 * i + 1] = dot(gb, S.Rv);
    const V3 gtu = rot_t(S.R, ps[2 * i] * ga), gtv = rot_t(S.R, ps[2 * i + 1] * gb), gtw = rot_t(S.R, gw);
    const V3 gp = rot_t(S.R, gc);
    om[3 * i] = gp.x;
    om[3 * i + 1] = gp.y;
    om[3 * i + 2] = gp.z;
    // means2d: c' = c + ((m2 - mu) z / fx, (m2 - mu) z / fy, 0), z and mu held constant
    o2[2 * i] = gc.x * S.c.z / fx;
    o2[2 * i + 1] = gc.y * S.c.z / fy;
    // rotation columns -> the normalised quaternion -> the quaternion (quat.h, as 3DGS)
    float G[3][3];
    const V3 cols[3] = {gtu, gtv, gtw};
    for (int k = 0; k < 3; ++k) {
      G[0][k] = cols[k].x;
      G[1][k] = cols[k].y;
      G[2][k] = cols[k].z;
    }
    quat::backward(S.qn, S.qnorm, G, oq + 4 * i);
  }
  return {v_means, v_quats, v_scales, v_m2};
}

TORCH_LIBRARY(TORCH_EXTENSION_NAME, m) {
  m.def("surfel_forward", &surfel_forward);                // 2DGS surfel compositing
  m.def("surfel_backward", &surfel_backward);              // ... its backward
  m.def("surfel_setup_forward", &surfel_setup_forward);    // surfel geometry and footprints
  m.def("surfel_setup_backward", &surfel_setup_backward);  // ... its backward
}
