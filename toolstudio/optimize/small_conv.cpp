// The Tool-Net's few-channel 3×3 stride-2 convolutions and their transposes (padding 1, output
// padding 1), NCHW float32, AVX2 + FMA. Built and loaded by toolstudio/optimize/kernels.py.
//
// Why by hand: with 1–16 channels at 64 → 8 px every PyTorch CPU kernel runs at 1–5 % of the FMA
// peak (im2col + a GEMM with 1–16 rows, or oneDNN's blocked layouts with their reorders). Here a
// stride-2 convolution reads its input split by pixel parity (four quarter-size planes, one zero
// row and column in front), so every one of the 9 taps is a contiguous vector load; a transposed
// convolution computes the four output parity classes (1, 2, 2 and 4 taps) side by side and
// interleaves them in registers while storing. Each output channel block × pixel vector tile keeps
// its accumulators in registers over all input channels. The gate fuses the elementwise step in
// front of the layer in the backward pass: x·[m > 0] (ReLU) or x·m·(1 − m) (Sigmoid). The deeper
// 16–64-channel layers at ≤ 16 px run channels innermost (ts_small_s2), and ts_stack runs a whole
// encoder or decoder a few images at a time.

#include <immintrin.h>
#include <stdlib.h>
#include <string.h>

namespace {

enum Gate { kNone = 0, kRelu = 1, kSigmoid = 2 };

// dst[i] = src[i] · gate'(m[i]): branch-free, so that the compiler vectorises it.
void gate_row(const float* src, const float* m, int gate, float* dst, int n) {
  if (gate == kRelu) {
    for (int i = 0; i < n; ++i) dst[i] = m[i] > 0.f ? src[i] : 0.f;
  } else if (gate == kSigmoid) {
    for (int i = 0; i < n; ++i) dst[i] = src[i] * m[i] * (1.f - m[i]);
  } else {
    for (int i = 0; i < n; ++i) dst[i] = src[i];
  }
}

enum Act { kLinear = 0, kReluAct = 1, kSigmoidAct = 2 };

// exp(x) for x in [-88, 88] (Cephes' expf: 2^n · a degree-7 polynomial in r, |r| ≤ ln 2 / 2).
inline __m256 exp_ps(__m256 x) {
  x = _mm256_min_ps(_mm256_max_ps(x, _mm256_set1_ps(-88.f)), _mm256_set1_ps(88.f));
  const __m256 n = _mm256_round_ps(_mm256_mul_ps(x, _mm256_set1_ps(1.44269504088896341f)),
                                   _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m256 r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693359375f), x);
  r = _mm256_fnmadd_ps(n, _mm256_set1_ps(-2.12194440e-4f), r);
  __m256 q = _mm256_set1_ps(1.9875691500e-4f);
  q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(1.3981999507e-3f));
  q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(8.3334519073e-3f));
  q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(4.1665795894e-2f));
  q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(1.6666665459e-1f));
  q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(5.0000001201e-1f));
  q = _mm256_fmadd_ps(q, _mm256_mul_ps(r, r), _mm256_add_ps(r, _mm256_set1_ps(1.f)));
  const __m256i e = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23);
  return _mm256_mul_ps(q, _mm256_castsi256_ps(e));
}

inline __m256 activate(__m256 v, int act) {
  if (act == kReluAct) return _mm256_max_ps(v, _mm256_setzero_ps());
  if (act == kSigmoidAct) {
    const __m256 one = _mm256_set1_ps(1.f);
    return _mm256_div_ps(one, _mm256_add_ps(one, exp_ps(_mm256_sub_ps(_mm256_setzero_ps(), v))));
  }
  return v;
}

float* scratch(long n) {
  void* p = aligned_alloc(32, ((n * sizeof(float) + 31) / 32) * 32);
  if (p) memset(p, 0, n * sizeof(float));
  return static_cast<float*>(p);
}

// ---- convolution: x (Cin, H, W) → out (Cout, H/2, W/2), w (Cout, Cin, 3, 3) ----------------

struct ConvPlan {
  int cin, cout, oh, ow, rs;  // rs: a parity plane's row stride (ow + 1, a zero column in front)
  long plane;                 // (oh + 1) · rs
};

// The four parity planes of every input channel: plane (py, px)[oy + 1][ox + 1] = x[2oy+py][2ox+px].
void split(const ConvPlan& p, const float* x, const float* m, int gate, float* s) {
  const int w = 2 * p.ow;
  float row[w];
  for (int c = 0; c < p.cin; ++c) {
    for (int y = 0; y < 2 * p.oh; ++y) {
      const long at = ((long)c * 2 * p.oh + y) * w;
      gate_row(x + at, m ? m + at : nullptr, gate, row, w);
      float* e = s + ((long)c * 4 + (y & 1) * 2) * p.plane + (y / 2 + 1) * p.rs + 1;
      float* o = e + p.plane;
      for (int ox = 0; ox < p.ow; ++ox) {
        e[ox] = row[2 * ox];
        o[ox] = row[2 * ox + 1];
      }
    }
  }
}

