// SharpSplat CPU rasterizer: standard 3DGS forward and hand-written backward, OpenMP.
// Included by rasterizer.cpp (SHARPSPLAT_SIMD=1, native vectors) and rasterizer_scalar.cpp
// (SHARPSPLAT_SIMD=0, the portable scalar pixel loops).
//
// Three stages, each with its own backward (wrapped by torch.autograd.Functions in cpu.py):
//   project   means, quats, scales, camera -> means2d, conics, depths, radii, tile rects
//             (+ the 2D Mip filter's opacity compensation when antialiased)
//   sh        SH coefficients, means, camera centre -> clamped RGB
//   rasterize means2d, conics, colours, opacities, depths -> image, alpha, expected depth
// Semantics (docs/rendering.md) mirror sharpsplat/render/reference.py, which the tests hold
// this file to. Gaussians are binned into 16x16 tiles (the tiles of their projection rect
// that their alpha-1/255 box reaches): one global radix sort by depth, then a stable counting
// scatter into per-tile lists (so each list is depth-sorted, ties by index).
// Pixels are processed a tile row segment (one native vector) at a time so the per-Gaussian
// work vectorises across pixels (with AVX-512, half a segment where a Gaussian reaches only
// that half: simd.h, "Half segments"); backward walks each row back to front from the saved
// per-pixel stop index, accumulating into per-thread gradient buffers that are summed at the
// end (no atomics). Optional, compile-time switched so the plain path is untouched: absgrad
// (the backward also sums |each pixel's dL/dmeans2d|, gsplat's densification statistic).
//
// Bitwise stability: the per-pixel float operations, their order and the horizontal-sum trees
// are part of the results (renders and gradients are compared bit for bit across versions).
// Speed work must keep them: restructure memory and control flow, skip only work that provably
// contributes nothing, and keep every formula's expression as it is (GCC contracts a * b + c
// into fused multiply-adds by expression shape under the default -ffp-contract=fast).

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

#include "quat.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <type_traits>
#include <utility>
#include <vector>

#include "simd.h"  // native vectors (or scalar lanes), selects, sums, exp

namespace {

constexpr int TILE = 16;
constexpr float ALPHA_MIN = 1.0f / 255.0f;
constexpr float T_MIN = 1e-4f;
constexpr float RADIUS_MAX = 1e9f;

struct Mat3 {
  float m[3][3];
};

static inline Mat3 mul(const Mat3& a, const Mat3& b) {
  Mat3 c;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) c.m[i][j] = a.m[i][0] * b.m[0][j] + a.m[i][1] * b.m[1][j] + a.m[i][2] * b.m[2][j];
  return c;
}

static inline Mat3 transpose(const Mat3& a) {
  Mat3 c;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) c.m[i][j] = a.m[j][i];
  return c;
}

static inline Mat3 quat_to_rot(float w, float x, float y, float z) {
  Mat3 r;
  quat::to_rot(w, x, y, z, r.m);
  return r;
}

struct Camera {
  Mat3 R;
  float t[3];
  float fx, fy, cx, cy;
  float lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg;
};

static Camera make_camera(const at::Tensor& viewmat, const at::Tensor& K, int width, int height) {
  auto v = viewmat.accessor<float, 2>();
  auto k = K.accessor<float, 2>();
  Camera c;
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) c.R.m[i][j] = v[i][j];
    c.t[i] = v[i][3];
  }
  c.fx = k[0][0];
  c.fy = k[1][1];
  c.cx = k[0][2];
  c.cy = k[1][2];
  float tan_fovx = 0.5f * width / c.fx, tan_fovy = 0.5f * height / c.fy;
  c.lim_x_pos = (width - c.cx) / c.fx + 0.3f * tan_fovx;
  c.lim_x_neg = c.cx / c.fx + 0.3f * tan_fovx;
  c.lim_y_pos = (height - c.cy) / c.fy + 0.3f * tan_fovy;
  c.lim_y_neg = c.cy / c.fy + 0.3f * tan_fovy;
  return c;
}

// Camera-space covariance R_v (Rq S)(Rq S)^T R_v^T; returns Rq and M = Rq S too.
static inline Mat3 cam_cov(const Camera& cam, const float* q, const float* s, Mat3& rq, Mat3& M,
                           float qn[4], float& qnorm) {
  qnorm = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
  for (int k = 0; k < 4; ++k) qn[k] = q[k] / qnorm;
  rq = quat_to_rot(qn[0], qn[1], qn[2], qn[3]);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) M.m[i][j] = rq.m[i][j] * s[j];
  Mat3 sigma = mul(M, transpose(M));
  return mul(mul(cam.R, sigma), transpose(cam.R));
}

}  // namespace

// ---------------------------------------------------------------------------------------------
// Projection
// ---------------------------------------------------------------------------------------------

std::vector<at::Tensor> project_forward(at::Tensor means, at::Tensor quats, at::Tensor scales,
                                        at::Tensor viewmat, at::Tensor K, int64_t width,
                                        int64_t height, double eps2d, double near_plane, double far_plane,
                                        bool antialiased) {
  const int64_t N = means.size(0);
  auto f32 = at::TensorOptions().dtype(at::kFloat);
  // sqrt(det(cov2d) / det(cov2d + eps2d I)) per Gaussian, 0 where culled; empty if not asked.
  auto comp = at::zeros({antialiased ? N : 0}, f32);
  float* ocomp = comp.data_ptr<float>();
  auto means2d = at::zeros({N, 2}, f32);
  auto conics = at::zeros({N, 3}, f32);
  auto depths = at::zeros({N}, f32);
  auto radii = at::zeros({N}, at::TensorOptions().dtype(at::kInt));
  auto rects = at::zeros({N, 4}, at::TensorOptions().dtype(at::kInt));
  auto visible = at::zeros({N}, at::TensorOptions().dtype(at::kBool));
  bool* ovis = visible.data_ptr<bool>();
  const Camera cam = make_camera(viewmat, K, (int)width, (int)height);
  const float* pm = means.data_ptr<float>();
  const float* pq = quats.data_ptr<float>();
  const float* ps = scales.data_ptr<float>();
  float* o2 = means2d.data_ptr<float>();
  float* oc = conics.data_ptr<float>();
  float* od = depths.data_ptr<float>();
  int32_t* orad = radii.data_ptr<int32_t>();
  int32_t* orect = rects.data_ptr<int32_t>();
  const int tiles_x = (int)((width + TILE - 1) / TILE), tiles_y = (int)((height + TILE - 1) / TILE);
  const float fnear = (float)near_plane, ffar = (float)far_plane, feps = (float)eps2d;

#pragma omp parallel for schedule(static) if (N > 20000)  // small work: no thread round trip
  for (int64_t i = 0; i < N; ++i) {
    const float* m = pm + 3 * i;
    float p[3];
    for (int r = 0; r < 3; ++r) p[r] = cam.R.m[r][0] * m[0] + cam.R.m[r][1] * m[1] + cam.R.m[r][2] * m[2] + cam.t[r];
    od[i] = p[2];
    if (!(p[2] > fnear && p[2] < ffar)) continue;
    const float z = p[2];
    Mat3 rq, M;
    float qn[4], qnorm;
    Mat3 S = cam_cov(cam, pq + 4 * i, ps + 3 * i, rq, M, qn, qnorm);
    float u = std::max(std::min(p[0] / z, cam.lim_x_pos), -cam.lim_x_neg);
    float v = std::max(std::min(p[1] / z, cam.lim_y_pos), -cam.lim_y_neg);
    // J = [[j00, 0, j02], [0, j11, j12]]
    float j00 = cam.fx / z, j02 = -cam.fx * u / z, j11 = cam.fy / z, j12 = -cam.fy * v / z;
    // rows of J S
    float a0 = j00 * S.m[0][0] + j02 * S.m[2][0], a1 = j00 * S.m[0][1] + j02 * S.m[2][1],
          a2 = j00 * S.m[0][2] + j02 * S.m[2][2];
    float b0 = j11 * S.m[1][0] + j12 * S.m[2][0], b1 = j11 * S.m[1][1] + j12 * S.m[2][1],
          b2 = j11 * S.m[1][2] + j12 * S.m[2][2];
    float ca = a0 * j00 + a2 * j02 + feps;
    float cb = a1 * j11 + a2 * j12;
    float cc = b1 * j11 + b2 * j12 + feps;
    (void)b0;
    float det = ca * cc - cb * cb;
    if (!(det > 0.f)) continue;
    if (antialiased) {
      // The undilated determinant from the undilated diagonal (not ca - eps: that cancels for
      // the sub-pixel Gaussians the filter is for).
      const float A = a0 * j00 + a2 * j02, C = b1 * j11 + b2 * j12;
      const float det0 = A * C - cb * cb;
      ocomp[i] = det0 > 0.f ? std::sqrt(det0 / det) : 0.f;
    }
    float mx = cam.fx * p[0] / z + cam.cx, my = cam.fy * p[1] / z + cam.cy;
    float mid = 0.5f * (ca + cc);
    float lam = mid + std::sqrt(std::max(mid * mid - det, 0.1f));
    float rad = std::min(std::ceil(3.f * std::sqrt(lam)), RADIUS_MAX);
    float x0 = std::min(std::max(std::floor((mx - rad) / TILE), 0.f), (float)tiles_x);
    float x1 = std::min(std::max(std::ceil((mx + rad) / TILE), 0.f), (float)tiles_x);
    float y0 = std::min(std::max(std::floor((my - rad) / TILE), 0.f), (float)tiles_y);
    float y1 = std::min(std::max(std::ceil((my + rad) / TILE), 0.f), (float)tiles_y);
    o2[2 * i] = mx;
    o2[2 * i + 1] = my;
    oc[3 * i] = cc / det;
    oc[3 * i + 1] = -cb / det;
    oc[3 * i + 2] = ca / det;
    if (!(x1 > x0 && y1 > y0)) continue;
    orad[i] = (int32_t)rad;
    ovis[i] = true;
    orect[4 * i] = (int32_t)x0;
    orect[4 * i + 1] = (int32_t)x1;
    orect[4 * i + 2] = (int32_t)y0;
    orect[4 * i + 3] = (int32_t)y1;
  }
  return {means2d, conics, depths, radii, rects, visible, comp};
}

