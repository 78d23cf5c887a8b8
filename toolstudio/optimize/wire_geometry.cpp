// The optimiser's wire geometry between its model calls, each the same bits as its numpy / OpenCV
// definition (the fallback where this does not build). Built and loaded by
// toolstudio/optimize/wire_geometry.py.
//
// ts_clearance: the start screens' gap between an object and the arm + wire at many poses, the
// arithmetic of `collision.clearance_groups` float operation for float operation, compiled with
// -ffp-contract=off (no fused multiply-adds: numpy rounds every product) and without -ffast-math
// (no reassociation); sines and cosines stay numpy's. Why: numpy spent ≈ 1 µs of call overhead and
// several ns per element on each of ≈ 20 passes over (poses × segments) temporaries.
//
// ts_clean: `imaging.clean_and_resize` of a 0/255 wire drawing (closing, opening, INTER_AREA at a
// whole factor, the coverage threshold) in integers: binary morphology is a max / min over the
// structuring element's taps within the image (OpenCV's constant border never wins), and the
// resize of a 0/255 block is a function of how many of its pixels are set (`keep`, from OpenCV).

#include <math.h>
#include <string.h>

#include <vector>

namespace {

// Distance of p to the segment a–b: `collision._distance_xy`, in its order of operations.
inline double segment_distance(double px, double py, double ax, double ay, double bx, double by) {
  const double abx = bx - ax, aby = by - ay;
  double denom = abx * abx + aby * aby;
  denom = denom >= 1e-18 ? denom : 1e-18;  // np.maximum(…, 1e-18) (no NaN here)
  double t = ((px - ax) * abx + (py - ay) * aby) / denom;
  t = t >= 0.0 ? t : 0.0;  // np.clip(…, 0, 1)
  t = t <= 1.0 ? t : 1.0;
  const double dx = px - (ax + t * abx), dy = py - (ay + t * aby);
  return sqrt(dx * dx + dy * dy);
}

struct Arm {
  int n;                  // joints
  const double* lengths;  // (n,)
  double bx, by;          // base
};

// Least (distance − link radius) over the links at one pose; the tip into tip_x, tip_y.
// joint_positions: cumulative sums of −sin φ·ℓ and cos φ·ℓ, then + base.
double arm_gap(const Arm& arm, const double* sin_phi, const double* cos_phi, double px, double py,
               double link_r, double* tip_x, double* tip_y) {
  double ax = arm.bx, ay = arm.by, sx = 0.0, sy = 0.0, best = INFINITY;
  for (int j = 0; j < arm.n; ++j) {
    const double tx = -sin_phi[j] * arm.lengths[j], ty = cos_phi[j] * arm.lengths[j];
    sx = j == 0 ? tx : sx + tx;
    sy = j == 0 ? ty : sy + ty;
    const double bx = sx + arm.bx, by = sy + arm.by;
    const double d = segment_distance(px, py, ax, ay, bx, by) - link_r;
    best = d < best ? d : best;
    ax = bx;
    ay = by;
  }
  *tip_x = ax;
  *tip_y = ay;
  return best;
}

// Least (distance − wire radius) over a wire's segments, its points q (k, 2) in the tool frame
// turned by (c, s) and moved to the tip: `collision._wire_gaps`.
double wire_gap(const double* q, int k, double c, double s, double tip_x, double tip_y, double px,
                double py, double wire_r) {
  double best = INFINITY;
  double ax = tip_x + c * q[0] - s * q[1], ay = tip_y + s * q[0] + c * q[1];
  for (int i = 1; i < k; ++i) {
    const double bx = tip_x + c * q[2 * i] - s * q[2 * i + 1];
    const double by = tip_y + s * q[2 * i] + c * q[2 * i + 1];
    const double d = segment_distance(px, py, ax, ay, bx, by) - wire_r;
    best = d < best ? d : best;
    ax = bx;
    ay = by;
  }
  return best;
}

// Images live in frames of `pad` pixels around them, row length w + 2·pad.
void set_border(unsigned char* f, int h, int w, int pad, unsigned char v) {
  const int fw = w + 2 * pad;
  memset(f, v, static_cast<size_t>(pad) * fw);
  memset(f + static_cast<size_t>(h + pad) * fw, v, static_cast<size_t>(pad) * fw);
  for (int i = pad; i < h + pad; ++i) {
    memset(f + i * fw, v, pad);
    memset(f + i * fw + pad + w, v, pad);
  }
}

bool is_cross(const int* taps, int n_taps) {
  static const int kCross[10] = {-1, 0, 0, -1, 0, 0, 0, 1, 1, 0};
  return n_taps == 5 && memcmp(taps, kCross, sizeof kCross) == 0;
}

// dst = the max (dilate) or min (erode) of src over the taps (dy, dx), taps outside the image
// left out: src's frame is first set to the value that never wins (OpenCV's constant border).
void morph(unsigned char* src, int h, int w, const int* taps, int n_taps, int pad, bool dilate,
           unsigned char* dst) {
  const int fw = w + 2 * pad;
  set_border(src, h, w, pad, dilate ? 0 : 255);
  if (pad >= 1 && is_cross(taps, n_taps)) {  // the 3 × 3 ellipse: five taps in one pass a row
    for (int i = 0; i < h; ++i) {
      const unsigned char* mid = src + (i + pad) * fw + pad;
      const unsigned char* up = mid - fw;
      const unsigned char* down = mid + fw;
      unsigned char* out = dst + (i + pad) * fw + pad;
      if (dilate) {
        for (int j = 0; j < w; ++j) {
          unsigned char v = mid[j];
          v = mid[j - 1] > v ? mid[j - 1] : v;
          v = mid[j + 1] > v ? mid[j + 1] : v;
          v = up[j] > v ? up[j] : v;
          out[j] = down[j] > v ? down[j] : v;
        }
      } else {
        for (int j = 0; j < w; ++j) {
          unsigned char v = mid[j];
          v = mid[j - 1] < v ? mid[j - 1] : v;
          v = mid[j + 1] < v ? mid[j + 1] : v;
          v = up[j] < v ? up[j] : v;
          out[j] = down[j] < v ? down[j] : v;
        }
      }
    }
    return;
  }
  for (int t = 0; t < n_taps; ++t) {
    const int dy = taps[2 * t], dx = taps[2 * t + 1];
    for (int i = 0; i < h; ++i) {
      const unsigned char* in = src + (i + pad + dy) * fw + pad + dx;
      unsigned char* out = dst + (i + pad) * fw + pad;
      if (t == 0) {
        memcpy(out, in, w);
      } else if (dilate) {
        for (int j = 0; j < w; ++j) out[j] = in[j] > out[j] ? in[j] : out[j];
      } else {
        for (int j = 0; j < w; ++j) out[j] = in[j] < out[j] ? in[j] : out[j];
      }
    }
  }
}

}  // namespace

