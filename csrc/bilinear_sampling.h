// Where a point samples a [H, W] grid: the in-bounds neighbours and their weights.
//
// Shared by the CPU and CUDA kernels of bilinear_gather so that both compute the same
// thing. Coordinates are in cell units, column (W) first; cell (r, c) holds its value at
// (c + 0.5, r + 0.5), which is grid_sample(align_corners=False) after normalising by W and H.
#pragma once

#include <cmath>
#include <cstdint>

#include "common.h"

namespace pillar_ext {

enum class SampleMode : int { kBilinear = 0, kNearest = 1 };

// Up to four (offset, weight) taps; offset = y * stride_h + x * stride_w of an in-bounds
// cell. Out-of-bounds neighbours are left out (they contribute zero), as in grid_sample's
// zeros padding. A non-finite coordinate gives finite == false: the caller writes NaN.
template <typename acc_t>
struct Taps {
  int64_t offset[4];
  acc_t weight[4];
  int count;
  bool finite;
};

template <typename acc_t>
PILLAR_HOST_DEVICE PILLAR_INLINE bool is_finite_value(acc_t v) {
  // v - v is 0 for finite v and NaN for +-inf and NaN; written without std::isfinite so that
  // the same code compiles for host and device.
  return (v - v) == acc_t(0);
}

template <typename acc_t>
PILLAR_HOST_DEVICE PILLAR_INLINE Taps<acc_t> sample_taps(acc_t x, acc_t y, int64_t height,
                                                         int64_t width, int64_t stride_h,
                                                         int64_t stride_w, SampleMode mode) {
  Taps<acc_t> taps;
  taps.count = 0;
  taps.finite = is_finite_value(x) && is_finite_value(y);
  if (!taps.finite) return taps;
  // Position in "cell-centre" units: cell c is at ix == c.
  const acc_t ix = x - acc_t(0.5);
  const acc_t iy = y - acc_t(0.5);
  const acc_t w_max = acc_t(width - 1);
  const acc_t h_max = acc_t(height - 1);
  if (mode == SampleMode::kNearest) {
    // Round half to even, as grid_sample's nearbyint in the default rounding mode.
#if defined(__CUDA_ARCH__)
    const acc_t rx = rint(ix), ry = rint(iy);
#else
    const acc_t rx = std::nearbyint(ix), ry = std::nearbyint(iy);
#endif
    // Compared as floats first, so that far-away positions never overflow an integer.
    if (rx >= acc_t(0) && rx <= w_max && ry >= acc_t(0) && ry <= h_max) {
      taps.offset[0] = static_cast<int64_t>(ry) * stride_h + static_cast<int64_t>(rx) * stride_w;
      taps.weight[0] = acc_t(1);
      taps.count = 1;
    }
    return taps;
  }
  // Bilinear: some neighbour is inside only when ix in [-1, W) and iy in [-1, H).
  if (!(ix >= acc_t(-1) && ix < acc_t(width) && iy >= acc_t(-1) && iy < acc_t(height))) {
    return taps;
  }
#if defined(__CUDA_ARCH__)
  const acc_t fx = floor(ix), fy = floor(iy);
#else
  const acc_t fx = std::floor(ix), fy = std::floor(iy);
#endif
  const int64_t x0 = static_cast<int64_t>(fx);
  const int64_t y0 = static_cast<int64_t>(fy);
  const acc_t tx = ix - fx;  // weight of the right column
  const acc_t ty = iy - fy;  // weight of the lower row
  const bool in_x0 = x0 >= 0, in_x1 = x0 + 1 < width;
  const bool in_y0 = y0 >= 0, in_y1 = y0 + 1 < height;
  const int64_t base = y0 * stride_h + x0 * stride_w;
  if (in_y0 && in_x0) {
    taps.offset[taps.count] = base;
    taps.weight[taps.count++] = (acc_t(1) - tx) * (acc_t(1) - ty);
  }
  if (in_y0 && in_x1) {
    taps.offset[taps.count] = base + stride_w;
    taps.weight[taps.count++] = tx * (acc_t(1) - ty);
  }
  if (in_y1 && in_x0) {
    taps.offset[taps.count] = base + stride_h;
    taps.weight[taps.count++] = (acc_t(1) - tx) * ty;
  }
  if (in_y1 && in_x1) {
    taps.offset[taps.count] = base + stride_h + stride_w;
    taps.weight[taps.count++] = tx * ty;
  }
  return taps;
}

}  // namespace pillar_ext