// Gradients of means, quats, scales from those of means2d [N,2], conics [N,3], depths [N] and,
// when antialiased, of the compensations [N].
std::vector<at::Tensor> project_backward(at::Tensor means, at::Tensor quats, at::Tensor scales,
                                         at::Tensor viewmat, at::Tensor K, int64_t width,
                                         int64_t height, double eps2d, double near_plane, double far_plane,
                                         bool antialiased, at::Tensor v_means2d, at::Tensor v_conics,
                                         at::Tensor v_depths, at::Tensor v_comp) {
  const int64_t N = means.size(0);
  auto v_means = at::zeros({N, 3}, means.options());
  auto v_quats = at::zeros({N, 4}, means.options());
  auto v_scales = at::zeros({N, 3}, means.options());
  const Camera cam = make_camera(viewmat, K, (int)width, (int)height);
  const float* pm = means.data_ptr<float>();
  const float* pq = quats.data_ptr<float>();
  const float* ps = scales.data_ptr<float>();
  // An empty gradient tensor stands for zeros (autograd passed None for an unused output).
  std::vector<float> zeros;
  if (v_means2d.numel() == 0 || v_conics.numel() == 0 || v_depths.numel() == 0) zeros.assign((size_t)3 * N, 0.f);
  const float* g2 = v_means2d.numel() ? v_means2d.data_ptr<float>() : zeros.data();
  const float* gc = v_conics.numel() ? v_conics.data_ptr<float>() : zeros.data();
  const float* gd = v_depths.numel() ? v_depths.data_ptr<float>() : zeros.data();
  const float* gcomp = antialiased && v_comp.numel() ? v_comp.data_ptr<float>() : nullptr;
  float* om = v_means.data_ptr<float>();
  float* oq = v_quats.data_ptr<float>();
  float* os = v_scales.data_ptr<float>();
  const float fnear = (float)near_plane, ffar = (float)far_plane, feps = (float)eps2d;

#pragma omp parallel for schedule(static) if (N > 20000)  // small work: no thread round trip
  for (int64_t i = 0; i < N; ++i) {
    // No gradient arrives (culled, or covering no pixel that matters): the outputs stay zero
    // (the chain below would give +-0; Adam and every sum treat both alike). In a view of part
    // of a scene that is most Gaussians.
    if (g2[2 * i] == 0.f && g2[2 * i + 1] == 0.f && gc[3 * i] == 0.f && gc[3 * i + 1] == 0.f &&
        gc[3 * i + 2] == 0.f && gd[i] == 0.f && (gcomp == nullptr || gcomp[i] == 0.f))
      continue;
    const float* m = pm + 3 * i;
    float p[3];
    for (int r = 0; r < 3; ++r) p[r] = cam.R.m[r][0] * m[0] + cam.R.m[r][1] * m[1] + cam.R.m[r][2] * m[2] + cam.t[r];
    float vp[3] = {0.f, 0.f, gd[i]};  // dL/d(camera-space mean)
    const float z = p[2];
    bool ok = p[2] > fnear && p[2] < ffar;
    Mat3 rq, M, S;
    float qn[4], qnorm;
    float ca = 0, cb = 0, cc = 0, det = 0;
    float A0 = 0, C0 = 0;  // undilated diagonal of cov2d (antialiased only)
    float u = 0, v = 0, j00 = 0, j02 = 0, j11 = 0, j12 = 0;
    bool ux = false, uy = false;
    if (ok) {
      S = cam_cov(cam, pq + 4 * i, ps + 3 * i, rq, M, qn, qnorm);
      float xz = p[0] / z, yz = p[1] / z;
      ux = xz <= cam.lim_x_pos && xz >= -cam.lim_x_neg;
      uy = yz <= cam.lim_y_pos && yz >= -cam.lim_y_neg;
      u = std::max(std::min(xz, cam.lim_x_pos), -cam.lim_x_neg);
      v = std::max(std::min(yz, cam.lim_y_pos), -cam.lim_y_neg);
      j00 = cam.fx / z;
      j02 = -cam.fx * u / z;
      j11 = cam.fy / z;
      j12 = -cam.fy * v / z;
      float a0 = j00 * S.m[0][0] + j02 * S.m[2][0], a1 = j00 * S.m[0][1] + j02 * S.m[2][1],
            a2 = j00 * S.m[0][2] + j02 * S.m[2][2];
      float b1 = j11 * S.m[1][1] + j12 * S.m[2][1], b2 = j11 * S.m[1][2] + j12 * S.m[2][2];
      ca = a0 * j00 + a2 * j02 + feps;
      cb = a1 * j11 + a2 * j12;
      cc = b1 * j11 + b2 * j12 + feps;
      det = ca * cc - cb * cb;
      ok = det > 0.f;
      if (gcomp != nullptr) {  // as in project_forward
        A0 = a0 * j00 + a2 * j02;
        C0 = b1 * j11 + b2 * j12;
      }
    }
    if (ok) {
      // means2d = (fx x / z + cx, fy y / z + cy)
      vp[0] += cam.fx / z * g2[2 * i];
      vp[1] += cam.fy / z * g2[2 * i + 1];
      vp[2] += -cam.fx * p[0] / (z * z) * g2[2 * i] - cam.fy * p[1] / (z * z) * g2[2 * i + 1];
      // conic = inverse(cov2d): dL/dcov = -Q (dL/dQ) Q, with Q symmetric, dL/dQ01 = dL/db / 2.
      float qa = cc / det, qb = -cb / det, qc = ca / det;
      float ga = gc[3 * i], gb = 0.5f * gc[3 * i + 1], gcc = gc[3 * i + 2];
      // T = Q G
      float t00 = qa * ga + qb * gb, t01 = qa * gb + qb * gcc;
      float t10 = qb * ga + qc * gb, t11 = qb * gb + qc * gcc;
      float V00 = -(t00 * qa + t01 * qb), V01 = -(t00 * qb + t01 * qc);
      float V11 = -(t10 * qb + t11 * qc);
      if (gcomp != nullptr) {
        // comp = sqrt(det0 / det), det0 = A0 C0 - cb^2 undilated, det dilated:
        // d comp = comp / 2 (d ln det0 - d ln det). The dilation is constant, so derivatives by
        // A0, C0 are those by ca, cc. comp = 0 (det0 <= 0) passes no gradient.
        const float det0 = A0 * C0 - cb * cb;
        if (det0 > 0.f && gcomp[i] != 0.f) {
          const float comp = std::sqrt(det0 / det), h = 0.5f * gcomp[i] * comp;
          V00 += h * (C0 / det0 - cc / det);
          V11 += h * (A0 / det0 - ca / det);
          V01 += h * cb * (1.f / det - 1.f / det0);  // half of d/d(cb): V is symmetric
        }
      }
      float V[2][2] = {{V00, V01}, {V01, V11}};
      float J[2][3] = {{j00, 0.f, j02}, {0.f, j11, j12}};
      // dL/dJ = 2 V J S ; dL/dS = J^T V J
      float JS[2][3];
      for (int r = 0; r < 2; ++r)
        for (int c = 0; c < 3; ++c) JS[r][c] = J[r][0] * S.m[0][c] + J[r][1] * S.m[1][c] + J[r][2] * S.m[2][c];
      float vJ[2][3];
      for (int r = 0; r < 2; ++r)
        for (int c = 0; c < 3; ++c) vJ[r][c] = 2.f * (V[r][0] * JS[0][c] + V[r][1] * JS[1][c]);
      Mat3 vS;
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) {
          float acc = 0.f;
          for (int a = 0; a < 2; ++a)
            for (int b = 0; b < 2; ++b) acc += J[a][r] * V[a][b] * J[b][c];
          vS.m[r][c] = acc;
        }
      // J entries as functions of the camera-space mean (u, v clamped to the FOV limits).
      float z2 = z * z, z3 = z2 * z;
      vp[2] += -cam.fx / z2 * vJ[0][0] - cam.fy / z2 * vJ[1][1];
      if (ux) {
        vp[0] += -cam.fx / z2 * vJ[0][2];
        vp[2] += 2.f * cam.fx * p[0] / z3 * vJ[0][2];
      } else {
        vp[2] += cam.fx * u / z2 * vJ[0][2];
      }
      if (uy) {
        vp[1] += -cam.fy / z2 * vJ[1][2];
        vp[2] += 2.f * cam.fy * p[1] / z3 * vJ[1][2];
      } else {
        vp[2] += cam.fy * v / z2 * vJ[1][2];
      }
      // Sigma_cam = R Sigma R^T -> dL/dSigma = R^T vS R ; Sigma = M M^T -> dL/dM = 2 dSigma M
      Mat3 vSig = mul(mul(transpose(cam.R), vS), cam.R);
      Mat3 vM = mul(vSig, M);
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) vM.m[r][c] *= 2.f;
      const float* s = ps + 3 * i;
      Mat3 G;
      for (int c = 0; c < 3; ++c) {
        float acc = 0.f;
        for (int r = 0; r < 3; ++r) {
          G.m[r][c] = vM.m[r][c] * s[c];
          acc += vM.m[r][c] * rq.m[r][c];
        }
        os[3 * i + c] = acc;
      }
      quat::backward(qn, qnorm, G.m, oq + 4 * i);
    }
    // world mean: p = R m + t -> dL/dm = R^T dL/dp
    for (int c = 0; c < 3; ++c)
      om[3 * i + c] = cam.R.m[0][c] * vp[0] + cam.R.m[1][c] * vp[1] + cam.R.m[2][c] * vp[2];
  }
  return {v_means, v_quats, v_scales};
}

