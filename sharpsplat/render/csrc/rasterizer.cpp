// SharpSplat CPU rasterizer, the SIMD build (the default): the pixel loops run on native
// GCC/Clang vectors. Everything is in rasterizer_impl.h; rasterizer_scalar.cpp builds the same
// code with portable scalar pixel loops (SHARPSPLAT_SIMD=0), as a separate extension.
#define SHARPSPLAT_SIMD 1
#include "rasterizer_impl.h"
