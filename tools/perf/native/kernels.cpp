// The compositing kernels of src/air_embodied/splat/kernel.py ported to C++, the same walk
// (footprint boxes, branch-free footprint tests, the falloffs in a pass of their own, the
// recorded pairs for the backward), one thread, float32 features; for
// benchmarks/native.py, which compiles this file with the system's compiler and times it
// beside the numba kernels on the same inputs. Not part of the package.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

// Channels are padded to a block of 8 or 24 (native.py passes at most 24); tiles are 16 px.

// ---- forward (kernel._forward with record=True) ----
static const double ALPHA_MAX = 0.999, ALPHA_MIN = 1.0 / 255.0, T_MIN = 1e-4, EXP_S_MAX = 8.0;
static const int CHUNK = 64;
static inline double exp_neg(double s) {
  double t = std::min(s, EXP_S_MAX) * 0.0625;
  double e = 1.0 + t * (-1.0 + t * (0.5 + t * (-1.0 / 6.0 + t * (1.0 / 24.0 + t * (-1.0 / 120.0 + t * (1.0 / 720.0 + t * (-1.0 / 5040.0 + t * (1.0 / 40320.0))))))));
  e = e * e; e = e * e; e = e * e; return e * e;
}
extern "C" void footprints(const float* m2, const float* con, const float* op, int64_t n, int64_t W, int64_t H, float* cut, int64_t* box) {
  for (int64_t g = 0; g < n; g++) {
    double s = op[g] <= 0.f ? -1.0 : std::log((double)op[g] / ALPHA_MIN) + 1e-3;
    cut[g] = (float)s;
    double a = con[3*g], b = con[3*g+1], c = con[3*g+2], det = a*c - b*b;
    int64_t* bx = box + 4*g; bx[0] = 0; bx[1] = W-1; bx[2] = 0; bx[3] = H-1;
    if (s < 0) { bx[0] = 1; bx[1] = 0; }
    else if (a > 0 && c > 0 && det > 0) {
      double s_m = s*(1.0+1e-3)+1e-3, rx = std::sqrt(2.0*s_m*c/det) + 0.01, ry = std::sqrt(2.0*s_m*a/det) + 0.01, mx = m2[2*g], my = m2[2*g+1];
      bx[0] = std::max<int64_t>((int64_t)std::ceil(std::max(mx - rx - 0.5, -1.0)), 0);
      bx[1] = std::min<int64_t>((int64_t)std::floor(std::min(mx + rx - 0.5, (double)W)), W-1);
      bx[2] = std::max<int64_t>((int64_t)std::ceil(std::max(my - ry - 0.5, -1.0)), 0);
      bx[3] = std::min<int64_t>((int64_t)std::floor(std::min(my + ry - 0.5, (double)H)), H-1);
    }
  }
}
// tile t of the forward (kernel._forward_tile)
template <int KP>
static void tile_walk(int64_t t, const float* m2, const float* con, const float* op, const float* feats, int64_t K, const int64_t* offsets, const int64_t* ids,
                      int64_t W, int64_t H, int64_t tiles_x, const float* cut, const int64_t* box, float* out_feat, float* out_alpha, int32_t* n_used,
                      int64_t pos, int64_t* ent_lo, int64_t* ent_hi, uint16_t* rec_p, float* rec_g) {
  const int tile = 16, P = 256;
  int64_t start = offsets[t], n = offsets[t+1] - start, ty = t / tiles_x, x0 = (t - ty*tiles_x)*tile, y0 = ty*tile;
  if (n == 0) return;
  alignas(64) float lf[CHUNK][KP]; std::memset(lf, 0, sizeof lf);
  alignas(64) float acc[P][KP]; std::memset(acc, 0, sizeof acc);
  float T[P]; int32_t last[P] = {0}; uint8_t live[P] = {0}; int n_live = 0;
  for (int i = 0; i < P; i++) T[i] = 1.f;
  int jh = std::min<int64_t>(tile, H - y0), iw = std::min<int64_t>(tile, W - x0);
  for (int j = 0; j < jh; j++) for (int i = 0; i < iw; i++) { live[j*tile+i] = 1; n_live++; }
  float cx[16], cy[16]; for (int i = 0; i < 16; i++) { cx[i] = x0 + i + 0.5f; cy[i] = y0 + i + 0.5f; }
  uint16_t hit[P]; float sg[P];
  for (int64_t k = 0; k < n; k++) {
    int kk = k % CHUNK;
    if (kk == 0) { int64_t k1 = std::min<int64_t>(k + CHUNK, n); for (int64_t q = 0; q < k1 - k; q++) { const float* f = feats + ids[start+k+q]*K; for (int64_t ch = 0; ch < K; ch++) lf[q][ch] = f[ch]; } }
    int64_t g = ids[start+k];
    const int64_t* bx = box + 4*g;
    int64_t i0 = std::max<int64_t>(bx[0]-x0, 0), i1 = std::min<int64_t>(bx[1]-x0, tile-1), j0 = std::max<int64_t>(bx[2]-y0, 0), j1 = std::min<int64_t>(bx[3]-y0, tile-1);
    if (i0 > i1 || j0 > j1) continue;
    float o = op[g], mx = m2[2*g], my = m2[2*g+1], a = con[3*g], b = con[3*g+1], c = con[3*g+2], s_cut = cut[g];
    double a64 = a, b64 = b, det = a64*(double)c - b64*b64;
    bool spans = a64 > 0 && det > 0 && b64*b64 > 0.5*a64*(double)c;
    int m = 0;
    for (int64_t j = j0; j <= j1; j++) {
      float dy = my - cy[j]; int64_t lo = i0, hi = i1;
      if (spans) {
        double dy64 = dy, disc = 2.0*a64*((double)s_cut*(1.0+1e-3)+1e-3) - det*dy64*dy64;
        if (disc < 0) continue;
        double r = std::sqrt(disc)/a64 + 0.01, xm = (double)mx + b64*dy64/a64 - x0 - 0.5;
        lo = std::max<int64_t>(lo, (int64_t)std::ceil(std::max(xm - r, -1.0)));
        hi = std::min<int64_t>(hi, (int64_t)std::floor(std::min(xm + r, (double)tile)));
      }
      for (int64_t i = lo; i <= hi; i++) {
        int p = j*tile + i; float dx = mx - cx[i];
        float sigma = 0.5f*(a*dx*dx + c*dy*dy) + b*dx*dy;
        hit[m] = p; sg[m] = sigma;
        m += (sigma >= 0.f) & (sigma <= s_cut) & (live[p] > 0);
      }
    }
    for (int h = 0; h < m; h++) sg[h] = (float)exp_neg(sg[h]);
    ent_lo[start+k] = pos;
    for (int h = 0; h < m; h++) {
      int p = hit[h];
      double alpha = std::min(ALPHA_MAX, (double)(o * sg[h]));
      if (alpha < ALPHA_MIN) continue;
      double Tp = T[p], next_T = Tp * (1.0 - alpha);
      if (next_T < T_MIN) { live[p] = 0; n_live--; continue; }
      float w = (float)(alpha * Tp);
      for (int ch = 0; ch < KP; ch++) acc[p][ch] += w * lf[kk][ch];
      T[p] = (float)next_T; last[p] = k + 1;
      rec_p[pos] = p; rec_g[pos] = sg[h]; pos++;
    }
    ent_hi[start+k] = pos;
    if (n_live == 0) break;
  }
  for (int j = 0; j < jh; j++) for (int i = 0; i < iw; i++) {
    int p = j*tile + i; float* of = out_feat + ((y0+j)*W + x0+i)*K;
    for (int64_t ch = 0; ch < K; ch++) of[ch] = acc[p][ch];
    out_alpha[(y0+j)*W + x0+i] = 1.f - T[p]; n_used[(y0+j)*W + x0+i] = last[p];
  }
}
// base: [n_tiles] each tile's first record position (numba's _box_areas cumsum)
extern "C" void forward(const float* m2, const float* con, const float* op, const float* feats, int64_t N, int64_t K, const int64_t* offsets, int64_t n_tiles, const int64_t* ids,
                        int64_t W, int64_t H, int64_t tiles_x, const int64_t* base, float* cut, int64_t* box, float* out_feat, float* out_alpha, int32_t* n_used,
                        int64_t* ent_lo, int64_t* ent_hi, uint16_t* rec_p, float* rec_g) {
  footprints(m2, con, op, N, W, H, cut, box);
  std::memset(out_feat, 0, sizeof(float)*H*W*K); std::memset(out_alpha, 0, sizeof(float)*H*W); std::memset(n_used, 0, 4*H*W);
  for (int64_t t = 0; t < n_tiles; t++) {
    if (K <= 8) tile_walk<8>(t, m2, con, op, feats, K, offsets, ids, W, H, tiles_x, cut, box, out_feat, out_alpha, n_used, base[t], ent_lo, ent_hi, rec_p, rec_g);
    else if (K <= 24) tile_walk<24>(t, m2, con, op, feats, K, offsets, ids, W, H, tiles_x, cut, box, out_feat, out_alpha, n_used, base[t], ent_lo, ent_hi, rec_p, rec_g);
  }
}