// Tap (ky, kx) reads plane (py, px) at offset (dy, dx): row 2oy − 1 + ky is odd for ky ≠ 1.
inline int tap_plane(int k) { return k == 1 ? 0 : 1; }
inline int tap_shift(int k) { return k == 0 ? -1 : 0; }

template <int MR, int NR>
void conv_tile(const ConvPlan& p, const float* s, const float* w, const float* b, float* out,
               int co, int v0, int act) {
  __m256 acc[MR][NR];
  for (int r = 0; r < MR; ++r) {
    const __m256 bias = _mm256_set1_ps(b ? b[co + r] : 0.f);
    for (int j = 0; j < NR; ++j) acc[r][j] = bias;
  }
  long at[NR];  // each pixel vector's (oy + 1, ox + 1) in a plane
  for (int j = 0; j < NR; ++j) {
    const int px = (v0 + j) * 8;
    at[j] = (long)(px / p.ow + 1) * p.rs + px % p.ow + 1;
  }
  for (int c = 0; c < p.cin; ++c) {
    const float* wc = w + ((long)co * p.cin + c) * 9;
    for (int ky = 0; ky < 3; ++ky) {
      for (int kx = 0; kx < 3; ++kx) {
        const float* pl = s + ((long)c * 4 + tap_plane(ky) * 2 + tap_plane(kx)) * p.plane +
                          tap_shift(ky) * p.rs + tap_shift(kx);
        __m256 v[NR];
        for (int j = 0; j < NR; ++j) v[j] = _mm256_loadu_ps(pl + at[j]);
        for (int r = 0; r < MR; ++r) {
          const __m256 wv = _mm256_broadcast_ss(wc + (long)r * p.cin * 9 + ky * 3 + kx);
          for (int j = 0; j < NR; ++j) acc[r][j] = _mm256_fmadd_ps(wv, v[j], acc[r][j]);
        }
      }
    }
  }
  const long hw = (long)p.oh * p.ow;
  for (int r = 0; r < MR; ++r)
    for (int j = 0; j < NR; ++j)
      _mm256_storeu_ps(out + (co + r) * hw + (v0 + j) * 8, activate(acc[r][j], act));
}

template <int MR>
void conv_rows(const ConvPlan& p, const float* s, const float* w, const float* b, float* out,
               int co, int act) {
  const int nv = p.oh * p.ow / 8;
  int v = 0;
  for (; v + 3 <= nv; v += 3) conv_tile<MR, 3>(p, s, w, b, out, co, v, act);
  for (; v < nv; ++v) conv_tile<MR, 1>(p, s, w, b, out, co, v, act);
}

void conv_image(const ConvPlan& p, const float* x, const float* m, int gate, const float* w,
                const float* b, float* out, float* s, int act) {
  split(p, x, m, gate, s);
  int co = 0;
  for (; co + 4 <= p.cout; co += 4) conv_rows<4>(p, s, w, b, out, co, act);
  for (; co < p.cout; ++co) conv_rows<1>(p, s, w, b, out, co, act);
}

// ---- transposed convolution: y (Cin, H, W) → out (Cout, 2H, 2W), w (Cin, Cout, 3, 3) ---------

struct DeconvPlan {
  int cin, cout, h, w, rs;  // rs = w + 1: a zero column (and a zero row) after the input
  long plane;               // (h + 1) · rs
};

void pad(const DeconvPlan& p, const float* y, const float* m, int gate, float* s) {
  for (int c = 0; c < p.cin; ++c) {
    for (int iy = 0; iy < p.h; ++iy) {
      const long row = ((long)c * p.h + iy) * p.w;
      gate_row(y + row, m ? m + row : nullptr, gate, s + c * p.plane + (long)iy * p.rs, p.w);
    }
  }
}

// out[2m + a][2n + b] for the 16 columns 2n0 … 2n0 + 15: the even and odd classes interleaved.
inline void store_pair(float* dst, __m256 even, __m256 odd) {
  const __m256 lo = _mm256_unpacklo_ps(even, odd), hi = _mm256_unpackhi_ps(even, odd);
  _mm256_storeu_ps(dst, _mm256_permute2f128_ps(lo, hi, 0x20));
  _mm256_storeu_ps(dst + 8, _mm256_permute2f128_ps(lo, hi, 0x31));
}

