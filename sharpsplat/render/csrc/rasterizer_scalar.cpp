// SharpSplat CPU rasterizer, the portable scalar build: the same code as rasterizer.cpp with the
// pixel loops run lane by lane on plain floats (no vector extensions or intrinsics in them).
// Built as its own extension when SHARPSPLAT_SIMD=0 (see sharpsplat/render/cpu.py).
#define SHARPSPLAT_SIMD 0
#include "rasterizer_impl.h"