// ---------------------------------------------------------------------------------------------
// Spherical harmonics
// ---------------------------------------------------------------------------------------------

namespace {
constexpr float C0 = 0.28209479177387814f, C1 = 0.4886025119029199f;
constexpr float C2[5] = {1.0925484305920792f, -1.0925484305920792f, 0.31539156525252005f, -1.0925484305920792f,
                         0.5462742152960396f};
constexpr float C3[7] = {-0.5900435899266435f, 2.890611442640554f, -0.4570457994644658f, 0.3731763325901154f,
                         -0.4570457994644658f, 1.445305721320277f, -0.5900435899266435f};

// Basis values b[16] and optionally their gradients db[16][3] w.r.t. the unit direction.
static inline void sh_basis(int degree, float x, float y, float z, float* b, float (*db)[3]) {
  const int nb = (degree + 1) * (degree + 1);
  b[0] = C0;
  if (db) std::memset(db, 0, sizeof(float) * 3 * nb);
  if (degree < 1) return;
  b[1] = -C1 * y;
  b[2] = C1 * z;
  b[3] = -C1 * x;
  if (db) {
    db[1][1] = -C1;
    db[2][2] = C1;
    db[3][0] = -C1;
  }
  if (degree < 2) return;
  float xx = x * x, yy = y * y, zz = z * z, xy = x * y, yz = y * z, xz = x * z;
  b[4] = C2[0] * xy;
  b[5] = C2[1] * yz;
  b[6] = C2[2] * (2.f * zz - xx - yy);
  b[7] = C2[3] * xz;
  b[8] = C2[4] * (xx - yy);
  if (db) {
    db[4][0] = C2[0] * y, db[4][1] = C2[0] * x;
    db[5][1] = C2[1] * z, db[5][2] = C2[1] * y;
    db[6][0] = -2.f * C2[2] * x, db[6][1] = -2.f * C2[2] * y, db[6][2] = 4.f * C2[2] * z;
    db[7][0] = C2[3] * z, db[7][2] = C2[3] * x;
    db[8][0] = 2.f * C2[4] * x, db[8][1] = -2.f * C2[4] * y;
  }
  if (degree < 3) return;
  b[9] = C3[0] * y * (3.f * xx - yy);
  b[10] = C3[1] * xy * z;
  b[11] = C3[2] * y * (4.f * zz - xx - yy);
  b[12] = C3[3] * z * (2.f * zz - 3.f * xx - 3.f * yy);
  b[13] = C3[4] * x * (4.f * zz - xx - yy);
  b[14] = C3[5] * z * (xx - yy);
  b[15] = C3[6] * x * (xx - 3.f * yy);
  if (db) {
    db[9][0] = 6.f * C3[0] * xy, db[9][1] = C3[0] * (3.f * xx - 3.f * yy);
    db[10][0] = C3[1] * yz, db[10][1] = C3[1] * xz, db[10][2] = C3[1] * xy;
    db[11][0] = -2.f * C3[2] * xy, db[11][1] = C3[2] * (4.f * zz - xx - 3.f * yy), db[11][2] = 8.f * C3[2] * yz;
    db[12][0] = -6.f * C3[3] * xz, db[12][1] = -6.f * C3[3] * yz, db[12][2] = C3[3] * (6.f * zz - 3.f * xx - 3.f * yy);
    db[13][0] = C3[4] * (4.f * zz - 3.f * xx - yy), db[13][1] = -2.f * C3[4] * xy, db[13][2] = 8.f * C3[4] * xz;
    db[14][0] = 2.f * C3[5] * xz, db[14][1] = -2.f * C3[5] * yz, db[14][2] = C3[5] * (xx - yy);
    db[15][0] = C3[6] * (3.f * xx - 3.f * yy), db[15][1] = -6.f * C3[6] * xy;
  }
}

static inline float unit_dir(const float* m, const float* campos, float d[3]) {
  float v[3] = {m[0] - campos[0], m[1] - campos[1], m[2] - campos[2]};
  float n = std::max(std::sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]), 1e-12f);
  for (int k = 0; k < 3; ++k) d[k] = v[k] / n;
  return n;
}
}  // namespace

namespace {
// Where Gaussian i's SH coefficients are: either one tensor [N, K, 3] (dc), or two as a model
// stores them, dc [N, 1, 3] and rest [N, R, 3] (split), read in place: joining them would copy
// every coefficient each render and splitting the gradient two more times.
struct SHCoeffs {
  const float* dc;
  const float* rest;  // coefficient 1 of Gaussian 0
  int64_t sdc, srest;  // floats per Gaussian in each
  SHCoeffs(const at::Tensor& d, const at::Tensor& r, bool split) {
    dc = d.data_ptr<float>();
    sdc = d.size(1) * 3;
    rest = split ? r.data_ptr<float>() : dc + 3;
    srest = split ? r.size(1) * 3 : sdc;
  }
  // the 3 channels of coefficient k of Gaussian i
  inline const float* at(int64_t i, int k) const { return k == 0 ? dc + i * sdc : rest + i * srest + 3 * (k - 1); }
  // Gaussian i's first nb coefficients, contiguous [nb][3]: in place for one tensor, else
  // gathered into buf. The sums then run over one array as they always have (reading through
  // at() in the loops let GCC contract them differently: other bits from degree 2 on).
  inline const float* gather(int64_t i, int nb, float* buf) const {
    if (rest == dc + 3) return dc + i * sdc;
    std::memcpy(buf, dc + i * sdc, 3 * sizeof(float));
    std::memcpy(buf + 3, rest + i * srest, 3 * (nb - 1) * sizeof(float));
    return buf;
  }
};
}  // namespace

// coeffs: dc [N, K, 3] alone (split false) or dc [N, 1, 3] + rest [N, R, 3] (split true);
// means [N, 3], campos [3], radii [N] int32 or empty -> colours [N, 3] =
// max(SH(dir) + 0.5, 0). Where radii is 0 (culled by the projection: never rasterized) the
// colour is left 0 and its backward writes zeros: in a view of part of a scene most of the SH
// work was for Gaussians out of sight. Empty radii: every Gaussian.
at::Tensor sh_forward(int64_t degree, at::Tensor dc, at::Tensor rest, bool split, at::Tensor means,
                      at::Tensor campos, at::Tensor radii) {
  const int64_t N = dc.size(0);
  const int nb = (int)((degree + 1) * (degree + 1));
  auto out = at::empty({N, 3}, means.options());
  const SHCoeffs C(dc, rest, split);
  const float* pm = means.data_ptr<float>();
  const float* cp = campos.data_ptr<float>();
  const int32_t* rad = radii.numel() ? radii.data_ptr<int32_t>() : nullptr;
  float* po = out.data_ptr<float>();
#pragma omp parallel for schedule(static) if (N > 20000)  // small work: no thread round trip
  for (int64_t i = 0; i < N; ++i) {
    if (rad != nullptr && rad[i] == 0) {
      po[3 * i] = po[3 * i + 1] = po[3 * i + 2] = 0.f;
      continue;
    }
    float d[3], b[16];
    unit_dir(pm + 3 * i, cp, d);
    sh_basis((int)degree, d[0], d[1], d[2], b, nullptr);
    float buf[48];
    const float* c = C.gather(i, nb, buf);
    for (int ch = 0; ch < 3; ++ch) {
      float acc = 0.f;
      for (int k = 0; k < nb; ++k) acc += b[k] * c[3 * k + ch];
      po[3 * i + ch] = std::max(acc + 0.5f, 0.f);
    }
  }
  return out;
}