template <int NR>
void deconv_tile(const DeconvPlan& p, const float* s, const float* w, const float* b, float* out,
                 int co, int v0, int act) {
  // classes: 0 (even row, even column) 1 tap, 1 (even, odd) 2, 2 (odd, even) 2, 3 (odd, odd) 4
  __m256 acc[4][NR];
  const __m256 bias = _mm256_set1_ps(b ? b[co] : 0.f);
  for (int k = 0; k < 4; ++k)
    for (int j = 0; j < NR; ++j) acc[k][j] = bias;
  long at[NR];
  for (int j = 0; j < NR; ++j) {
    const int px = (v0 + j) * 8;
    at[j] = (long)(px / p.w) * p.rs + px % p.w;
  }
  for (int c = 0; c < p.cin; ++c) {
    const float* wc = w + ((long)c * p.cout + co) * 9;
    const __m256 w00 = _mm256_broadcast_ss(wc + 0), w01 = _mm256_broadcast_ss(wc + 1),
                 w02 = _mm256_broadcast_ss(wc + 2), w10 = _mm256_broadcast_ss(wc + 3),
                 w11 = _mm256_broadcast_ss(wc + 4), w12 = _mm256_broadcast_ss(wc + 5),
                 w20 = _mm256_broadcast_ss(wc + 6), w21 = _mm256_broadcast_ss(wc + 7),
                 w22 = _mm256_broadcast_ss(wc + 8);
    const float* pl = s + c * p.plane;
    for (int j = 0; j < NR; ++j) {
      const float* q = pl + at[j];
      const __m256 a = _mm256_loadu_ps(q), bb = _mm256_loadu_ps(q + 1);
      const __m256 cc = _mm256_loadu_ps(q + p.rs), d = _mm256_loadu_ps(q + p.rs + 1);
      acc[0][j] = _mm256_fmadd_ps(w11, a, acc[0][j]);
      acc[1][j] = _mm256_fmadd_ps(w10, bb, _mm256_fmadd_ps(w12, a, acc[1][j]));
      acc[2][j] = _mm256_fmadd_ps(w01, cc, _mm256_fmadd_ps(w21, a, acc[2][j]));
      acc[3][j] = _mm256_fmadd_ps(
          w00, d,
          _mm256_fmadd_ps(w02, cc, _mm256_fmadd_ps(w20, bb, _mm256_fmadd_ps(w22, a, acc[3][j]))));
    }
  }
  const long ow = 2L * p.w, hw = 4L * p.h * p.w;
  for (int j = 0; j < NR; ++j) {
    const int px = (v0 + j) * 8, m = px / p.w, n0 = px % p.w;
    float* dst = out + co * hw + (2L * m) * ow + 2L * n0;
    store_pair(dst, activate(acc[0][j], act), activate(acc[1][j], act));
    store_pair(dst + ow, activate(acc[2][j], act), activate(acc[3][j], act));
  }
}

void deconv_image(const DeconvPlan& p, const float* y, const float* m, int gate, const float* w,
                  const float* b, float* out, float* s, int act) {
  pad(p, y, m, gate, s);
  const int nv = p.h * p.w / 8;
  for (int co = 0; co < p.cout; ++co) {
    int v = 0;
    for (; v + 2 <= nv; v += 2) deconv_tile<2>(p, s, w, b, out, co, v, act);
    for (; v < nv; ++v) deconv_tile<1>(p, s, w, b, out, co, v, act);
  }
}

// ---- the small layers (≤ 8 × 8 px, 16–64 channels): channels innermost -----------------------
//
// With 4 × 4 or 2 × 2 px a pixel row is shorter than a vector, so these vectorise over output
// channels instead: a group of images is copied into zero-bordered planes (the gate fused),
// every output pixel of the group is a row of a GEMM whose K runs over its taps × input channels,
// and a 6-row × 16-channel tile of accumulators stays in registers (the weights repacked once per
// call to (tap, in, out)). The tile goes to an NHWC scratch, transposed to NCHW per image.

constexpr int kGroup = 8;  // images per repacked group (their planes stay in L1 / L2)
constexpr int kMR = 6;     // output pixels per register tile

struct SmallPlan {
  int cin, cout, h, w;  // the layer's input
  int oh, ow;           // its output
  int front;            // 1: the zero border in front (convolution), 0: behind (transpose)
  long plane;           // (h + 1) · (w + 1): one channel's zero-bordered plane
  long in_img;          // cin · plane floats per repacked image
};

struct Row {
  const float* a;  // the row's first tap in the repacked input
  float* dst;      // its cout outputs in the NHWC scratch
};

struct TapList {
  int n;
  int off[9];  // offsets from Row::a
  int tap[9];  // ky · 3 + kx: which packed weight block
};

