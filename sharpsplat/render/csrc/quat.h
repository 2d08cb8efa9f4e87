// Rotation from a unit quaternion (w, x, y, z) and the gradient back through it, including
// the normalisation q / |q|: shared by the 3DGS projection (rasterizer_impl.h) and the 2DGS
// surfel setup (surfel.cpp), so both kernels differentiate rotations with the same float
// operations.
#pragma once

#include <cmath>

namespace quat {

// r[i][j]: the rotation matrix of the unit quaternion (w, x, y, z).
static inline void to_rot(float w, float x, float y, float z, float r[3][3]) {
  r[0][0] = 1 - 2 * (y * y + z * z);
  r[0][1] = 2 * (x * y - w * z);
  r[0][2] = 2 * (x * z + w * y);
  r[1][0] = 2 * (x * y + w * z);
  r[1][1] = 1 - 2 * (x * x + z * z);
  r[1][2] = 2 * (y * z - w * x);
  r[2][0] = 2 * (x * z - w * y);
  r[2][1] = 2 * (y * z + w * x);
  r[2][2] = 1 - 2 * (x * x + y * y);
}

// dL/dq of the quaternion q = qnorm * qn (qn unit) from G = dL/d(rotation of qn).
static inline void backward(const float qn[4], float qnorm, const float G[3][3], float out[4]) {
  const float w = qn[0], x = qn[1], y = qn[2], z = qn[3];
  float g[4];
  g[0] = 2.f * (-z * G[0][1] + y * G[0][2] + z * G[1][0] - x * G[1][2] - y * G[2][0] + x * G[2][1]);
  g[1] = 2.f * (y * G[0][1] + z * G[0][2] + y * G[1][0] - 2.f * x * G[1][1] - w * G[1][2] + z * G[2][0] +
                w * G[2][1] - 2.f * x * G[2][2]);
  g[2] = 2.f * (-2.f * y * G[0][0] + x * G[0][1] + w * G[0][2] + x * G[1][0] + z * G[1][2] - w * G[2][0] +
                z * G[2][1] - 2.f * y * G[2][2]);
  g[3] = 2.f * (-2.f * z * G[0][0] - w * G[0][1] + x * G[0][2] + w * G[1][0] - 2.f * z * G[1][1] + y * G[1][2] +
                x * G[2][0] + y * G[2][1]);
  const float dot = qn[0] * g[0] + qn[1] * g[1] + qn[2] * g[2] + qn[3] * g[3];
  for (int k = 0; k < 4; ++k) out[k] = (g[k] - qn[k] * dot) / qnorm;
}

}  // namespace quat