// -> v_dc (as dc), v_rest (as rest; empty unless split), v_means [N, 3] (through the
// direction). Coefficients beyond the degree's bases get zeros.
std::vector<at::Tensor> sh_backward(int64_t degree, at::Tensor dc, at::Tensor rest, bool split,
                                    at::Tensor means, at::Tensor campos, at::Tensor v_colors,
                                    at::Tensor radii) {
  const int64_t N = dc.size(0);
  const int nb = (int)((degree + 1) * (degree + 1));
  auto v_dc = at::empty_like(dc);  // every entry is written below
  auto v_rest = split ? at::empty_like(rest) : at::empty({0}, dc.options());
  auto v_means = at::empty_like(means);
  const int64_t KC = split ? 1 + rest.size(1) : dc.size(1);  // coefficients per channel
  const SHCoeffs C(dc, rest, split);
  // the gradient of coefficient k of Gaussian i, laid out as C's inputs
  float* odc = v_dc.data_ptr<float>();
  float* orest = split ? v_rest.data_ptr<float>() : odc + 3;
  const int64_t sdc = C.sdc, srest = C.srest;
  // Gaussian i's gradient row: the nb coefficients of vals [nb][3] (nullptr: all zero), zeros
  // beyond them. Whole-row copies and fills, the same values as element by element but
  // about x1.2 faster for the whole backward (it is bound by these stores; docs/rendering.md).
  auto write_row = [&](int64_t i, const float* vals) {
    float* d0 = odc + i * sdc;
    float* r0 = orest + i * srest;  // coefficient 1 (inside d0's row when not split)
    const int64_t n_rest = KC - 1, have = vals ? nb - 1 : 0;
    if (vals) std::memcpy(d0, vals, 3 * sizeof(float));
    else std::memset(d0, 0, 3 * sizeof(float));
    if (have > 0) std::memcpy(r0, vals + 3, (size_t)3 * have * sizeof(float));
    if (n_rest > have) std::memset(r0 + 3 * have, 0, (size_t)3 * (n_rest - have) * sizeof(float));
  };
  const float* pm = means.data_ptr<float>();
  const float* cp = campos.data_ptr<float>();
  const float* gv = v_colors.data_ptr<float>();
  float* om = v_means.data_ptr<float>();
  const int32_t* rad = radii.numel() ? radii.data_ptr<int32_t>() : nullptr;
#pragma omp parallel for schedule(static) if (N > 20000)  // small work: no thread round trip
  for (int64_t i = 0; i < N; ++i) {
    if (rad != nullptr && rad[i] == 0) {  // culled: no colour was used, no gradient
      write_row(i, nullptr);
      om[3 * i] = om[3 * i + 1] = om[3 * i + 2] = 0.f;
      continue;
    }
    float d[3], b[16], db[16][3];
    float n = unit_dir(pm + 3 * i, cp, d);
    sh_basis((int)degree, d[0], d[1], d[2], b, db);
    float buf[48];
    const float* c = C.gather(i, nb, buf);
    float g[3];
    for (int ch = 0; ch < 3; ++ch) {
      float acc = 0.f;
      for (int k = 0; k < nb; ++k) acc += b[k] * c[3 * k + ch];
      g[ch] = (acc + 0.5f >= 0.f) ? gv[3 * i + ch] : 0.f;  // clamp at 0 passes only unclamped
    }
    float vd[3] = {0.f, 0.f, 0.f};
    float vbuf[48];  // (written to the output inside this loop, GCC contracted vd differently)
    for (int k = 0; k < nb; ++k) {
      float s = 0.f;
      for (int ch = 0; ch < 3; ++ch) {
        vbuf[3 * k + ch] = b[k] * g[ch];
        s += c[3 * k + ch] * g[ch];
      }
      for (int a = 0; a < 3; ++a) vd[a] += s * db[k][a];
    }
    write_row(i, vbuf);
    for (int a = 0; a < 3; ++a) om[3 * i + a] = 0.f;
    if (degree > 0) {
      float dot = d[0] * vd[0] + d[1] * vd[1] + d[2] * vd[2];
      bool guarded = n <= 1e-12f;  // the reference clamps the norm there: plain division
      for (int a = 0; a < 3; ++a) om[3 * i + a] = guarded ? vd[a] / n : (vd[a] - d[a] * dot) / n;
    }
  }
  return {v_dc, v_rest, v_means};
}

// ---------------------------------------------------------------------------------------------
// Tile binning and rasterization
// ---------------------------------------------------------------------------------------------