// Every input channel into its own zero-bordered plane, gated: the tiles broadcast their inputs
// from these (a channel's stride is one plane), the border makes every tap a valid load.
void pack_planes(const SmallPlan& p, const float* x, const float* m, int gate, float* s) {
  const int pw = p.w + 1;
  for (int c = 0; c < p.cin; ++c) {
    for (int y = 0; y < p.h; ++y) {
      const long at = ((long)c * p.h + y) * p.w;
      gate_row(x + at, m ? m + at : nullptr, gate, s + c * p.plane + (long)(y + p.front) * pw + p.front, p.w);
    }
  }
}

// A register tile: kMR rows × 16 output channels, in named variables (GCC kept an array of
// accumulators on the stack, a store per FMA). The rows past the last write into `trash`.
void small_tile(const Row* rows, const TapList& t, const SmallPlan& p, const float* wp, int co,
                const float* b, int act) {
  const long plane = p.plane, cout = p.cout, step = (long)p.cin * p.cout;
  const int cin = p.cin, n_taps = t.n;
  const __m256 b0 = b ? _mm256_loadu_ps(b + co) : _mm256_setzero_ps();
  const __m256 b1 = b ? _mm256_loadu_ps(b + co + 8) : _mm256_setzero_ps();
  __m256 c00 = b0, c01 = b1, c10 = b0, c11 = b1, c20 = b0, c21 = b1;
  __m256 c30 = b0, c31 = b1, c40 = b0, c41 = b1, c50 = b0, c51 = b1;
  for (int k = 0; k < n_taps; ++k) {
    const float* wt = wp + t.tap[k] * step + co;
    const int off = t.off[k];
    const float *a0 = rows[0].a + off, *a1 = rows[1].a + off, *a2 = rows[2].a + off;
    const float *a3 = rows[3].a + off, *a4 = rows[4].a + off, *a5 = rows[5].a + off;
    for (int c = 0; c < cin; ++c, wt += cout) {
      const long q = c * plane;
      const __m256 w0 = _mm256_loadu_ps(wt), w1 = _mm256_loadu_ps(wt + 8);
      __m256 v = _mm256_broadcast_ss(a0 + q);
      c00 = _mm256_fmadd_ps(v, w0, c00), c01 = _mm256_fmadd_ps(v, w1, c01);
      v = _mm256_broadcast_ss(a1 + q);
      c10 = _mm256_fmadd_ps(v, w0, c10), c11 = _mm256_fmadd_ps(v, w1, c11);
      v = _mm256_broadcast_ss(a2 + q);
      c20 = _mm256_fmadd_ps(v, w0, c20), c21 = _mm256_fmadd_ps(v, w1, c21);
      v = _mm256_broadcast_ss(a3 + q);
      c30 = _mm256_fmadd_ps(v, w0, c30), c31 = _mm256_fmadd_ps(v, w1, c31);
      v = _mm256_broadcast_ss(a4 + q);
      c40 = _mm256_fmadd_ps(v, w0, c40), c41 = _mm256_fmadd_ps(v, w1, c41);
      v = _mm256_broadcast_ss(a5 + q);
      c50 = _mm256_fmadd_ps(v, w0, c50), c51 = _mm256_fmadd_ps(v, w1, c51);
    }
  }
  const __m256 acc[kMR][2] = {{c00, c01}, {c10, c11}, {c20, c21},
                              {c30, c31}, {c40, c41}, {c50, c51}};
  for (int i = 0; i < kMR; ++i) {
    _mm256_storeu_ps(rows[i].dst + co, activate(acc[i][0], act));
    _mm256_storeu_ps(rows[i].dst + co + 8, activate(acc[i][1], act));
  }
}

// n rows, padded to whole tiles with copies of the first row that write into `trash`.
void small_rows(Row* rows, int n, const TapList& t, const SmallPlan& p, const float* wp,
                const float* b, float* trash, int act) {
  int padded = n;
  for (; padded % kMR; ++padded) rows[padded] = Row{rows[0].a, trash};
  for (int co = 0; co < p.cout; co += 16)
    for (int r = 0; r < padded; r += kMR) small_tile(rows + r, t, p, wp, co, b, act);
}

// The four output parity classes of the transpose (docs in deconv_tile): (row, col) offsets of
// the taps in the input and which weight each uses, per class (a, b) = (0,0), (0,1), (1,0), (1,1).
TapList deconv_taps(const SmallPlan& p, int cls) {
  const int c = 1, r = p.w + 1;
  switch (cls) {
    case 0: return TapList{1, {0}, {4}};
    case 1: return TapList{2, {0, c}, {5, 3}};
    case 2: return TapList{2, {0, r}, {7, 1}};
    default: return TapList{4, {0, c, r, r + c}, {8, 6, 2, 0}};
  }
}