// ---- backward (kernel._backward_tiles, outer=False, and kernel._reduce) ----
static const float ALPHA_MAX_F = 0.999f;
// tile t of the backward (kernel._backward_tile)
template <int KP>
static void tile_back(int64_t t, const float* m2, const float* con, const float* op, const float* feats, int64_t K, const int64_t* offsets, const int64_t* ids,
                      int64_t W, int64_t H, int64_t tiles_x, const float* out_alpha, const int32_t* n_used, const float* g_feat, const float* g_alpha,
                      float* buf, const int64_t* rows, const int64_t* ent_lo, const int64_t* ent_hi, const uint16_t* rec_p, const float* rec_g) {
  const int tile = 16, P = 256; const int64_t D = 6 + K;
  int64_t start = offsets[t], n = offsets[t+1] - start, ty = t / tiles_x, x0 = (t - ty*tiles_x)*tile, y0 = ty*tile;
  if (n == 0) return;
  float T[P], T_final[P], ga[P]; int64_t kmax = 0;
  for (int i = 0; i < P; i++) { T[i] = 1.f; T_final[i] = 1.f; ga[i] = 0.f; }
  int jh = std::min<int64_t>(tile, H - y0), iw = std::min<int64_t>(tile, W - x0);
  float rec[P];  // per pixel, the features behind (sum of f alpha prod(1 - alpha)) dotted with its incoming gradient
  for (int i = 0; i < P; i++) rec[i] = 0.f;
  alignas(64) static thread_local float gpix[P][KP];
  std::memset(gpix, 0, sizeof gpix);
  for (int j = 0; j < jh; j++) for (int i = 0; i < iw; i++) {
    int p = j*tile + i; int64_t q = (y0+j)*W + x0 + i;
    int64_t last = n_used[q]; T_final[p] = 1.f - out_alpha[q]; T[p] = T_final[p]; ga[p] = g_alpha[q]; kmax = std::max(kmax, last);
    if (last > 0) for (int64_t ch = 0; ch < K; ch++) gpix[p][ch] = g_feat[q*K + ch];
  }
  if (kmax == 0) return;
  float pxc[P], pyc[P]; for (int j = 0; j < tile; j++) for (int i = 0; i < tile; i++) { pxc[j*tile+i] = x0 + i + 0.5f; pyc[j*tile+i] = y0 + j + 0.5f; }
  alignas(64) float lf[KP];
  for (int64_t k = kmax - 1; k >= 0; k--) {
    int64_t h0 = ent_lo[start+k], h1 = ent_hi[start+k];
    if (h1 == h0) continue;
    int64_t g = ids[start+k];
    std::memset(lf, 0, sizeof lf); for (int64_t ch = 0; ch < K; ch++) lf[ch] = feats[g*K + ch];
    float mx = m2[2*g], my = m2[2*g+1], a = con[3*g], b = con[3*g+1], c = con[3*g+2], o = op[g];
    float s0 = 0, s1 = 0, s2 = 0, s3 = 0, s4 = 0, s5 = 0; alignas(64) float vf[KP] = {0};
    for (int64_t h = h0; h < h1; h++) {
      int p = rec_p[h]; float G = rec_g[h], raw = o * G, alpha = std::min(ALPHA_MAX_F, raw);
      float inv = 1.f / (1.f - alpha), Tp = T[p] * inv; T[p] = Tp; float w = alpha * Tp, fg = 0.f;
      for (int ch = 0; ch < KP; ch++) { float gc = gpix[p][ch]; fg += lf[ch] * gc; vf[ch] += w * gc; }
      float fr = fg - rec[p]; rec[p] += alpha * fr;
      float d_alpha = fr * Tp + ga[p] * T_final[p] * inv;
      float dx = mx - pxc[p], dy = my - pyc[p], d_sigma, d_op;
      if (raw > ALPHA_MAX_F) { d_sigma = 0; d_op = 0; } else { d_sigma = -raw * d_alpha; d_op = G * d_alpha; }
      s0 += d_sigma * (a*dx + b*dy); s1 += d_sigma * (c*dy + b*dx); s2 += d_sigma * 0.5f * dx*dx; s3 += d_sigma * dx*dy; s4 += d_sigma * 0.5f * dy*dy; s5 += d_op;
    }
    float* r = buf + rows[start+k]*D; r[0] += s0; r[1] += s1; r[2] += s2; r[3] += s3; r[4] += s4; r[5] += s5;
    for (int64_t ch = 0; ch < K; ch++) r[6+ch] += vf[ch];
  }
}
extern "C" void backward(const float* m2, const float* con, const float* op, const float* feats, int64_t N, int64_t K, const int64_t* offsets, int64_t n_tiles, const int64_t* ids, int64_t n_isect,
                         int64_t W, int64_t H, int64_t tiles_x, const float* out_alpha, const int32_t* n_used, const float* g_feat, const float* g_alpha,
                         const int64_t* ent_lo, const int64_t* ent_hi, const uint16_t* rec_p, const float* rec_g, float* buf, float* out) {
  const int64_t D = 6 + K;
  // a row of buf per entry that composited a pair (kernel._buffer_rows)
  std::vector<int64_t> rows(n_isect); int64_t n_rows = 0;
  for (int64_t e = 0; e < n_isect; e++) rows[e] = ent_hi[e] > ent_lo[e] ? n_rows++ : -1;
  std::memset(buf, 0, sizeof(float)*n_rows*D);
  for (int64_t t = 0; t < n_tiles; t++) {
    if (K <= 8) tile_back<8>(t, m2, con, op, feats, K, offsets, ids, W, H, tiles_x, out_alpha, n_used, g_feat, g_alpha, buf, rows.data(), ent_lo, ent_hi, rec_p, rec_g);
    else tile_back<24>(t, m2, con, op, feats, K, offsets, ids, W, H, tiles_x, out_alpha, n_used, g_feat, g_alpha, buf, rows.data(), ent_lo, ent_hi, rec_p, rec_g);
  }
  std::memset(out, 0, sizeof(float)*N*D);
  for (int64_t e = 0; e < n_isect; e++) {
    if (rows[e] < 0) continue;
    float* o = out + ids[e]*D; const float* s = buf + rows[e]*D; for (int64_t j = 0; j < D; j++) o[j] += s[j];
  }
}