namespace {

// Visible Gaussian ids sorted by depth (stable: ties keep index order). LSD radix sort on the
// float bits, which are monotone for the positive depths that survive the near plane.
static std::vector<int32_t> depth_order(const float* depths, const int32_t* radii, int64_t N) {
  std::vector<int32_t> ids;
  ids.reserve(N);
  for (int64_t i = 0; i < N; ++i)
    if (radii[i] > 0) ids.push_back((int32_t)i);
  const size_t n = ids.size();
  std::vector<uint32_t> key(n), key2(n);
  std::vector<int32_t> ids2(n);
  for (size_t k = 0; k < n; ++k) std::memcpy(&key[k], &depths[ids[k]], 4);
  for (int shift = 0; shift < 32; shift += 11) {
    size_t count[2049] = {0};
    for (size_t k = 0; k < n; ++k) ++count[((key[k] >> shift) & 2047u) + 1];
    for (int b = 0; b < 2048; ++b) count[b + 1] += count[b];
    for (size_t k = 0; k < n; ++k) {
      size_t dst = count[(key[k] >> shift) & 2047u]++;
      key2[dst] = key[k];
      ids2[dst] = ids[k];
    }
    key.swap(key2);
    ids.swap(ids2);
  }
  return ids;
}

struct Bins {
  std::vector<int32_t> order;    // [V] Gaussian id at each depth-sorted position
  std::vector<int32_t> offsets;  // [n_tiles + 1]
  std::vector<int32_t> ids;      // [n_isect] depth-sorted positions (not ids), per tile
};

// Everything the tile loops read about one Gaussian, packed into 64 bytes (one cache line per
// Gaussian in a tile's gather). dymax bounds the rows it can reach: along a row at offset dy
// the largest power is -dy^2 (c - b^2/a) / 2, so rows with |dy| > dymax have no pixel with
// alpha >= 1/255. Margins make the bound conservative (a row too many costs time, never one
// too few); dymax < 0 means no row at all (opacity below 1/255). pmin: no pixel whose power
// is below it reaches alpha 1/255 (o e^power < 1/255), with a margin: a row segment with every
// power below it is skipped before its exp (it would change nothing).
struct Packed {
  float x, y, a, b, c, o, r, g, bl, z, dymax, dxmax, pmin, pad0, pad1, pad2;
};
constexpr int PACKED_FLOATS = (int)(sizeof(Packed) / sizeof(float));

// Gaussian p's tiles: its projection rect r (the 3-sigma square, which defines what is
// rendered) cut down to the tiles that its alpha-1/255 box reaches, i.e. the box that
// TileData::load tests (dxmax, dymax) widened by two pixels more. A tile dropped here is one
// where load() would find no row to visit, so the lists are shorter (a third fewer entries on
// a grown town model) and every pixel and gradient is bit for bit what the full rect gives.
// Writes the tile range x0, x1, y0, y1 (x1, y1 exclusive) to o.
static inline void tile_range(const Packed& p, const int32_t* r, int32_t* o) {
  if (p.dymax < 0.f) {  // opacity below 1/255: reaches no pixel
    o[0] = o[1] = o[2] = o[3] = 0;
    return;
  }
  // (constant first in max / min: a NaN bound falls back to the rect's)
  auto clamp = [](float v, int32_t lo, int32_t hi) { return (int32_t)std::min((float)hi, std::max((float)lo, v)); };
  o[0] = clamp(std::floor((p.x - p.dxmax - 2.f) / TILE), r[0], r[1]);
  o[1] = clamp(std::floor((p.x + p.dxmax + 2.f) / TILE) + 1.f, r[0], r[1]);
  o[2] = clamp(std::floor((p.y - p.dymax - 2.f) / TILE), r[2], r[3]);
  o[3] = clamp(std::floor((p.y + p.dymax + 2.f) / TILE) + 1.f, r[2], r[3]);
}

// P[s] = Gaussian order[s]: packed in depth order, so each tile's depth-sorted list walks P
// forwards (prefetch-friendly) instead of jumping around it; ranges[4 s..] its tile range.
// The depth order visits the inputs in random order: each of them a cache miss, so the rows
// a few Gaussians ahead are prefetched (the gathers were about a quarter of a grown town
// model's forward).
static void pack(Packed* P, int32_t* ranges, const int32_t* order, int64_t V, const float* m2, const float* con,
                 const float* col, const float* op, const float* dep, const int32_t* rects) {
  constexpr int64_t AHEAD = 16;
#pragma omp parallel for schedule(static) if (V > 20000)
  for (int64_t s = 0; s < V; ++s) {
    if (s + AHEAD < V) {
      const int64_t j = order[s + AHEAD];
      __builtin_prefetch(m2 + 2 * j);
      __builtin_prefetch(con + 3 * j);
      __builtin_prefetch(col + 3 * j);
      __builtin_prefetch(op + j);
      __builtin_prefetch(dep + j);
      __builtin_prefetch(rects + 4 * j);
    }
    const int64_t i = order[s];
    Packed& p = P[s];
    p.x = m2[2 * i];
    p.y = m2[2 * i + 1];
    p.a = con[3 * i];
    p.b = con[3 * i + 1];
    p.c = con[3 * i + 2];
    p.o = op[i];
    p.r = col[3 * i];
    p.g = col[3 * i + 1];
    p.bl = col[3 * i + 2];
    p.z = dep[i];
    const float q = std::max(p.c - p.b * p.b / p.a, 0.f) * (1.f - 1e-4f);
    const float thr = p.o > ALPHA_MIN ? std::log(p.o * 255.f) + 1e-3f : -1.f;
    p.dymax = thr < 0.f ? -1.f : (q > 0.f ? std::sqrt(2.f * thr / q) + 1e-3f : 1e30f);
    p.pmin = thr < 0.f ? 0.f : -thr;  // o e^power >= 1/255 needs power >= -log(255 o) > -thr
    p.pad0 = p.pad1 = p.pad2 = 0.f;
    // The same bound by columns (largest power along a column at offset dx: -dx^2 (a - b^2/c) / 2).
    const float qx = std::max(p.a - p.b * p.b / p.c, 0.f) * (1.f - 1e-4f);
    p.dxmax = thr < 0.f ? -1.f : (qx > 0.f ? std::sqrt(2.f * thr / qx) + 1e-3f : 1e30f);
    tile_range(p, rects + 4 * i, ranges + 4 * s);
  }
}

// Per-tile lists of depth-sorted positions from the tile ranges that pack() wrote.
static Bins bin_tiles(std::vector<int32_t> depth_sorted, const int32_t* ranges, int tiles_x, int tiles_y) {
  const int n_tiles = tiles_x * tiles_y;
  Bins bins;
  bins.order = std::move(depth_sorted);
  const std::vector<int32_t>& order = bins.order;
  const int64_t n = (int64_t)order.size();
  const int nt = at::get_num_threads();  // torch's count: see rasterize_backward
  // Each thread takes a contiguous chunk of the depth order and counts per tile; a thread's
  // slots in a tile come after those of earlier chunks, so per-tile lists stay depth-sorted.
  std::vector<int64_t> counts((size_t)nt * n_tiles, 0);
  bins.offsets.assign(n_tiles + 1, 0);
#pragma omp parallel num_threads(nt)
  {
    // Chunk by the team actually granted (it can be smaller than asked, e.g. when nested).
    const int t = omp_get_thread_num(), nth = omp_get_num_threads();
    const int64_t lo = n * t / nth, hi = n * (t + 1) / nth;
    int64_t* cnt = counts.data() + (size_t)t * n_tiles;
    for (int64_t k = lo; k < hi; ++k) {
      const int32_t* r = ranges + 4 * k;
      for (int ty = r[2]; ty < r[3]; ++ty)
        for (int tx = r[0]; tx < r[1]; ++tx) ++cnt[ty * tiles_x + tx];
    }
#pragma omp barrier
#pragma omp single
    {
      int64_t total = 0;
      for (int tile = 0; tile < n_tiles; ++tile) {
        bins.offsets[tile] = (int32_t)total;
        for (int tt = 0; tt < nt; ++tt) {
          int64_t c = counts[(size_t)tt * n_tiles + tile];
          counts[(size_t)tt * n_tiles + tile] = total;  // becomes this thread's write cursor
          total += c;
        }
      }
      TORCH_CHECK(total < INT32_MAX, "too many tile-Gaussian intersections (", total, ")");
      bins.offsets[n_tiles] = (int32_t)total;
      bins.ids.resize(total);
    }
    for (int64_t k = lo; k < hi; ++k) {
      const int32_t* r = ranges + 4 * k;
      for (int ty = r[2]; ty < r[3]; ++ty)
        for (int tx = r[0]; tx < r[1]; ++tx) bins.ids[cnt[ty * tiles_x + tx]++] = (int32_t)k;
    }
  }
  return bins;
}

// Per-tile copy of the Gaussians' data, structure-of-arrays, so the lane loops read
// contiguously, plus for each Gaussian the tile rows [row0, row1) it can reach.
struct TileData {
  std::vector<float> x, y, a, b, c, o, r, g, bl, z, pmin;
  std::vector<int32_t> row0, row1;
  // Pixel centres of the tile: rows y0 + 0.5 .. y0 + rows - 0.5, columns cx0 .. cx1.
  void load(const int32_t* ids, int n, const Packed* P, int y0, int rows, float cx0, float cx1) {
    for (auto* v : {&x, &y, &a, &b, &c, &o, &r, &g, &bl, &z, &pmin}) v->resize(n);
    row0.resize(n);
    row1.resize(n);
    const float lo_y = (float)y0 + 0.5f;
    for (int k = 0; k < n; ++k) {
      if (k + 12 < n) __builtin_prefetch(&P[ids[k + 12]]);  // a tile's list jumps through P
      const Packed& p = P[ids[k]];
      x[k] = p.x;
      y[k] = p.y;
      a[k] = p.a;
      b[k] = p.b;
      c[k] = p.c;
      o[k] = p.o;
      r[k] = p.r;
      g[k] = p.g;
      bl[k] = p.bl;
      z[k] = p.z;
      pmin[k] = p.pmin;
      // Nothing in this tile can reach alpha 1/255 (a pixel of margin on top of the bound's):
      // skipping it changes no pixel, forward or backward.
      if (p.dymax < 0.f || p.x + p.dxmax + 1.f < cx0 || p.x - p.dxmax - 1.f > cx1) {
        row0[k] = row1[k] = 0;
        continue;
      }
      const float f0 = std::ceil(p.y - p.dymax - lo_y - 1e-3f), f1 = std::floor(p.y + p.dymax - lo_y + 1e-3f);
      row0[k] = (int32_t)std::min(std::max(f0, 0.f), (float)rows);
      row1[k] = (int32_t)std::min(std::max(f1 + 1.f, 0.f), (float)rows);
    }
  }
};

// The pixel loops work on one tile row segment at a time: LANES pixels, 16 with AVX-512, 8 with
// AVX, 4 otherwise (the build's native width; wider vectors than the ISA has are expanded
// piecewise, ~5x slower). A tile row is SEGS segments; segment s of a tile is row s / SEGS,
// columns (s % SEGS) * LANES + l. Every per-pixel formula is written once, as a kernel over one
// value type, and run either on a whole native vector (SHARPSPLAT_SIMD=1, GCC/Clang vector
// extensions) or lane by lane on plain floats (SHARPSPLAT_SIMD=0, the portable scalar path).
// Both run the same float operations per pixel in the same order, and the horizontal sums
// follow the same tree, so the two builds give bitwise the same images and gradients.
constexpr int SEGS = TILE / LANES;
constexpr int MAXSEG = TILE * SEGS;

// One Gaussian as the pixel kernels see it.
struct GK {
  float x, y, a, b, c, o;
};

// The one formula for the power of Gaussian g at a pixel (or segment) column px, on the row
// with dy = g.y - py, and from it G = exp(power) and alpha (unclamped) oa = o G; shared by
// forward and backward so both make the same skip decisions bit for bit.
template <class F>
static inline F px_power(const GK& g, F px, float dy, F& dx) {
  dx = g.x - px;
  return -0.5f * (g.a * dx * dx + g.c * dy * dy) - g.b * dx * dy;
}
template <class F>
static inline F px_alpha(const GK& g, F power, F& oa) {
  F G = vexp(power);
  oa = g.o * G;
  return G;
}

template <class F>
static inline auto px_valid(F power, F al) { return msk(power <= 0.f) & msk(al >= ALPHA_MIN); }

// Segment px's dx and power on the row at dy, and which halves of it have a pixel that can
// pass px_valid (power at least pmin): bit 0 the first half, bit 1 the second (`halves`).
// A segment without one is skipped whole, exactly (no lane would change), and without its
// exp; one with a single such half runs the pixel kernels on that half (`lanewise_half`).
static inline int seg_power(const GK& g, const vf& px, float dy, float pmin, vf& dx, vf& power) {
  vi reach;
  lanewise(
      [&](auto px, auto& dx, auto& power, auto& reach) {
        power = px_power(g, px, dy, dx);
        reach = msk(power >= pmin);
      },
      px, dx, power, reach);
  return halves(reach);
}

// Run kernel k on the whole segment (part 3) or on the one half a Gaussian reaches (part 1:
// the first, 2: the second).
template <class K, class... A>
__attribute__((always_inline)) static inline void lanewise_part(int part, K&& k, A&&... a) {
  if constexpr (HALVES) {
    if (part != 3) {
      lanewise_half(part >> 1, k, std::forward<A>(a)...);
      return;
    }
  }
  lanewise(k, std::forward<A>(a)...);
}

}  // namespace