// A group of g images: repacked, every class's rows through the tiles, NHWC → NCHW.
void small_group(const SmallPlan& p, bool transposed, const float* x, const float* m, int gate,
                 const float* wp, const float* b, float* out, int g, float* s, float* o, Row* rows,
                 float* trash, int act) {
  const long in_sz = (long)p.cin * p.h * p.w, ohw = (long)p.oh * p.ow;
  for (int i = 0; i < g; ++i)
    pack_planes(p, x + i * in_sz, m ? m + i * in_sz : nullptr, gate, s + i * p.in_img);
  const int pw = p.w + 1;
  if (!transposed) {
    TapList t{9, {}, {}};
    for (int k = 0; k < 9; ++k) t.off[k] = (k / 3) * pw + k % 3, t.tap[k] = k;
    int n = 0;
    for (int i = 0; i < g; ++i)
      for (int oy = 0; oy < p.oh; ++oy)
        for (int ox = 0; ox < p.ow; ++ox)
          rows[n++] = Row{s + i * p.in_img + (long)2 * oy * pw + 2 * ox,
                          o + (i * ohw + (long)oy * p.ow + ox) * p.cout};
    small_rows(rows, n, t, p, wp, b, trash, act);
  } else {
    for (int cls = 0; cls < 4; ++cls) {
      const int ca = cls >> 1, cb = cls & 1;
      int n = 0;
      for (int i = 0; i < g; ++i)
        for (int y = 0; y < p.h; ++y)
          for (int xx = 0; xx < p.w; ++xx)
            rows[n++] = Row{s + i * p.in_img + (long)y * pw + xx,
                            o + (i * ohw + (long)(2 * y + ca) * p.ow + 2 * xx + cb) * p.cout};
      small_rows(rows, n, deconv_taps(p, cls), p, wp, b, trash, act);
    }
  }
  for (int i = 0; i < g; ++i)
    for (int c = 0; c < p.cout; ++c) {
      float* d = out + ((long)i * p.cout + c) * ohw;
      const float* src = o + i * ohw * p.cout + c;
      for (long q = 0; q < ohw; ++q) d[q] = src[q * p.cout];
    }
}

// The weights as (tap, in, out): w is (cout, cin, 3, 3) for a convolution, (cin, cout, 3, 3) for
// a transpose.
void pack_weights(const float* w, int cin, int cout, bool transposed, float* wp) {
  for (int ci = 0; ci < cin; ++ci)
    for (int co = 0; co < cout; ++co) {
      const float* src = w + (transposed ? (long)ci * cout + co : (long)co * cin + ci) * 9;
      for (int k = 0; k < 9; ++k) wp[((long)k * cin + ci) * cout + co] = src[k];
    }
}

}  // namespace

extern "C" {

// A stride-2 3 × 3 convolution (transposed = 0) or its transpose (1) on small images, n of them;
// cout a multiple of 16, w ≤ 64. 0 on success, 1 when the scratch could not be allocated.
int ts_small_s2(const float* x, const float* m, int gate, const float* w, const float* b,
                float* out, int n, int cin, int cout, int h, int wd, int act, int transposed) {
  const int oh = transposed ? 2 * h : h / 2, ow = transposed ? 2 * wd : wd / 2;
  const long plane = (long)(h + 1) * (wd + 1);
  const SmallPlan p{cin, cout, h, wd, oh, ow, transposed ? 0 : 1, plane, plane * cin};
  const long in_sz = (long)cin * h * wd, out_sz = (long)cout * oh * ow;
  float* wp = scratch(9L * cin * cout);
  float* s = scratch(kGroup * p.in_img);
  float* o = scratch(kGroup * out_sz);
  Row* rows = static_cast<Row*>(malloc(sizeof(Row) * (kGroup * oh * ow + kMR)));
  float* trash = scratch(cout);
  int rc = !(wp && s && o && rows && trash);
  if (!rc) {
    pack_weights(w, cin, cout, transposed, wp);
    for (int i = 0; i < n; i += kGroup) {
      const int g = n - i < kGroup ? n - i : kGroup;
      small_group(p, transposed, x + i * in_sz, m ? m + i * in_sz : nullptr, gate, wp, b,
                  out + i * out_sz, g, s, o, rows, trash, act);
    }
  }
  free(wp);
  free(s);
  free(o);
  free(rows);
  free(trash);
  return rc;
}

// n images, one after the other (the caller's worker threads run chunks side by side). 0 on
// success, 1 when the scratch could not be allocated. H, W even and W / 2 a multiple of 8.
int ts_conv_s2(const float* x, const float* m, int gate, const float* w, const float* b,
               float* out, int n, int cin, int cout, int h, int wd, int act) {
  const ConvPlan p{cin, cout, h / 2, wd / 2, wd / 2 + 1, (long)(h / 2 + 1) * (wd / 2 + 1)};
  const long in_sz = (long)cin * h * wd, out_sz = (long)cout * p.oh * p.ow;
  float* s = scratch(4L * cin * p.plane);
  if (!s) return 1;
  for (int i = 0; i < n; ++i)
    conv_image(p, x + i * in_sz, m ? m + i * in_sz : nullptr, gate, w, b, out + i * out_sz, s,
               act);
  free(s);
  return 0;
}

// As ts_conv_s2; W a multiple of 8.
int ts_deconv_s2(const float* y, const float* m, int gate, const float* w, const float* b,
                 float* out, int n, int cin, int cout, int h, int wd, int act) {
  const DeconvPlan p{cin, cout, h, wd, wd + 1, (long)(h + 1) * (wd + 1)};
  const long in_sz = (long)cin * h * wd, out_sz = 4L * cout * h * wd;
  float* s = scratch((long)cin * p.plane + 8);
  if (!s) return 1;
  for (int i = 0; i < n; ++i)
    deconv_image(p, y + i * in_sz, m ? m + i * in_sz : nullptr, gate, w, b, out + i * out_sz, s,
                 act);
  free(s);
  return 0;
}

}  // extern "C"