extern "C" {

// mask (h, w) of 0/255, h and w whole multiples of `block`: closing then opening by the taps
// (n_taps (dy, dx) pairs, at most `pad` from the anchor), then each block's count of set pixels
// through keep (block² + 1,) into out (h/block, w/block) with row stride `stride`.
void ts_clean(const unsigned char* mask, int h, int w, const int* taps, int n_taps, int pad,
              int block, const unsigned char* keep, unsigned char* out, int stride) {
  // kept per thread between calls: warm, and no allocation per wire
  thread_local std::vector<unsigned char> frames, sums;
  const int fw = w + 2 * pad;
  const size_t n = static_cast<size_t>(h + 2 * pad) * fw;
  frames.resize(2 * n);
  sums.resize(w);
  unsigned char *a = frames.data(), *b = a + n, *sum = sums.data();  // (no TLS look-ups below)
  for (int i = 0; i < h; ++i) memcpy(a + (i + pad) * fw + pad, mask + i * w, w);
  morph(a, h, w, taps, n_taps, pad, true, b);   // closing: dilate,
  morph(b, h, w, taps, n_taps, pad, false, a);  // erode;
  morph(a, h, w, taps, n_taps, pad, false, b);  // opening: erode,
  morph(b, h, w, taps, n_taps, pad, true, a);   // dilate
  for (int bi = 0; bi < h / block; ++bi) {  // set pixels per column of a block row (≤ 255)
    memset(sum, 0, w);
    for (int i = 0; i < block; ++i) {
      const unsigned char* row = a + (bi * block + i + pad) * fw + pad;
      for (int j = 0; j < w; ++j) sum[j] += row[j] >> 7;  // 255 → 1
    }
    for (int bj = 0; bj < w / block; ++bj) {
      int count = 0;
      for (int j = 0; j < block; ++j) count += sum[bj * block + j];
      out[bi * stride + bj] = keep[count];
    }
  }
}

// rows poses: object p (rows, 2); sin φ, cos φ (rows, n) of the cumulative joint angles; c, s
// of the tool frame's angle, row r's at [r · cs_stride] (a column of sin φ, cos φ where that is
// the same angle); wire (rows,) an index into the wires (−1: none), whose points
// lie at points[2·offsets[w] …] with offsets (wires + 1,), and reach (wires,) their farthest
// point from the mount. floor (rows,) or null: with it, a wire surely farther than the floor
// (`collision._maybe_near`) is not measured. radii: link, wire, object, and the `SURE` slack.
void ts_clearance(int rows, int n, const double* lengths, double bx, double by, const double* p,
                  const double* sin_phi, const double* cos_phi, const double* c, const double* s,
                  int cs_stride, const int* wire, const double* points, const int* offsets, const double* reach,
                  const double* floor, const double* radii, double* out) {
  const Arm arm{n, lengths, bx, by};
  const double link_r = radii[0], wire_r = radii[1], obj_r = radii[2], sure = radii[3];
  const double both = wire_r + obj_r;
  for (int r = 0; r < rows; ++r) {
    const double px = p[2 * r], py = p[2 * r + 1];
    double tip_x, tip_y;
    double gap = arm_gap(arm, sin_phi + r * n, cos_phi + r * n, px, py, link_r, &tip_x, &tip_y);
    const int w = wire[r];
    if (w >= 0) {
      bool near = true;
      if (floor != nullptr) {
        const double dx = px - tip_x, dy = py - tip_y;
        near = sqrt(dx * dx + dy * dy) - reach[w] - both <= floor[r] + sure;
      }
      if (near) {
        const int k = offsets[w + 1] - offsets[w];
        const double dw = wire_gap(points + 2 * offsets[w], k, c[r * cs_stride],
                                   s[r * cs_stride], tip_x, tip_y, px, py, wire_r);
        gap = dw < gap ? dw : gap;
      }
    }
    out[r] = gap - obj_r;
  }
}

}  // extern "C"