// -> image [H,W,3], alpha [H,W,1], depth [H,W,1], tile offsets, tile ids, last [H*W] (number of
// list entries up to and including each pixel's last contributor), T_final [H*W], the depth
// order [V] and the packed records [V, 16] (for the backward, which reads the same ones)
std::vector<at::Tensor> rasterize_forward(at::Tensor means2d, at::Tensor conics, at::Tensor colors,
                                          at::Tensor opacities, at::Tensor depths, at::Tensor radii,
                                          at::Tensor rects, int64_t width, int64_t height,
                                          at::Tensor background, double alpha_max) {
  const int64_t N = means2d.size(0);
  const int W = (int)width, H = (int)height;
  const int tiles_x = (W + TILE - 1) / TILE, tiles_y = (H + TILE - 1) / TILE;
  auto f32 = at::TensorOptions().dtype(at::kFloat);
  auto i32 = at::TensorOptions().dtype(at::kInt);
  auto image = at::empty({H, W, 3}, f32);
  auto alpha = at::empty({H, W, 1}, f32);
  auto depth = at::empty({H, W, 1}, f32);
  auto last = at::empty({(int64_t)H * W}, i32);
  auto tfinal = at::empty({(int64_t)H * W}, f32);
  std::vector<int32_t> sorted = depth_order(depths.data_ptr<float>(), radii.data_ptr<int32_t>(), N);
  const int64_t V = (int64_t)sorted.size();
  const float* m2 = means2d.data_ptr<float>();
  const float* con = conics.data_ptr<float>();
  const float* col = colors.data_ptr<float>();
  const float* op = opacities.data_ptr<float>();
  const float* dep = depths.data_ptr<float>();
  const float* bgp = background.data_ptr<float>();
  const float bg[3] = {bgp[0], bgp[1], bgp[2]};
  const float amax = (float)alpha_max;
  float* oimg = image.data_ptr<float>();
  float* oa = alpha.data_ptr<float>();
  float* od = depth.data_ptr<float>();
  int32_t* olast = last.data_ptr<int32_t>();
  float* oT = tfinal.data_ptr<float>();
  float lane[LANES];
  for (int l = 0; l < LANES; ++l) lane[l] = (float)l + 0.5f;
  // Reused across calls (no fresh pages to fault in). thread_local belongs to the calling
  // thread: the parallel regions below must use these pointers, never the names.
  // Returned to the caller for the backward, which reads the same records (no second pack).
  static_assert(sizeof(Packed) == 64, "Packed is one cache line");
  auto packed = at::empty({V, PACKED_FLOATS}, f32);
  std::vector<int32_t> ranges((size_t)4 * V);
  pack(reinterpret_cast<Packed*>(packed.data_ptr<float>()), ranges.data(), sorted.data(), V, m2, con, col, op, dep,
       rects.data_ptr<int32_t>());
  const Packed* P = reinterpret_cast<const Packed*>(packed.data_ptr<float>());
  Bins bins = bin_tiles(std::move(sorted), ranges.data(), tiles_x, tiles_y);

#pragma omp parallel num_threads(at::get_num_threads())
  {
    TileData td;
#pragma omp for schedule(dynamic, 1)
    for (int tile = 0; tile < tiles_x * tiles_y; ++tile) {
      const int tx = tile % tiles_x, ty = tile / tiles_x;
      const int start = bins.offsets[tile], n = bins.offsets[tile + 1] - start;
      const int xb = tx * TILE, y0 = ty * TILE, rows = std::min(H - y0, TILE);
      td.load(bins.ids.data() + start, n, P, y0, rows, (float)xb + 0.5f, (float)std::min(xb + TILE, W) - 0.5f);
      vf PX[SEGS];
      vi inside[SEGS];
      for (int q = 0; q < SEGS; ++q)
        for (int l = 0; l < LANES; ++l) {
          PX[q][l] = lane[l] + (float)(xb + q * LANES);
          inside[q][l] = (xb + q * LANES + l < W) ? -1 : 0;
        }
      // Tile-major: each Gaussian visits the tile's segments (state for 256 pixels stays in L1).
      vf T[MAXSEG], Cr[MAXSEG], Cg[MAXSEG], Cb[MAXSEG], Cd[MAXSEG];
      vi lst[MAXSEG], alive[MAXSEG];
      bool seg_alive[MAXSEG];
      int n_alive = 0;
      for (int r = 0; r < rows * SEGS; ++r) {
        T[r] = splat(1.f);
        Cr[r] = Cg[r] = Cb[r] = Cd[r] = splat(0.f);
        lst[r] = splati(0);
        alive[r] = inside[r % SEGS];
        seg_alive[r] = any(alive[r]);  // a segment wholly right of the image never runs
        n_alive += seg_alive[r];
      }
      for (int k = 0; k < n && n_alive > 0; ++k) {
        const float cr = td.r[k], cg = td.g[k], cbl = td.bl[k], cz = td.z[k];
        const GK g{td.x[k], td.y[k], td.a[k], td.b[k], td.c[k], td.o[k]};
        const float pmin = td.pmin[k];
        for (int r = td.row0[k] * SEGS; r < td.row1[k] * SEGS; ++r) {
          if (!seg_alive[r]) continue;
          const float py = (float)(y0 + r / SEGS) + 0.5f;
          const float dy = g.y - py;
          vf sdx, spow;
          const int part = seg_power(g, PX[r % SEGS], dy, pmin, sdx, spow);
          if (!part) continue;
          vi stop = splati(0);  // a half pass sets its half only
          lanewise_part(
              part,
              [&](auto power, auto& T, auto& Cr, auto& Cg, auto& Cb, auto& Cd, auto& lst, auto& alive, auto& stop) {
                using F = std::decay_t<decltype(T)>;
                F al;
                px_alpha(g, power, al);
                al = sel(al < amax, al, bc<F>(amax));
                const auto valid = alive & px_valid(power, al);
                const F testT = T * (1.f - al);
                stop = valid & msk(testT < T_MIN);
                const auto contrib = valid & ~stop;
                const F w = sel(contrib, al * T, bc<F>(0.f));
                Cr += w * cr;
                Cg += w * cg;
                Cb += w * cbl;
                Cd += w * cz;
                T = sel(contrib, testT, T);
                lst = sel(contrib, bci<std::decay_t<decltype(lst)>>(k + 1), lst);
                alive &= ~stop;
              },
              std::as_const(spow), T[r], Cr[r], Cg[r], Cb[r], Cd[r], lst[r], alive[r], stop);
          if (any(stop) && !any(alive[r])) {
            seg_alive[r] = false;
            --n_alive;
          }
        }
      }
      for (int r = 0; r < rows * SEGS; ++r) {
        const int xs = xb + (r % SEGS) * LANES;
        for (int l = 0; l < LANES && xs + l < W; ++l) {
          const int64_t pix = (int64_t)(y0 + r / SEGS) * W + xs + l;
          const float t = T[r][l];
          oimg[3 * pix] = Cr[r][l] + t * bg[0];
          oimg[3 * pix + 1] = Cg[r][l] + t * bg[1];
          oimg[3 * pix + 2] = Cb[r][l] + t * bg[2];
          const float acc = 1.f - t;
          oa[pix] = acc;
          od[pix] = acc > 0.f ? Cd[r][l] / acc : 0.f;
          olast[pix] = lst[r][l];
          oT[pix] = t;
        }
      }
    }
  }
  auto offsets = at::from_blob(bins.offsets.data(), {(int64_t)bins.offsets.size()}, i32).clone();
  auto ids = at::from_blob(bins.ids.data(), {(int64_t)bins.ids.size()}, i32).clone();
  auto order = at::from_blob(bins.order.data(), {(int64_t)bins.order.size()}, i32).clone();
  return {image, alpha, depth, offsets, ids, last, tfinal, order, packed};
}