namespace {

// ---- a whole stack of layers, a group of images at a time ------------------------------------
//
// Layer by layer over the whole chunk, each layer's 2 MB input had left the cache by the time the
// next layer read it; here a group of kStackGroup images goes through every layer before the next
// group starts, so what a layer reads was written a moment before (L1 / L2). The activations the
// backward pass needs are still written out (`out`); the others stay in a group-sized scratch.

constexpr int kStackGroup = 4;

struct StackLayer {
  int kind;               // 0 ts_conv_s2's kernel, 1 ts_deconv_s2's, 2 / 3 ts_small_s2's (conv / transpose)
  int cin, cout, h, w;    // the input
  int gate, act;
  const float* weight;
  const float* bias;      // or null
  const float* m;         // the gate's tensor (the input's shape, n images) or null
  float* out;             // n images of output, or null: a scratch the next layer reads
};

struct StackState {  // what one layer needs besides its inputs
  ConvPlan conv;
  DeconvPlan deconv;
  SmallPlan small;
  long in_sz, out_sz;
  float *s, *o, *wp, *trash, *group_out;
  Row* rows;
};

bool stack_prepare(const StackLayer& l, StackState& st) {
  st = StackState{};
  st.in_sz = (long)l.cin * l.h * l.w;
  const bool up = l.kind == 1 || l.kind == 3;
  const int oh = up ? 2 * l.h : l.h / 2, ow = up ? 2 * l.w : l.w / 2;
  st.out_sz = (long)l.cout * oh * ow;
  if (l.kind == 0) {
    st.conv = ConvPlan{l.cin, l.cout, oh, ow, ow + 1, (long)(oh + 1) * (ow + 1)};
    st.s = scratch(4L * l.cin * st.conv.plane);
  } else if (l.kind == 1) {
    st.deconv = DeconvPlan{l.cin, l.cout, l.h, l.w, l.w + 1, (long)(l.h + 1) * (l.w + 1)};
    st.s = scratch((long)l.cin * st.deconv.plane + 8);
  } else {
    const long plane = (long)(l.h + 1) * (l.w + 1);
    st.small = SmallPlan{l.cin, l.cout, l.h, l.w, oh, ow, up ? 0 : 1, plane, plane * l.cin};
    st.wp = scratch(9L * l.cin * l.cout);
    st.s = scratch(kGroup * st.small.in_img);
    st.o = scratch(kGroup * st.out_sz);
    st.trash = scratch(l.cout);
    st.rows = static_cast<Row*>(malloc(sizeof(Row) * (kGroup * oh * ow + kMR)));
    if (st.wp) pack_weights(l.weight, l.cin, l.cout, up, st.wp);
    if (!(st.wp && st.o && st.trash && st.rows)) return false;
  }
  if (!l.out) st.group_out = scratch(kStackGroup * st.out_sz);
  return st.s && (l.out || st.group_out);
}

void stack_free(StackState& st) {
  free(st.s), free(st.o), free(st.wp), free(st.trash), free(st.group_out), free(st.rows);
}

// Layer l on g images at x (consecutive) into out.
void stack_layer(const StackLayer& l, StackState& st, const float* x, const float* m, float* out,
                 int g) {
  if (l.kind >= 2) {
    for (int i = 0; i < g; i += kGroup) {
      const int k = g - i < kGroup ? g - i : kGroup;
      small_group(st.small, l.kind == 3, x + i * st.in_sz, m ? m + i * st.in_sz : nullptr, l.gate,
                  st.wp, l.bias, out + i * st.out_sz, k, st.s, st.o, st.rows, st.trash, l.act);
    }
    return;
  }
  for (int i = 0; i < g; ++i) {
    const float* mi = m ? m + i * st.in_sz : nullptr;
    if (l.kind == 0)
      conv_image(st.conv, x + i * st.in_sz, mi, l.gate, l.weight, l.bias, out + i * st.out_sz,
                 st.s, l.act);
    else
      deconv_image(st.deconv, x + i * st.in_sz, mi, l.gate, l.weight, l.bias,
                   out + i * st.out_sz, st.s, l.act);
  }
}

}  // namespace

extern "C" {

// The layers one after the other on n images (layer k + 1's input: layer k's output), a group of
// images at a time. The last layer needs an `out`. 0 on success, 1 when out of memory.
int ts_stack(const float* x, int n, int n_layers, const StackLayer* layers) {
  StackState st[16];
  if (n_layers > 16 || n_layers < 1 || !layers[n_layers - 1].out) return 1;
  int ok = 1, ready = 0;
  for (; ready < n_layers && ok; ++ready) ok = stack_prepare(layers[ready], st[ready]);
  for (int i0 = 0; ok && i0 < n; i0 += kStackGroup) {
    const int g = n - i0 < kStackGroup ? n - i0 : kStackGroup;
    const float* in = x + i0 * st[0].in_sz;
    for (int k = 0; k < n_layers; ++k) {
      const StackLayer& l = layers[k];
      float* out = l.out ? l.out + i0 * st[k].out_sz : st[k].group_out;
      stack_layer(l, st[k], in, l.m ? l.m + i0 * st[k].in_sz : nullptr, out, g);
      in = out;
    }
  }
  for (int k = 0; k < ready; ++k) stack_free(st[k]);
  return ok ? 0 : 1;
}

// Per row i of p (n rows of hw): loss[i] = mean((p − t)²) with t the row i mod n_tasks of
// `target`; g (when not null) = scale · (p − t), dΣL/dp for scale = 2 / hw.
void ts_mse_rows(const float* p, const float* target, float* loss, float* g, int n, int n_tasks,
                 int hw, float scale) {
  const __m256 vs = _mm256_set1_ps(scale);
  for (int i = 0; i < n; ++i) {
    const float* pi = p + (long)i * hw;
    const float* ti = target + (long)(i % n_tasks) * hw;
    float* gi = g ? g + (long)i * hw : nullptr;
    __m256d s0 = _mm256_setzero_pd(), s1 = _mm256_setzero_pd();  // the squares summed in double
    int k = 0;
    for (; k + 8 <= hw; k += 8) {
      const __m256 d = _mm256_sub_ps(_mm256_loadu_ps(pi + k), _mm256_loadu_ps(ti + k));
      const __m256 dd = _mm256_mul_ps(d, d);
      s0 = _mm256_add_pd(s0, _mm256_cvtps_pd(_mm256_castps256_ps128(dd)));
      s1 = _mm256_add_pd(s1, _mm256_cvtps_pd(_mm256_extractf128_ps(dd, 1)));
      if (gi) _mm256_storeu_ps(gi + k, _mm256_mul_ps(vs, d));
    }
    double lanes[4];
    _mm256_storeu_pd(lanes, _mm256_add_pd(s0, s1));
    double sum = (lanes[0] + lanes[1]) + (lanes[2] + lanes[3]);
    for (; k < hw; ++k) {
      const float d = pi[k] - ti[k];
      sum += d * d;
      if (gi) gi[k] = scale * d;
    }
    loss[i] = (float)(sum / hw);
  }
}

}  // extern "C"