// -> v_means2d [N,2], v_conics [N,3], v_colors [N,3], v_opacities [N], v_depths [N], and
// v_means2d_abs [N,2] (absgrad: the sum over pixels of |each pixel's dL/dmeans2d|; empty if not)
std::vector<at::Tensor> rasterize_backward(at::Tensor means2d, at::Tensor conics, at::Tensor colors,
                                           at::Tensor opacities, at::Tensor depths, int64_t width,
                                           int64_t height, at::Tensor background, double alpha_max,
                                           at::Tensor offsets, at::Tensor ids, at::Tensor order,
                                           at::Tensor packed, at::Tensor last, at::Tensor tfinal,
                                           at::Tensor depth_out,
                                           at::Tensor v_image,
                                           at::Tensor v_alpha, at::Tensor v_depth, bool absgrad) {
  const int64_t N = means2d.size(0);
  const int W = (int)width, H = (int)height;
  const int tiles_x = (W + TILE - 1) / TILE, tiles_y = (H + TILE - 1) / TILE;
  // Threads: torch's intra-op count. OpenMP's own count belongs to the calling thread and is
  // the logical CPUs until ATen first sets it there (physical cores, or torch.set_num_threads);
  // the gradients' sums depend on the team size, so the kernel asks torch rather than rely on
  // some ATen op having run on this thread first (in training one always has).
  const int nt = at::get_num_threads();
  const int64_t V = order.numel();  // visible Gaussians, in depth order
  const int32_t* pord = order.data_ptr<int32_t>();
  // Per-thread gradient accumulators, reused across calls (fresh pages cost more than zeroing).
  // (thread_local belongs to the calling thread: parallel regions use the pointer `bufp`.)
  static thread_local std::vector<float> buf;
  buf.resize((size_t)nt * V * (absgrad ? 12 : 10));  // indexed by depth-sorted position
  float* bufp = buf.data();
  const float* bgp = background.data_ptr<float>();
  const float bg[3] = {bgp[0], bgp[1], bgp[2]};
  const float amax = (float)alpha_max;
  const int32_t* offs = offsets.data_ptr<int32_t>();
  const int32_t* pid = ids.data_ptr<int32_t>();
  const int32_t* plast = last.data_ptr<int32_t>();
  const float* pT = tfinal.data_ptr<float>();
  const float* pdo = depth_out.data_ptr<float>();
  // An empty gradient tensor stands for zeros (autograd passed None for an unused output).
  std::vector<float> zeros;
  if (v_image.numel() == 0 || v_alpha.numel() == 0 || v_depth.numel() == 0) zeros.assign((size_t)3 * W * H, 0.f);
  const float* gimg = v_image.numel() ? v_image.data_ptr<float>() : zeros.data();
  const float* galpha = v_alpha.numel() ? v_alpha.data_ptr<float>() : zeros.data();
  const float* gdepth = v_depth.numel() ? v_depth.data_ptr<float>() : zeros.data();
  float lane[LANES];
  for (int l = 0; l < LANES; ++l) lane[l] = (float)l + 0.5f;

  TORCH_CHECK(packed.numel() == V * PACKED_FLOATS, "rasterize_backward: packed records do not match the order");
  const Packed* P = reinterpret_cast<const Packed*>(packed.data_ptr<float>());

  auto f32 = at::TensorOptions().dtype(at::kFloat);
  auto v_means2d = at::zeros({N, 2}, f32);  // culled Gaussians keep zeros
  auto v_conics = at::zeros({N, 3}, f32);
  auto v_colors = at::zeros({N, 3}, f32);
  auto v_opac = at::zeros({N}, f32);
  auto v_depths = at::zeros({N}, f32);
  auto v_abs = at::zeros({absgrad ? N : 0, 2}, f32);

  // ABS (absgrad) is a compile-time switch, so the plain instantiation is the code it was
  // before absgrad existed (same float operations, bitwise the same gradients).
  auto run = [&](auto abs_tag) {
    constexpr bool ABS = decltype(abs_tag)::value;
    constexpr int NG = ABS ? 12 : 10;  // per-Gaussian slots: mx my a b c r g b o z (|mx| |my|)
    int team = nt;  // threads actually granted (only their buffers are zeroed and summed)
#pragma omp parallel num_threads(nt)
    {
      TileData td;
#pragma omp single nowait
      team = omp_get_num_threads();
      float* mybuf = bufp + (size_t)omp_get_thread_num() * V * NG;
      std::fill(mybuf, mybuf + (size_t)V * NG, 0.f);  // each thread writes only its own buffer
      // Static round-robin tiles: which thread sums which tile, and so the order of every
      // floating-point sum, is the same each run -> bitwise reproducible gradients for a given
      // thread count (dynamic scheduling made training runs drift apart by ~1e-3 in 40 steps).
#pragma omp for schedule(static, 1)
      for (int tile = 0; tile < tiles_x * tiles_y; ++tile) {
        const int tx = tile % tiles_x, ty = tile / tiles_x;
        const int start = offs[tile], n = offs[tile + 1] - start;
        if (n == 0) continue;
        const int xb = tx * TILE, y0 = ty * TILE, rows = std::min(H - y0, TILE);
        td.load(pid + start, n, P, y0, rows, (float)xb + 0.5f, (float)std::min(xb + TILE, W) - 0.5f);
        vf PX[SEGS];
        for (int q = 0; q < SEGS; ++q)
          for (int l = 0; l < LANES; ++l) PX[q][l] = lane[l] + (float)(xb + q * LANES);
        vf T[MAXSEG], Tf[MAXSEG], gR[MAXSEG], gG[MAXSEG], gB[MAXSEG], gD[MAXSEG], gAb[MAXSEG];
        vf Sr[MAXSEG], Sg[MAXSEG], Sb[MAXSEG], Sd[MAXSEG];
        vi lst[MAXSEG];
        int row_kmax[MAXSEG];  // per segment
        int kmax = 0;
        for (int r = 0; r < rows * SEGS; ++r) {
          Sr[r] = Sg[r] = Sb[r] = Sd[r] = splat(0.f);
          row_kmax[r] = 0;
          const int xs = xb + (r % SEGS) * LANES;
          for (int l = 0; l < LANES; ++l) {
            if (xs + l >= W) {
              lst[r][l] = 0;
              T[r][l] = Tf[r][l] = 1.f;
              gR[r][l] = gG[r][l] = gB[r][l] = gD[r][l] = gAb[r][l] = 0.f;
              continue;
            }
            const int64_t pix = (int64_t)(y0 + r / SEGS) * W + xs + l;
            lst[r][l] = plast[pix];
            row_kmax[r] = std::max(row_kmax[r], (int)plast[pix]);
            T[r][l] = Tf[r][l] = pT[pix];
            gR[r][l] = gimg[3 * pix];
            gG[r][l] = gimg[3 * pix + 1];
            gB[r][l] = gimg[3 * pix + 2];
            const float acc = 1.f - pT[pix];
            // depth = D / A: dL/dD = g / A and an extra -g depth / A on dL/dA.
            gD[r][l] = acc > 0.f ? gdepth[pix] / acc : 0.f;
            const float gA = galpha[pix] - (acc > 0.f ? gdepth[pix] * pdo[pix] / acc : 0.f);
            // The background enters as T_final * bg: fold it into the alpha-output term.
            gAb[r][l] = gA - (gimg[3 * pix] * bg[0] + gimg[3 * pix + 1] * bg[1] + gimg[3 * pix + 2] * bg[2]);
          }
          kmax = std::max(kmax, row_kmax[r]);
        }
        // Back to front: transmittance in front of Gaussian k is recovered as T / (1 - alpha_k),
        // and S* hold the normalised colour/depth composited behind it.
        for (int k = kmax - 1; k >= 0; --k) {
          // The sums land at scattered positions of the buffer: fetch a few entries ahead.
          if (k >= 8) __builtin_prefetch(mybuf + (size_t)pid[start + k - 8] * NG, 1);
          const float cr = td.r[k], cg = td.g[k], cbl = td.bl[k], cz = td.z[k];
          const GK g{td.x[k], td.y[k], td.a[k], td.b[k], td.c[k], td.o[k]};
          const float ga = g.a, gb = g.b, gc = g.c, go = g.o, pmin = td.pmin[k];
          // per-Gaussian sums over the tile, by lane: mx my a b c r g b o z (|mx| |my|)
          // (12 slots either way: without ABS the last two are passed but never written, and a
          // half pass writes each argument back, so they must not alias acc[0 .. 9])
          vf acc[12];
          for (int j = 0; j < 12; ++j) acc[j] = splat(0.f);
          bool touched = false;
          for (int r = td.row0[k] * SEGS; r < td.row1[k] * SEGS; ++r) {
            if (k >= row_kmax[r]) continue;
            const float py = (float)(y0 + r / SEGS) + 0.5f;
            const float dy = g.y - py;
            vf dx, spow;
            const int part = seg_power(g, PX[r % SEGS], dy, pmin, dx, spow);
            if (!part) continue;
            vf G, oa, al;
            vi valid = splati(0);  // a half pass sets its half only
            lanewise_part(
                part,
                [&](auto power, auto lst, auto& G, auto& oa, auto& al, auto& valid) {
                  using F = std::decay_t<decltype(G)>;
                  G = px_alpha(g, power, oa);
                  al = sel(oa < amax, oa, bc<F>(amax));
                  valid = msk(bci<std::decay_t<decltype(lst)>>(k) < lst) & px_valid(power, al);
                },
                std::as_const(spow), std::as_const(lst[r]), G, oa, al, valid);
            if (!any(valid)) continue;
            touched = true;
            // a dx and b dx as px_power rounds them: in a whole pass the compiler reuses those
            // products (so a dx + b dy is not contracted into an FMA), and a half pass must see
            // the same expressions to give the same bits.
            vf adx, bdx;
            lanewise([&](auto dx, auto& adx, auto& bdx) { adx = ga * dx, bdx = gb * dx; }, std::as_const(dx), adx, bdx);
            lanewise_part(
                part,
                [&](auto dx, auto adx, auto bdx, auto G, auto oa, auto al, auto valid, auto& T, auto Tf, auto gR, auto gG, auto gB,
                    auto gD, auto gAb, auto& Sr, auto& Sg, auto& Sb, auto& Sd, auto& a_mx, auto& a_my, auto& a_a,
                    auto& a_b, auto& a_c, auto& a_r, auto& a_g, auto& a_bl, auto& a_o, auto& a_z, auto& a_ax,
                    auto& a_ay) {
                  using F = std::decay_t<decltype(dx)>;
                  const F om = 1.f - al;
                  const F Tb = T / om;
                  const F w = sel(valid, al * Tb, bc<F>(0.f));
                  a_r += w * gR;
                  a_g += w * gG;
                  a_bl += w * gB;
                  a_z += w * gD;
                  F dLda = Tb * (gR * (cr - Sr) + gG * (cg - Sg) + gB * (cbl - Sb) +
                                 gD * (cz - Sd)) +
                           gAb * Tf / om;
                  // alpha clamped at alpha_max passes no gradient (as autograd through min()).
                  dLda = sel(valid & msk(oa <= amax), dLda, bc<F>(0.f));
                  Sr = sel(valid, al * cr + om * Sr, Sr);
                  Sg = sel(valid, al * cg + om * Sg, Sg);
                  Sb = sel(valid, al * cbl + om * Sb, Sb);
                  Sd = sel(valid, al * cz + om * Sd, Sd);
                  T = sel(valid, Tb, T);
                  const F vpow = go * G * dLda;
                  a_o += G * dLda;
                  a_mx -= vpow * (adx + gb * dy);
                  a_my -= vpow * (gc * dy + bdx);
                  if constexpr (ABS) {  // |v x| = |v| |x| exactly; own expressions leave the above as is
                    const F avp = vabs(vpow);
                    a_ax += avp * vabs(adx + gb * dy);
                    a_ay += avp * vabs(gc * dy + bdx);
                  }
                  a_a -= 0.5f * vpow * dx * dx;
                  a_b -= vpow * dx * dy;
                  a_c -= 0.5f * vpow * dy * dy;
                },
                std::as_const(dx), adx, bdx, std::as_const(G), std::as_const(oa), std::as_const(al), std::as_const(valid),
                T[r], std::as_const(Tf[r]), std::as_const(gR[r]), std::as_const(gG[r]), std::as_const(gB[r]),
                std::as_const(gD[r]), std::as_const(gAb[r]), Sr[r], Sg[r], Sb[r], Sd[r],
                acc[0], acc[1], acc[2], acc[3], acc[4], acc[5], acc[6], acc[7], acc[8], acc[9], acc[10], acc[11]);
          }
          if (!touched) continue;
          add_hsums<NG>(mybuf + (size_t)pid[start + k] * NG, acc);  // position in depth order
        }
      }
    }
    float *o2 = v_means2d.data_ptr<float>(), *oc = v_conics.data_ptr<float>(), *ocl = v_colors.data_ptr<float>();
    float *oo = v_opac.data_ptr<float>(), *oz = v_depths.data_ptr<float>();
    float* oab = v_abs.data_ptr<float>();
#pragma omp parallel for schedule(static) if (V > 20000)
    for (int64_t s = 0; s < V; ++s) {
      float g[NG] = {0};
      for (int t = 0; t < team; ++t) {
        const float* b = bufp + ((size_t)t * V + s) * NG;
        for (int k = 0; k < NG; ++k) g[k] += b[k];
      }
      const int64_t i = pord[s];
      o2[2 * i] = g[0];
      o2[2 * i + 1] = g[1];
      oc[3 * i] = g[2];
      oc[3 * i + 1] = g[3];
      oc[3 * i + 2] = g[4];
      ocl[3 * i] = g[5];
      ocl[3 * i + 1] = g[6];
      ocl[3 * i + 2] = g[7];
      oo[i] = g[8];
      oz[i] = g[9];
      if constexpr (ABS) {
        oab[2 * i] = g[10];
        oab[2 * i + 1] = g[11];
      }
    }
  };
  if (absgrad)
    run(std::true_type{});
  else
    run(std::false_type{});
  return {v_means2d, v_conics, v_colors, v_opac, v_depths, v_abs};
}