namespace {

// CalcScore of one row (pixels.py), branch-free: pr the row of the zero-bordered white mask.
void score_row(const float* pr, int pw, const float* g, int w, float c_scale, float c_grad,
               float* score, float* white_out) {
  const __m256 zero = _mm256_setzero_ps(), vs = _mm256_set1_ps(c_scale),
               vg = _mm256_set1_ps(c_grad);
  int x = 0;
  for (; x + 8 <= w; x += 8) {
    const __m256 white = _mm256_loadu_ps(pr + x), gk = _mm256_loadu_ps(g + x);
    const __m256 adj = _mm256_add_ps(
        _mm256_add_ps(_mm256_loadu_ps(pr + x - pw), _mm256_loadu_ps(pr + x + pw)),
        _mm256_add_ps(_mm256_loadu_ps(pr + x - 1), _mm256_loadu_ps(pr + x + 1)));
    const __m256 is_white = _mm256_cmp_ps(white, zero, _CMP_GT_OQ);
    const __m256 grow = _mm256_andnot_ps(
        is_white, _mm256_and_ps(_mm256_cmp_ps(gk, zero, _CMP_LT_OQ),
                                _mm256_cmp_ps(adj, zero, _CMP_GT_OQ)));
    const __m256 lose = _mm256_and_ps(is_white, _mm256_cmp_ps(gk, zero, _CMP_GT_OQ));
    __m256 sc = _mm256_mul_ps(vg, gk);
    sc = _mm256_blendv_ps(sc, _mm256_fmadd_ps(vs, adj, gk), lose);
    sc = _mm256_blendv_ps(sc, gk, grow);
    _mm256_storeu_ps(score + x, sc);
    _mm256_storeu_ps(white_out + x, white);
  }
  for (; x < w; ++x) {
    const float white = pr[x], gk = g[x];
    const float adj = pr[x - pw] + pr[x + pw] + pr[x - 1] + pr[x + 1];
    float sc = c_grad * gk;
    if (gk > 0.f && white > 0.f) sc = gk + c_scale * adj;
    if (gk < 0.f && adj > 0.f && white == 0.f) sc = gk;
    score[x] = sc;
    white_out[x] = white;
  }
}

// The c_add lowest scores into lo (ascending) and the c_del highest into hi (descending), ties
// to the first index: insertion into the k best, 8 pixels at a time tested against the current
// k-th best (most blocks hold no candidate), those that pass inserted one by one in order.
struct Best {
  int* idx;
  int k, n = 0;
  bool low;  // true: the lowest scores
  bool beats(float sc, const float* score) const {
    return n < k || (low ? sc < score[idx[n - 1]] : sc > score[idx[n - 1]]);
  }
  bool filling() const { return n < k; }
  float bound(const float* score) const {  // once full, a score must beat this to enter
    if (k == 0) return low ? -__builtin_inff() : __builtin_inff();
    return score[idx[n - 1]];
  }
  void insert(int at, const float* score) {
    const float sc = score[at];
    int j = n < k ? n++ : n - 1;
    while (j > 0 && (low ? score[idx[j - 1]] > sc : score[idx[j - 1]] < sc)) {
      idx[j] = idx[j - 1];
      --j;
    }
    idx[j] = at;
  }
  void offer(int at, const float* score) {
    if (k > 0 && beats(score[at], score)) insert(at, score);
  }
};

void select(const float* score, int hw, int c_add, int c_del, int* lo, int* hi) {
  Best l{lo, c_add, 0, true}, h{hi, c_del, 0, false};
  int x = 0;
  for (; x + 8 <= hw && (l.filling() || h.filling()); ++x) l.offer(x, score), h.offer(x, score);
  for (; x + 8 <= hw; x += 8) {
    const __m256 v = _mm256_loadu_ps(score + x);
    const __m256 pass = _mm256_or_ps(_mm256_cmp_ps(v, _mm256_set1_ps(l.bound(score)), _CMP_LT_OQ),
                                     _mm256_cmp_ps(v, _mm256_set1_ps(h.bound(score)), _CMP_GT_OQ));
    if (!_mm256_movemask_ps(pass)) continue;
    for (int j = x; j < x + 8; ++j) l.offer(j, score), h.offer(j, score);
  }
  for (; x < hw; ++x) l.offer(x, score), h.offer(x, score);
}

}  // namespace

extern "C" {

// Algorithm 2 (pixels.py) on n binary h × w tools t with gradients g: out = t with the c_add
// lowest CalcScore pixels set white, then the c_del highest set black (ties: the first index).
void ts_optimize_tool(const float* t, const float* g, float* out, int n, int h, int w, int c_add,
                      int c_del, float c_scale, float c_grad) {
  const int hw = h * w, pw = w + 2;
  float* score = static_cast<float*>(malloc(sizeof(float) * hw));
  float* pad = static_cast<float*>(calloc((size_t)(h + 2) * pw, sizeof(float)));  // white, 0 border
  int* lo = static_cast<int*>(malloc(sizeof(int) * (c_add + 1)));
  int* hi = static_cast<int*>(malloc(sizeof(int) * (c_del + 1)));
  for (int i = 0; i < n; ++i) {
    const float* ti = t + (long)i * hw;
    const float* gi = g + (long)i * hw;
    float* oi = out + (long)i * hw;
    for (int y = 0; y < h; ++y) {
      float* pr = pad + (y + 1) * pw + 1;
      for (int x = 0; x < w; ++x) pr[x] = ti[y * w + x] > 0.5f ? 1.f : 0.f;
    }
    for (int y = 0; y < h; ++y) score_row(pad + (y + 1) * pw + 1, pw, gi + y * w, w, c_scale, c_grad,
                                          score + y * w, oi + y * w);
    select(score, hw, c_add, c_del, lo, hi);
    for (int j = 0; j < c_add && j < hw; ++j) oi[lo[j]] = 1.f;
    for (int j = 0; j < c_del && j < hw; ++j) oi[hi[j]] = 0.f;
  }
  free(score);
  free(pad);
  free(lo);
  free(hi);
}

}  // extern "C"