// ---------------------------------------------------------------------------------------------
// Input values, in one parallel region: bit i = tensors[i] has NaN/inf, 1<<8 negative scale, 1<<9 opacity
// outside [0, 1], 1<<10 zero quaternion. Tensors: means, quats, scales, opacities, colours,
// viewmat, K, background (float32, contiguous; validated shapes).
// ---------------------------------------------------------------------------------------------

namespace {
// Whether x[lo .. hi) are all finite. x - x is 0 for a finite float and NaN for inf or NaN, and
// a flat loop without an early exit vectorises (std::isfinite over short rows did not).
static inline bool all_finite(const float* x, int64_t lo, int64_t hi) {
  int bad = 0;
  for (int64_t k = lo; k < hi; ++k) bad |= !(x[k] - x[k] == 0.f);
  return bad == 0;
}
}  // namespace

int64_t check_values(std::vector<at::Tensor> ts) {
  // An optional 9th tensor: the higher SH coefficients [N, R, 3] of split colours (a NaN
  // there is reported as one in the colours, bit 4).
  TORCH_CHECK(ts.size() == 8 || ts.size() == 9, "check_values expects 8 or 9 tensors");
  const int64_t N = ts[0].size(0);
  const int nts = (int)ts.size();
  const float* p[9];
  int64_t len[9];
  for (int t = 0; t < nts; ++t) p[t] = ts[t].data_ptr<float>(), len[t] = ts[t].numel();
  const float* s = p[2];
  const float* o = p[3];
  const float* q = p[1];
  int64_t flags = 0;
  // One parallel region (each one costs a wake-up and a barrier): every thread checks its
  // share of each tensor and of the Gaussians.
#pragma omp parallel reduction(| : flags) if (N > 20000)
  {
    const int t = omp_get_thread_num(), nth = omp_get_num_threads();
    for (int j = 0; j < nts; ++j)
      if (!all_finite(p[j], len[j] * t / nth, len[j] * (t + 1) / nth)) flags |= int64_t(1) << (j == 8 ? 4 : j);
    int neg = 0, out = 0, zero = 0;
    for (int64_t i = N * t / nth; i < N * (t + 1) / nth; ++i) {
      neg |= (s[3 * i] < 0.f) | (s[3 * i + 1] < 0.f) | (s[3 * i + 2] < 0.f);
      out |= (o[i] < 0.f) | (o[i] > 1.f);
      const float* qi = q + 4 * i;
      zero |= qi[0] * qi[0] + qi[1] * qi[1] + qi[2] * qi[2] + qi[3] * qi[3] == 0.f;  // as norm()
    }
    flags |= (int64_t)neg << 8 | (int64_t)out << 9 | (int64_t)zero << 10;
  }
  return flags;
}

TORCH_LIBRARY(TORCH_EXTENSION_NAME, m) {
  m.def("check_values", &check_values);
  m.def("project_forward", &project_forward);
  m.def("project_backward", &project_backward);
  m.def("sh_forward", &sh_forward);
  m.def("sh_backward", &sh_backward);
  m.def("rasterize_forward", &rasterize_forward);
  m.def("rasterize_backward", &rasterize_backward);
}
