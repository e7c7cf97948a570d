// The pair sums of sphjax.equations, fluid and ghost pairs in one compiled pass, called from
// jitted JAX code through XLA's FFI. sphjax/pairs.py builds this file on first use and holds
// the pure-JAX reference that the tests hold it to.
//
// Each particle a sums over its row of the neighbour list, reading the neighbours' fields in
// place (no [n, K] gathered arrays). Then, for each ghost family (a wall or a corner,
// sphjax.walls) whose band holds a, it sums over the images of that row and of a itself.
// The inner loops have no branches (the pad particle and the slots outside the support are
// masked, as in the reference), so that the compiler vectorises them with gathers.
//
// Buffers (B: batch, the product of any leading dims; P = n + 1 particles, the pad last):
//   fields  T   [B, P, 8]  x, y, u, v, p/(1+d)^2, 1/(1+d), d, p   (p = P/rho0)
//   idx     i32 [B, n, K]  neighbour list, padded with n
//   fams    T   [B, F, 11] per ghost family: the image map sx, ox, sy, oy, su, cu, sv, cv, and
//                          the band: kind (0: |x - px| < r, 1: |y - py| < r, 2: corner), px, py
//   scalars T   [B, 15]    h, V0, nu, alpha, c_s, eps, diffusion, f_x, f_y, length, r_band,
//                          p_x, p_y, w2, wd: a rolling tank's affine body force
//                          f(x) = f + w2 (x - p) + wd (y - p_y, -(x - p_x)) (sphjax.motion)
//   out     T   [B, 3, n]  dv_x/dt, dv_y/dt, d(delta)/dt (the body force not included)
// Attributes: kernel (0 Gaussian, 1 Wendland C2), viscosity (0 none, 1 Cleary, 2 artificial,
// 3 Morris), hydrostatic, diffusion, periodic, rolling, walls_only (bool: the ghost pairs
// alone, what the walls do to the liquid), threads (1: the calling thread; more:
// that many shares of the rows on XLA's intra-op thread pool).

#include <algorithm>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <cstring>
#include <limits>
#include <mutex>
#include <type_traits>
#include <vector>

#include "xla/ffi/api/ffi.h"

#if defined(__AVX512F__)
#include <immintrin.h>
#endif

namespace ffi = xla::ffi;

namespace {

constexpr double kE9 = 1.2340980408667956e-04;  // exp(-9)
constexpr double kPi = 3.14159265358979323846;
constexpr double kGaussNorm = 1.0 / (kPi * (1.0 - 10.0 * kE9));
constexpr double kWendlandNorm = 7.0 / (4.0 * kPi);
constexpr int kScalars = 15;
constexpr int kFamily = 11;

// exp(x) for x <= 0, in a form the compiler vectorises (nearbyint, not floor, which blocks
// GCC's vectoriser): Cody-Waite reduction to
// |r| <= ln2/2 and Cephes's polynomial (float) or rational (double) approximation, within a
// few units in the last place of std::exp. Arguments below the cutoff give 0-ish (masked).
inline float exp_neg(float x) {
  x = std::max(x, -80.0f);
  const float n = std::nearbyint(x * 1.44269504088896341f);
  float r = x - n * 0.693359375f;
  r = r - n * -2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  const int32_t bits = (static_cast<int32_t>(n) + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof scale);
  return p * scale;
}

inline double exp_neg(double x) {
  x = std::max(x, -700.0);
  const double n = std::nearbyint(x * 1.4426950408889634073599);
  double r = x - n * 6.93145751953125e-1;
  r = r - n * 1.42860682030941723212e-6;
  const double rr = r * r;
  const double px =
      r * ((1.26177193074810590878e-4 * rr + 3.02994407707441961300e-2) * rr +
           9.99999999999999999910e-1);
  const double qx = ((3.00198505138664455042e-6 * rr + 2.52448340349684104192e-3) * rr +
                     2.27265548208155028766e-1) * rr + 2.00000000000000000009e0;
  const double e = 1.0 + 2.0 * px / (qx - px);
  const int64_t bits = (static_cast<int64_t>(n) + 1023) << 52;
  double scale;
  std::memcpy(&scale, &bits, sizeof scale);
  return e * scale;
}


// A value with one tangent (forward mode): the kernel's loops instantiated on Dual<T>
// evaluate the sums and their directional derivative in one pass (pairs_jvp_impl).
template <typename U>
struct Dual {
  U v = 0, d = 0;
  Dual() = default;
  Dual(U value) : v(value) {}  // NOLINT: constants promote, as T(0.5) does
  Dual(U value, U tangent) : v(value), d(tangent) {}
  explicit operator int() const { return static_cast<int>(v); }
  Dual& operator+=(const Dual& o) { v += o.v; d += o.d; return *this; }
  Dual& operator-=(const Dual& o) { v -= o.v; d -= o.d; return *this; }
};
template <typename U> Dual<U> operator-(const Dual<U>& a) { return {-a.v, -a.d}; }
template <typename U> Dual<U> operator+(const Dual<U>& a, const Dual<U>& b) { return {a.v + b.v, a.d + b.d}; }
template <typename U> Dual<U> operator-(const Dual<U>& a, const Dual<U>& b) { return {a.v - b.v, a.d - b.d}; }
template <typename U> Dual<U> operator*(const Dual<U>& a, const Dual<U>& b) { return {a.v * b.v, a.d * b.v + a.v * b.d}; }
template <typename U> Dual<U> operator/(const Dual<U>& a, const Dual<U>& b) {
  const U q = a.v / b.v;
  return {q, (a.d - q * b.d) / b.v};
}
template <typename U> bool operator<(const Dual<U>& a, const Dual<U>& b) { return a.v < b.v; }
template <typename U> bool operator>(const Dual<U>& a, const Dual<U>& b) { return a.v > b.v; }
template <typename U> bool operator!=(const Dual<U>& a, const Dual<U>& b) { return a.v != b.v; }
template <typename U> Dual<U> sqrt(const Dual<U>& a) {
  const U r = std::sqrt(a.v);
  return {r, r > U(0) ? a.d / (U(2) * r) : U(0)};
}
template <typename U> Dual<U> nearbyint(const Dual<U>& a) { return {std::nearbyint(a.v), U(0)}; }
template <typename U> Dual<U> abs(const Dual<U>& a) { return a.v < U(0) ? -a : a; }
template <typename U> Dual<U> exp_neg(const Dual<U>& a) {
  const U e = exp_neg(a.v);
  return {e, e * a.d};
}
using std::abs;
using std::nearbyint;
using std::sqrt;

template <typename T>
struct Src {  // the particle fields, interleaved: particle b's eight values at 8 b
  const T* f;
  const T& x(int64_t b) const { return f[8 * b]; }
  const T& y(int64_t b) const { return f[8 * b + 1]; }
  const T& u(int64_t b) const { return f[8 * b + 2]; }
  const T& v(int64_t b) const { return f[8 * b + 3]; }
  const T& pt(int64_t b) const { return f[8 * b + 4]; }
  const T& inv(int64_t b) const { return f[8 * b + 5]; }
  const T& d(int64_t b) const { return f[8 * b + 6]; }
  const T& p(int64_t b) const { return f[8 * b + 7]; }
};

template <typename T>
struct Coef {  // per-call constants
  T inv_h2, cf, eps_h2, nu, visc_art, inv_cs2, fx, fy, length, inv_length, diff, hydro;
  T px, py, w2, wd;  // the rolling tank's field (ROT only)
};

// The affine body force's head over r = (rx, ry) with midpoint (mx, my):
// f(midpoint) . r, exact for the affine field (sphjax.equations.body_head).
template <typename T, bool ROT>
inline T head(const Coef<T>& c, T mx, T my, T rx, T ry) {
  T h = c.fx * rx + c.fy * ry;
  if (ROT) {
    const T dx = mx - c.px, dy = my - c.py;
    h += c.w2 * (dx * rx + dy * ry) + c.wd * (dy * rx - dx * ry);
  }
  return h;
}

template <typename T>
struct Terms {  // one pair's terms, as target a sees them (b sees gx, gy, mx, my, fdyn negated)
  T gx = 0, gy = 0, mx = 0, my = 0, fvr = 0, fdyn = 0;
  void operator+=(const Terms& t) {
    gx += t.gx; gy += t.gy; mx += t.mx; my += t.my; fvr += t.fvr; fdyn += t.fdyn;
  }
};

// F = W'(r)/r for squared distance r2, zero outside the support (sphjax.kernels.kernel_f).
template <typename T, int KERNEL>
inline T kernel_f(T r2, const Coef<T>& c) {
  const T q2 = r2 * c.inv_h2;
  if (KERNEL == 0) return q2 < T(9) ? c.cf * exp_neg(-q2) : T(0);
  const T s = T(1) - T(0.5) * sqrt(std::min(q2, T(4)));
  return q2 < T(4) ? c.cf * s * s * s : T(0);
}

// One pair within the support: target (xa..da) with source (xb..db, ib).
template <typename T, int KERNEL, int VISC, bool ROT>
inline void pair(const Coef<T>& c, T xa, T ya, T ua, T va, T pa, T ia, T da, T xb, T yb, T ub,
                 T vb, T pb, T ib, T db, Terms<T>& t) {
  T rx = xa - xb;
  rx = rx - c.length * nearbyint(rx * c.inv_length);  // periodic (else length = 0)
  const T ry = ya - yb;
  const T r2 = rx * rx + ry * ry;
  const T f = kernel_f<T, KERNEL>(r2, c);
  const T du = ua - ub, dv = va - vb;
  const T vr = du * rx + dv * ry;
  T s = pa + pb;
  if (VISC == 1) s = s - T(8) * c.nu * ia * ib * vr / (r2 + c.eps_h2);
  if (VISC == 2) {
    const T rho_bar = T(1) + T(0.5) * (da + db);
    const T pi = -c.visc_art * vr / (rho_bar * (r2 + c.eps_h2));
    s = s + (vr < T(0) ? pi : T(0));
  }
  const T g = f * s;
  t.gx = g * rx;
  t.gy = g * ry;
  if (VISC == 3) {
    const T k = f * ia * ib * r2 / (r2 + c.eps_h2);
    t.mx = k * du;
    t.my = k * dv;
  }
  t.fvr = f * vr;
  const T hd = head<T, ROT>(c, xa - T(0.5) * rx, ya - T(0.5) * ry, rx, ry);
  t.fdyn = f * ((da - db) - hd * c.inv_cs2);
}

// The image of source b under a family's map m, then the pair with target a.
template <typename T, int KERNEL, int VISC, bool ROT>
inline void ghost_pair(const Coef<T>& c, const Src<T>& s, const T* m, int64_t b, T xa, T ya,
                       T ua, T va, T pa, T ia, T da, Terms<T>& acc) {
  const T xb = s.x(b), yb = s.y(b), ib = s.inv(b), db = s.d(b);
  const T gxb = m[1] + m[0] * xb, gyb = m[3] + m[2] * yb;
  const T hd = c.hydro * head<T, ROT>(c, T(0.5) * (gxb + xb), T(0.5) * (gyb + yb), gxb - xb,
                                      gyb - yb);
  const T pb = (s.p(b) + (T(1) + db) * hd) * ib * ib;
  const T gdb = db + c.diff * hd * c.inv_cs2;
  Terms<T> t;
  pair<T, KERNEL, VISC, ROT>(c, xa, ya, ua, va, pa, ia, da, gxb, gyb, m[5] + m[4] * s.u(b),
                        m[7] + m[6] * s.v(b), pb, ib, gdb, t);
  acc += t;
}

template <typename T>
inline bool in_band(const T* fam, T xa, T ya, T r) {
  const int kind = static_cast<int>(fam[8]);
  if (kind == 0) return abs(xa - fam[9]) < r;
  if (kind == 1) return abs(ya - fam[10]) < r;
  const T dx = xa - fam[9], dy = ya - fam[10];
  return dx * dx + dy * dy < r * r;
}

struct Shape {
  int64_t P, N, K, F;
  bool walls_only;
};

template <typename T>
Coef<T> coefficients(const T* sc, int kernel, bool hydro, bool diffusion, bool periodic) {
  const T h = sc[0], cs = sc[4];
  Coef<T> c;
  c.inv_h2 = T(1) / (h * h);
  c.cf = (kernel == 0 ? T(-2.0 * kGaussNorm) : T(-5.0 * kWendlandNorm)) * c.inv_h2 * c.inv_h2;
  c.eps_h2 = sc[5] * h * h;
  c.nu = sc[2];
  c.visc_art = sc[3] * h * cs;
  c.inv_cs2 = T(1) / (cs * cs);
  c.fx = sc[7];
  c.fy = sc[8];
  c.length = periodic ? sc[9] : T(0);
  c.inv_length = periodic ? T(1) / sc[9] : T(0);
  c.diff = diffusion ? T(1) : T(0);
  c.hydro = hydro ? T(1) : T(0);
  c.px = sc[11];
  c.py = sc[12];
  c.w2 = sc[13];
  c.wd = sc[14];
  return c;
}

// The vector part of fluid_slots (no periodic wrap): slots [0, k0) of row a tested 16
// (float) or 8 (double) at a time, the neighbours' x and y gathered, the slots that pass
// compressed into sel [m]; k0, the first slot left to the scalar loop (0 without AVX-512).
template <typename T>
inline int64_t fluid_slots_simd(const Src<T>& s, const int32_t* row, int64_t K, int64_t a,
                                T xa, T ya, T cut2, int32_t* sel, int64_t& m) {
  int64_t k0 = 0;
#if defined(__AVX512F__)
  if constexpr (std::is_same_v<T, float>) {
    const __m512 vxa = _mm512_set1_ps(xa), vya = _mm512_set1_ps(ya), vcut = _mm512_set1_ps(cut2);
    const __m512i va = _mm512_set1_epi32(static_cast<int32_t>(a));
    for (; k0 + 16 <= K; k0 += 16) {
      const __m512i b = _mm512_loadu_si512(row + k0);
      const __m512i off = _mm512_slli_epi32(b, 3);
      const __m512 rx = _mm512_sub_ps(vxa, _mm512_i32gather_ps(off, s.f, 4));
      const __m512 ry = _mm512_sub_ps(vya, _mm512_i32gather_ps(off, s.f + 1, 4));
      const __m512 r2 = _mm512_fmadd_ps(rx, rx, _mm512_mul_ps(ry, ry));
      const __mmask16 in =
          _mm512_cmp_ps_mask(r2, vcut, _CMP_LT_OQ) & _mm512_cmpgt_epi32_mask(b, va);
      _mm512_mask_compressstoreu_epi32(sel + m, in, b);
      m += __builtin_popcount(in);
    }
  } else if constexpr (std::is_same_v<T, double>) {
    const __m512d vxa = _mm512_set1_pd(xa), vya = _mm512_set1_pd(ya), vcut = _mm512_set1_pd(cut2);
    const __m256i va = _mm256_set1_epi32(static_cast<int32_t>(a));
    for (; k0 + 8 <= K; k0 += 8) {
      const __m256i b = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(row + k0));
      const __m256i off = _mm256_slli_epi32(b, 3);
      const __m512d rx = _mm512_sub_pd(vxa, _mm512_i32gather_pd(off, s.f, 8));
      const __m512d ry = _mm512_sub_pd(vya, _mm512_i32gather_pd(off, s.f + 1, 8));
      const __m512d r2 = _mm512_fmadd_pd(rx, rx, _mm512_mul_pd(ry, ry));
      const __mmask8 in =
          _mm512_cmp_pd_mask(r2, vcut, _CMP_LT_OQ) & _mm256_cmpgt_epi32_mask(b, va);
      _mm256_mask_compressstoreu_epi32(sel + m, in, b);
      m += __builtin_popcount(in);
    }
  }
#else
  (void)s; (void)row; (void)K; (void)a; (void)xa; (void)ya; (void)cut2; (void)sel; (void)m;
#endif
  return k0;
}

// The slots of row a [K] whose neighbour lies above a and within the support, compacted into
// sel without branches (which the slots' order would make unpredictable); their number.
template <typename T, int KERNEL>
inline int64_t fluid_slots(const Coef<T>& c, const Src<T>& s, const int32_t* row, int64_t K,
                           int64_t a, T xa, T ya, int32_t* sel) {
  const T sup2 = KERNEL == 0 ? T(9) : T(4);  // the support, in q^2
  int64_t m = 0, k0 = 0;
  if constexpr (std::is_floating_point_v<T>) {
    if (c.length == T(0)) k0 = fluid_slots_simd(s, row, K, a, xa, ya, sup2 / c.inv_h2, sel, m);
  }
  for (int64_t k = k0; k < K; ++k) {
    const int32_t b = row[k];  // the pad (n) lies outside every support
    T rx = xa - s.x(b);
    rx = rx - c.length * nearbyint(rx * c.inv_length);
    const T ry = ya - s.y(b);
    sel[m] = b;
    m += (b > a) & ((rx * rx + ry * ry) * c.inv_h2 < sup2);
  }
  return m;
}

// The same for the images under family map fm of row a and of a itself (n: the pad).
template <typename T, int KERNEL>
inline int64_t image_slots(const Coef<T>& c, const Src<T>& s, const T* fm, const int32_t* row,
                           int64_t K, int64_t n, int64_t a, T xa, T ya, int32_t* sel) {
  const T sup2 = KERNEL == 0 ? T(9) : T(4);
  int64_t m = 0;
  for (int64_t k = 0; k <= K; ++k) {
    const int32_t b = k < K ? row[k] : static_cast<int32_t>(a);
    T rx = xa - (fm[1] + fm[0] * s.x(b));
    rx = rx - c.length * nearbyint(rx * c.inv_length);
    const T ry = ya - (fm[3] + fm[2] * s.y(b));
    sel[m] = b;
    m += (b < n) & ((rx * rx + ry * ry) * c.inv_h2 < sup2);
  }
  return m;
}

// Rows with fewer interacting fluid pairs than this evaluate them one at a time: a vector
// loop gains only over longer rows (measured: the Gaussian's 20-25 pairs a row gain, the
// Wendland C2's 10 lose).
constexpr int64_t kVectorPairs = 16;

// The fluid pairs of row a's compacted slots sel [m] (floating T), in one vector loop (the
// sources' fields gathered): their terms summed into own, and kept in out [6, K + 16] to be
// subtracted from each source after the loop. sel has room for K + 16 slots.
template <typename T, int KERNEL, int VISC, bool ROT>
inline void fluid_pairs_simd(const Coef<T>& c, const Src<T>& s, int32_t* sel, int64_t m,
                             int32_t pad, T xa, T ya, T ua, T va, T pa, T ia, T da, T* out,
                             Terms<T>& own, Terms<T>* acc) {
  // The slots padded with the pad particle (outside every support: its terms are 0) to
  // whole vectors, so that no pair is left to a scalar remainder loop.
  constexpr int64_t lanes = 64 / sizeof(T);
  const int64_t mp = (m + lanes - 1) / lanes * lanes;
  for (int64_t k = m; k < mp; ++k) sel[k] = pad;
  T* __restrict ogx = out;  // out's columns: gx, gy, mx, my, fvr, fdyn, each mp long
  T* __restrict ogy = ogx + mp;
  T* __restrict omx = ogy + mp;
  T* __restrict omy = omx + mp;
  T* __restrict ofv = omy + mp;
  T* __restrict ofd = ofv + mp;
  const T* __restrict f = s.f;
  T sgx = 0, sgy = 0, smx = 0, smy = 0, sfv = 0, sfd = 0;
#pragma omp simd reduction(+ : sgx, sgy, smx, smy, sfv, sfd)
  for (int64_t k = 0; k < mp; ++k) {
    const int32_t o = 8 * sel[k];  // 32-bit: gathers 16 floats at once (P < 2^28)
    Terms<T> t;
    pair<T, KERNEL, VISC, ROT>(c, xa, ya, ua, va, pa, ia, da, f[o], f[o + 1], f[o + 2],
                               f[o + 3], f[o + 4], f[o + 5], f[o + 6], t);
    ogx[k] = t.gx; ogy[k] = t.gy; ofv[k] = t.fvr; ofd[k] = t.fdyn;
    sgx += t.gx; sgy += t.gy; sfv += t.fvr; sfd += t.fdyn;
    if (VISC == 3) {  // Morris's terms (zero for the other viscosities)
      omx[k] = t.mx; omy[k] = t.my;
      smx += t.mx; smy += t.my;
    }
  }
  own.gx += sgx; own.gy += sgy; own.mx += smx; own.my += smy; own.fvr += sfv; own.fdyn += sfd;
  for (int64_t k = 0; k < m; ++k) {
    Terms<T>& b = acc[sel[k]];
    b.gx -= ogx[k]; b.gy -= ogy[k]; b.fvr += ofv[k]; b.fdyn -= ofd[k];
    if (VISC == 3) { b.mx -= omx[k]; b.my -= omy[k]; }
  }
}

// Rows begin..end of one member into acc [n] (zeroed by the caller). Each fluid pair is
// evaluated once, from the row of its lower index, and added to both particles: the list
// holds every pair within the support in both rows (a pair in one row only lies beyond
// the cutoff at the last build, so outside the support now).
template <typename T, int KERNEL, int VISC, bool ROT>
void rows(const T* fields, const int32_t* idx, const T* fams, const T* sc, Terms<T>* acc,
          const Shape& sh, const Coef<T>& c, int64_t begin, int64_t end) {
  const Src<T> s{fields};
  const bool fluid = !sh.walls_only;
  const T r_band = sc[10];
  const int64_t K = sh.K, n = sh.N;
  std::vector<int32_t> sel_store(static_cast<size_t>(K + 16));  // room for whole vectors
  int32_t* sel = sel_store.data();
  std::vector<T> out(static_cast<size_t>(6 * (K + 16)));  // fluid_pairs_simd's terms
  for (int64_t a = begin; a < end; ++a) {
    const T xa = s.x(a), ya = s.y(a), ua = s.u(a), va = s.v(a), pa = s.pt(a), ia = s.inv(a),
            da = s.d(a);
    const int32_t* row = idx + a * K;
    Terms<T> own;
    // The slots that interact, compacted without branches (which the slots' order would
    // make unpredictable), then evaluated: each pair once, from its lower index's row.
    int64_t m = fluid ? fluid_slots<T, KERNEL>(c, s, row, K, a, xa, ya, sel) : 0;
    int64_t k0 = 0;
    if constexpr (std::is_floating_point_v<T>) {
      if (m >= kVectorPairs) {
        fluid_pairs_simd<T, KERNEL, VISC, ROT>(c, s, sel, m, static_cast<int32_t>(n), xa, ya, ua,
                                               va, pa, ia, da, out.data(), own, acc);
        k0 = m;
      }
    }
    for (int64_t k = k0; k < m; ++k) {
      const int32_t b = sel[k];
      Terms<T> t;
      pair<T, KERNEL, VISC, ROT>(c, xa, ya, ua, va, pa, ia, da, s.x(b), s.y(b), s.u(b), s.v(b),
                            s.pt(b), s.inv(b), s.d(b), t);
      own += t;
      Terms<T>& o = acc[b];
      o.gx -= t.gx; o.gy -= t.gy; o.mx -= t.mx; o.my -= t.my; o.fvr += t.fvr; o.fdyn -= t.fdyn;
    }
    for (int64_t f = 0; f < sh.F; ++f) {
      const T* fm = fams + f * kFamily;
      if (!in_band(fm, xa, ya, r_band)) continue;
      m = image_slots<T, KERNEL>(c, s, fm, row, K, n, a, xa, ya, sel);
      for (int64_t k = 0; k < m; ++k)
        ghost_pair<T, KERNEL, VISC, ROT>(c, s, fm, sel[k], xa, ya, ua, va, pa, ia, da, own);
    }
    acc[a] += own;
  }
}

// The sums of acc [n] into out [3, n].
template <typename T>
void finish(const Terms<T>* acc, const T* sc, const Coef<T>& c, bool diffusion, bool morris,
            int64_t n, T* out) {
  const T h = sc[0], v0 = sc[1], cs = sc[4];
  const T dcoef = diffusion ? T(2) * sc[6] * h * cs * v0 : T(0);
  for (int64_t a = 0; a < n; ++a) {
    const Terms<T>& t = acc[a];
    T ax = -v0 * t.gx, ay = -v0 * t.gy;
    if (morris) {
      ax += T(2) * c.nu * v0 * t.mx;
      ay += T(2) * c.nu * v0 * t.my;
    }
    out[a] = ax;
    out[n + a] = ay;
    out[2 * n + a] = v0 * t.fvr + dcoef * t.fdyn;
  }
}

template <typename T, int KERNEL, bool ROT>
void by_viscosity(int64_t visc, const T* f, const int32_t* i, const T* fm, const T* sc,
                  Terms<T>* acc, const Shape& sh, const Coef<T>& c, int64_t b, int64_t e) {
  switch (visc) {
    case 1: rows<T, KERNEL, 1, ROT>(f, i, fm, sc, acc, sh, c, b, e); break;
    case 2: rows<T, KERNEL, 2, ROT>(f, i, fm, sc, acc, sh, c, b, e); break;
    case 3: rows<T, KERNEL, 3, ROT>(f, i, fm, sc, acc, sh, c, b, e); break;
    default: rows<T, KERNEL, 0, ROT>(f, i, fm, sc, acc, sh, c, b, e); break;
  }
}

template <typename T>
void by_kernel(int64_t kernel, bool rolling, int64_t visc, const T* f, const int32_t* i,
               const T* fm, const T* sc, Terms<T>* acc, const Shape& sh, const Coef<T>& c,
               int64_t b, int64_t e) {
  if (kernel == 0 && !rolling) by_viscosity<T, 0, false>(visc, f, i, fm, sc, acc, sh, c, b, e);
  else if (kernel == 0) by_viscosity<T, 0, true>(visc, f, i, fm, sc, acc, sh, c, b, e);
  else if (!rolling) by_viscosity<T, 1, false>(visc, f, i, fm, sc, acc, sh, c, b, e);
  else by_viscosity<T, 1, true>(visc, f, i, fm, sc, acc, sh, c, b, e);
}

int64_t batch_of(const ffi::AnyBuffer& buf, size_t rank) {
  auto d = buf.dimensions();
  int64_t b = 1;
  for (size_t i = 0; i + rank < d.size(); ++i) b *= d[i];
  return b;
}

// run(lo, hi, j) for share j < shares of the rows [0, n), the shares holding about equal
// numbers of pairs (row a evaluates its neighbours above a: about K (n - a) / n of them):
// share 0 on the calling thread, the others on XLA's intra-op pool, all finished on return.
template <typename Run>
void in_shares(ffi::ThreadPool& pool, int64_t shares, int64_t n, Run run) {
  auto bound = [&](int64_t j) {
    return static_cast<int64_t>(n * (1.0 - std::sqrt(1.0 - double(j) / double(shares))));
  };
  auto share = [&](int64_t j) { run(bound(j), j + 1 == shares ? n : bound(j + 1), j); };
  if (shares <= 1) {
    share(0);
    return;
  }
  std::mutex mu;
  std::condition_variable cv;
  int64_t left = shares - 1;
  for (int64_t j = 1; j < shares; ++j) {
    pool.Schedule([&, j] {
      share(j);
      std::lock_guard<std::mutex> lock(mu);
      if (--left == 0) cv.notify_one();
    });
  }
  share(0);
  std::unique_lock<std::mutex> lock(mu);
  cv.wait(lock, [&] { return left == 0; });
}

struct Flags {
  int64_t kernel, viscosity;
  bool hydrostatic, diffusion, periodic, rolling;
  int64_t threads;
};

// The sums of B members into O [B, 3, n] (the fields F [B, P, 8], the list IX [B, n, K],
// the families FM [B, F, 11], the scalars S [B, 15]).
template <typename T>
void evaluate(ffi::ThreadPool& pool, const T* F, const int32_t* IX, const T* FM, const T* S,
              T* O, int64_t B, const Shape& sh, const Flags& fl) {
  const int64_t n = sh.N;
  int64_t shares = std::min<int64_t>(fl.threads, std::max<int64_t>(pool.num_threads(), 1));
  shares = std::max<int64_t>(1, std::min<int64_t>(shares, n / 256));  // worth a task
  // One accumulator per share: a share's pairs add to particles of other shares' rows.
  std::vector<Terms<T>> acc(static_cast<size_t>(shares * n));
  for (int64_t bi = 0; bi < B; ++bi) {
    const T* f = F + bi * 8 * sh.P;
    const int32_t* ix = IX + bi * n * sh.K;
    const T* fm = FM + bi * sh.F * kFamily;
    const T* sc = S + bi * kScalars;
    const Coef<T> c = coefficients(sc, static_cast<int>(fl.kernel), fl.hydrostatic,
                                   fl.diffusion, fl.periodic);
    std::fill(acc.begin(), acc.end(), Terms<T>{});
    in_shares(pool, shares, n, [&](int64_t lo, int64_t hi, int64_t j) {
      by_kernel<T>(fl.kernel, fl.rolling, fl.viscosity, f, ix, fm, sc, &acc[j * n], sh, c, lo,
                   hi);
    });
    for (int64_t j = 1; j < shares; ++j)
      for (int64_t a = 0; a < n; ++a) acc[a] += acc[j * n + a];
    finish(acc.data(), sc, c, fl.diffusion, fl.viscosity == 3, n, O + bi * 3 * n);
  }
}

// The members B and the shape of the inputs, or an error naming what disagrees.
ffi::Error shape_of(const ffi::AnyBuffer& fields, const ffi::AnyBuffer& idx,
                    const ffi::AnyBuffer& fams, const ffi::AnyBuffer& scalars, bool walls_only,
                    int64_t& B, Shape& sh) {
  auto fd = fields.dimensions();
  auto id = idx.dimensions();
  auto md = fams.dimensions();
  if (fd.size() < 2 || id.size() < 2 || md.size() < 2)
    return ffi::Error::InvalidArgument("sphjax pairs: a buffer has too few dimensions");
  B = batch_of(fields, 2);
  sh = Shape{fd[fd.size() - 2], id[id.size() - 2], id.back(), md[md.size() - 2], walls_only};
  if (fd.back() != 8 || sh.N + 1 != sh.P || md.back() != kFamily ||
      batch_of(idx, 2) != B || batch_of(fams, 2) != B || batch_of(scalars, 1) != B ||
      scalars.dimensions().back() != kScalars)
    return ffi::Error::InvalidArgument("sphjax pairs: buffer shapes do not agree");
  return ffi::Error::Success();
}

template <typename T>
ffi::Error pairs_impl(ffi::ThreadPool pool, ffi::AnyBuffer fields, ffi::AnyBuffer idx,
                      ffi::AnyBuffer fams, ffi::AnyBuffer scalars,
                      ffi::Result<ffi::AnyBuffer> out, int64_t kernel, int64_t viscosity,
                      bool hydrostatic, bool diffusion, bool periodic, bool rolling,
                      bool walls_only, int64_t threads) {
  int64_t B;
  Shape sh;
  ffi::Error err = shape_of(fields, idx, fams, scalars, walls_only, B, sh);
  if (err.failure()) return err;
  evaluate<T>(pool, reinterpret_cast<const T*>(fields.untyped_data()),
              reinterpret_cast<const int32_t*>(idx.untyped_data()),
              reinterpret_cast<const T*>(fams.untyped_data()),
              reinterpret_cast<const T*>(scalars.untyped_data()),
              reinterpret_cast<T*>(out->untyped_data()), B, sh,
              Flags{kernel, viscosity, hydrostatic, diffusion, periodic, rolling, threads});
  return ffi::Error::Success();
}

// The sums' tangent (forward mode): the loops on Dual<T>, each member's inputs paired with
// their tangents, the tangent of out into d_out [B, 3, n].
template <typename T>
ffi::Error pairs_jvp_impl(ffi::ThreadPool pool, ffi::AnyBuffer fields, ffi::AnyBuffer idx,
                          ffi::AnyBuffer fams, ffi::AnyBuffer scalars, ffi::AnyBuffer d_fields,
                          ffi::AnyBuffer d_fams, ffi::AnyBuffer d_scalars,
                          ffi::Result<ffi::AnyBuffer> d_out, int64_t kernel, int64_t viscosity,
                          bool hydrostatic, bool diffusion, bool periodic, bool rolling,
                          bool walls_only, int64_t threads) {
  int64_t B;
  Shape sh;
  ffi::Error err = shape_of(fields, idx, fams, scalars, walls_only, B, sh);
  if (err.failure()) return err;
  if (d_fields.element_count() != fields.element_count() ||
      d_fams.element_count() != fams.element_count() ||
      d_scalars.element_count() != scalars.element_count())
    return ffi::Error::InvalidArgument("sphjax pairs jvp: tangents and values disagree");
  const int64_t nf = 8 * sh.P, nm = sh.F * kFamily, n = sh.N;
  auto pair_up = [](const T* v, const T* d, int64_t count, std::vector<Dual<T>>& to) {
    to.resize(static_cast<size_t>(count));
    for (int64_t i = 0; i < count; ++i) to[i] = Dual<T>(v[i], d[i]);
  };
  std::vector<Dual<T>> f, m, sc, out(static_cast<size_t>(3 * n));
  const Flags fl{kernel, viscosity, hydrostatic, diffusion, periodic, rolling, threads};
  const T* F = reinterpret_cast<const T*>(fields.untyped_data());
  const T* DF = reinterpret_cast<const T*>(d_fields.untyped_data());
  const T* FM = reinterpret_cast<const T*>(fams.untyped_data());
  const T* DM = reinterpret_cast<const T*>(d_fams.untyped_data());
  const T* S = reinterpret_cast<const T*>(scalars.untyped_data());
  const T* DS = reinterpret_cast<const T*>(d_scalars.untyped_data());
  const int32_t* IX = reinterpret_cast<const int32_t*>(idx.untyped_data());
  T* O = reinterpret_cast<T*>(d_out->untyped_data());
  for (int64_t bi = 0; bi < B; ++bi) {
    pair_up(F + bi * nf, DF + bi * nf, nf, f);
    pair_up(FM + bi * nm, DM + bi * nm, nm, m);
    pair_up(S + bi * kScalars, DS + bi * kScalars, kScalars, sc);
    evaluate<Dual<T>>(pool, f.data(), IX + bi * n * sh.K, m.data(), sc.data(), out.data(), 1,
                      sh, fl);
    for (int64_t i = 0; i < 3 * n; ++i) O[bi * 3 * n + i] = out[i].d;
  }
  return ffi::Error::Success();
}


// ---- The adjoint: the sums' vector-Jacobian product (reverse mode) ----
//
// Given the cotangent ct [3, n] of out, the cotangents of fields [P, 8], of each family's
// image map (its band's geometry gets none) and of the traced scalars (nu, alpha, c_s, eps,
// diffusion, f_x, f_y and the rolling field's p_x, p_y, w2, wd; h, V0, length and the band
// radius are the scene's constants and get none). It visits the pairs the forward pass
// visits and reverses each one's arithmetic by hand (sphjax.pairs documents the test that
// holds it to the reference's derivatives).

template <typename T>
struct Bar7 {  // cotangents of one side's pair inputs: x, y, u, v, p-term, 1/(1+d), d
  T x = 0, y = 0, u = 0, v = 0, p = 0, i = 0, d = 0;
};

template <typename T>
struct CoefBar {  // cotangents of the per-call constants, and two sums finish's reverse needs
  T nu = 0, art = 0, ics = 0, eps = 0, fx = 0, fy = 0, px = 0, py = 0, w2 = 0, wd = 0;
  T morris = 0, fdyn = 0;  // sum over a of ct_a . (mx, my)_a, and of ct_a fdyn_a
  void operator+=(const CoefBar& o) {
    nu += o.nu; art += o.art; ics += o.ics; eps += o.eps; fx += o.fx; fy += o.fy;
    px += o.px; py += o.py; w2 += o.w2; wd += o.wd; morris += o.morris; fdyn += o.fdyn;
  }
};

// F and dF/dr2 (the reference's derivative: none outside the support, nor at r = 0).
template <typename T, int KERNEL>
inline T kernel_f_d(T r2, const Coef<T>& c, T& dfdr2) {
  const T q2 = r2 * c.inv_h2;
  if (KERNEL == 0) {
    const T f = q2 < T(9) ? c.cf * exp_neg(-q2) : T(0);
    dfdr2 = -c.inv_h2 * f;
    return f;
  }
  const bool in = q2 < T(4);
  const T q = sqrt(std::min(q2, T(4)));
  const T s = T(1) - T(0.5) * q;
  dfdr2 = (in && q2 > T(0)) ? T(-0.75) * c.cf * s * s * c.inv_h2 / q : T(0);
  return in ? c.cf * s * s * s : T(0);
}

// The reverse of head(): hb its cotangent, into the cotangents of its arguments.
template <typename T, bool ROT>
inline void head_bar(const Coef<T>& c, T mx, T my, T rx, T ry, T hb, T& mxb, T& myb, T& rxb,
                     T& ryb, CoefBar<T>& cb) {
  cb.fx += hb * rx;
  cb.fy += hb * ry;
  rxb += hb * c.fx;
  ryb += hb * c.fy;
  if (ROT) {
    const T dx = mx - c.px, dy = my - c.py;
    cb.w2 += hb * (dx * rx + dy * ry);
    cb.wd += hb * (dy * rx - dx * ry);
    rxb += hb * (c.w2 * dx + c.wd * dy);
    ryb += hb * (c.w2 * dy - c.wd * dx);
    const T dxb = hb * (c.w2 * rx - c.wd * ry), dyb = hb * (c.w2 * ry + c.wd * rx);
    mxb += dxb;
    myb += dyb;
    cb.px -= dxb;
    cb.py -= dyb;
  }
}

// The reverse of pair(): W the cotangent of its terms; adds the cotangents of target a's
// and source b's inputs to A and B, of the constants to cb; t gets the pair's terms.
template <typename T, int KERNEL, int VISC, bool ROT>
inline void pair_bar(const Coef<T>& c, T xa, T ya, T ua, T va, T pa, T ia, T da, T xb, T yb,
                     T ub, T vb, T pb, T ib, T db, const Terms<T>& W, Bar7<T>& A, Bar7<T>& B,
                     CoefBar<T>& cb, Terms<T>& t) {
  T rx = xa - xb;
  rx = rx - c.length * nearbyint(rx * c.inv_length);
  const T ry = ya - yb;
  const T r2 = rx * rx + ry * ry;
  T dfdr2;
  const T f = kernel_f_d<T, KERNEL>(r2, c, dfdr2);
  const T du = ua - ub, dv = va - vb;
  const T vr = du * rx + dv * ry;
  const T re = r2 + c.eps_h2;
  T s = pa + pb, cl = 0, rb = 1, pi = 0;
  if (VISC == 1) {
    cl = T(8) * c.nu * ia * ib * vr / re;
    s = s - cl;
  }
  const bool compress = VISC == 2 && vr < T(0);
  if (VISC == 2) {
    rb = T(1) + T(0.5) * (da + db);
    pi = -c.visc_art * vr / (rb * re);
    s = s + (compress ? pi : T(0));
  }
  const T g = f * s;
  const T q = VISC == 3 ? ia * ib * r2 / re : T(0);
  const T mxm = xa - T(0.5) * rx, mym = ya - T(0.5) * ry;
  const T hd = head<T, ROT>(c, mxm, mym, rx, ry);
  const T dd = (da - db) - hd * c.inv_cs2;
  t.gx = g * rx; t.gy = g * ry; t.mx = f * q * du; t.my = f * q * dv; t.fvr = f * vr;
  t.fdyn = f * dd;
  // reverse
  T rxb = W.gx * g, ryb = W.gy * g;
  const T gb = W.gx * rx + W.gy * ry;
  T fb = gb * s + W.fvr * vr + W.fdyn * dd;
  const T sb = gb * f;
  T r2b = 0, vrb = W.fvr * f, dub = 0, dvb = 0;
  if (VISC == 3) {
    const T kb = W.mx * du + W.my * dv, k = f * q;
    dub += W.mx * k;
    dvb += W.my * k;
    fb += kb * q;
    const T kf = kb * f;
    A.i += kf * ib * r2 / re;
    B.i += kf * ia * r2 / re;
    r2b += kf * ia * ib * c.eps_h2 / (re * re);
    cb.eps -= kf * ia * ib * r2 / (re * re);
  }
  const T tf = W.fdyn * f;
  A.d += tf;
  B.d -= tf;
  cb.ics -= tf * hd;
  T mxb = 0, myb = 0;
  head_bar<T, ROT>(c, mxm, mym, rx, ry, -tf * c.inv_cs2, mxb, myb, rxb, ryb, cb);
  A.x += mxb;
  A.y += myb;
  rxb -= T(0.5) * mxb;
  ryb -= T(0.5) * myb;
  A.p += sb;
  B.p += sb;
  if (VISC == 1) {
    const T k8 = -sb * T(8) / re;  // the cotangent of cl, over its factors' product
    cb.nu += k8 * ia * ib * vr;
    A.i += k8 * c.nu * ib * vr;
    B.i += k8 * c.nu * ia * vr;
    vrb += k8 * c.nu * ia * ib;
    const T reb = sb * cl / re;
    r2b += reb;
    cb.eps += reb;
  }
  if (VISC == 2 && compress) {
    cb.art -= sb * vr / (rb * re);
    vrb -= sb * c.visc_art / (rb * re);
    const T rbb = -sb * pi / rb;
    A.d += T(0.5) * rbb;
    B.d += T(0.5) * rbb;
    const T reb = -sb * pi / re;
    r2b += reb;
    cb.eps += reb;
  }
  dub += vrb * rx;
  dvb += vrb * ry;
  rxb += vrb * du;
  ryb += vrb * dv;
  A.u += dub; B.u -= dub; A.v += dvb; B.v -= dvb;
  r2b += fb * dfdr2;
  rxb += T(2) * rx * r2b;
  ryb += T(2) * ry * r2b;
  A.x += rxb; B.x -= rxb; A.y += ryb; B.y -= ryb;
}

// The reverse of ghost_pair(): into a's cotangents Aa, b's row of fb [P, 8], the family's
// map cotangents mb [11] and cb.
template <typename T, int KERNEL, int VISC, bool ROT>
inline void ghost_pair_bar(const Coef<T>& c, const Src<T>& s, const T* m, int64_t b, T xa,
                           T ya, T ua, T va, T pa, T ia, T da, const Terms<T>& W, Bar7<T>& Aa,
                           T* fb, T* mb, CoefBar<T>& cb, Terms<T>& t) {
  const T xb = s.x(b), yb = s.y(b), ub = s.u(b), vb = s.v(b), ib = s.inv(b), db = s.d(b);
  const T gxb = m[1] + m[0] * xb, gyb = m[3] + m[2] * yb;
  const T hmx = T(0.5) * (gxb + xb), hmy = T(0.5) * (gyb + yb), hrx = gxb - xb, hry = gyb - yb;
  const T hd = c.hydro * head<T, ROT>(c, hmx, hmy, hrx, hry);
  const T pq = s.p(b) + (T(1) + db) * hd;
  Bar7<T> G;
  pair_bar<T, KERNEL, VISC, ROT>(c, xa, ya, ua, va, pa, ia, da, gxb, gyb, m[5] + m[4] * ub,
                                 m[7] + m[6] * vb, pq * ib * ib, ib,
                                 db + c.diff * hd * c.inv_cs2, W, Aa, G, cb, t);
  T* o = fb + 8 * b;
  mb[5] += G.u; mb[4] += G.u * ub; o[2] += G.u * m[4];
  mb[7] += G.v; mb[6] += G.v * vb; o[3] += G.v * m[6];
  o[6] += G.d + G.p * hd * ib * ib;
  cb.ics += G.d * c.diff * hd;
  const T hdb = G.d * c.diff * c.inv_cs2 + G.p * (T(1) + db) * ib * ib;
  o[7] += G.p * ib * ib;
  o[5] += G.i + T(2) * G.p * pq * ib;
  T gxb_b = G.x, gyb_b = G.y;
  T mxb = 0, myb = 0, rxb = 0, ryb = 0;
  head_bar<T, ROT>(c, hmx, hmy, hrx, hry, c.hydro * hdb, mxb, myb, rxb, ryb, cb);
  gxb_b += T(0.5) * mxb + rxb;
  gyb_b += T(0.5) * myb + ryb;
  o[0] += T(0.5) * mxb - rxb + gxb_b * m[0];
  o[1] += T(0.5) * myb - ryb + gyb_b * m[2];
  mb[1] += gxb_b; mb[0] += gxb_b * xb;
  mb[3] += gyb_b; mb[2] += gyb_b * yb;
}

template <typename T>
inline void add_bar(T* o, const Bar7<T>& b) {
  o[0] += b.x; o[1] += b.y; o[2] += b.u; o[3] += b.v; o[4] += b.p; o[5] += b.i; o[6] += b.d;
}

// The reverse of rows(): the same pairs, each one's cotangents into fb [P, 8], mb [F, 11]
// and cb. W [n]: the cotangents of each particle's summed terms (from ct by finish's
// reverse); ct [3, n] itself for cb's sums.
template <typename T, int KERNEL, int VISC, bool ROT>
void rows_bar(const T* fields, const int32_t* idx, const T* fams, const T* sc,
              const Terms<T>* W, const T* ct, T* fb, T* mb, CoefBar<T>& cb, const Shape& sh,
              const Coef<T>& c, int64_t begin, int64_t end) {
  const Src<T> s{fields};
  const bool fluid = !sh.walls_only;
  const T r_band = sc[10];
  const int64_t K = sh.K, n = sh.N;
  const T *cx = ct, *cy = ct + n, *cd = ct + 2 * n;
  std::vector<int32_t> sel_store(static_cast<size_t>(K + 16));  // room for whole vectors
  int32_t* sel = sel_store.data();
  std::vector<T> out(static_cast<size_t>(6 * (K + 16)));  // fluid_pairs_simd's terms
  for (int64_t a = begin; a < end; ++a) {
    const T xa = s.x(a), ya = s.y(a), ua = s.u(a), va = s.v(a), pa = s.pt(a), ia = s.inv(a),
            da = s.d(a);
    const int32_t* row = idx + a * K;
    const Terms<T>& wa = W[a];
    Bar7<T> Aa;
    int64_t m = fluid ? fluid_slots<T, KERNEL>(c, s, row, K, a, xa, ya, sel) : 0;
    for (int64_t k = 0; k < m; ++k) {
      const int32_t b = sel[k];
      const Terms<T>& wb = W[b];
      Terms<T> w, t;  // b sees gx, gy, mx, my, fdyn negated
      w.gx = wa.gx - wb.gx; w.gy = wa.gy - wb.gy; w.mx = wa.mx - wb.mx; w.my = wa.my - wb.my;
      w.fvr = wa.fvr + wb.fvr; w.fdyn = wa.fdyn - wb.fdyn;
      Bar7<T> Bb;
      pair_bar<T, KERNEL, VISC, ROT>(c, xa, ya, ua, va, pa, ia, da, s.x(b), s.y(b), s.u(b),
                                     s.v(b), s.pt(b), s.inv(b), s.d(b), w, Aa, Bb, cb, t);
      add_bar(fb + 8 * b, Bb);
      cb.morris += (cx[a] - cx[b]) * t.mx + (cy[a] - cy[b]) * t.my;
      cb.fdyn += (cd[a] - cd[b]) * t.fdyn;
    }
    for (int64_t f = 0; f < sh.F; ++f) {
      const T* fm = fams + f * kFamily;
      if (!in_band(fm, xa, ya, r_band)) continue;
      m = image_slots<T, KERNEL>(c, s, fm, row, K, n, a, xa, ya, sel);
      for (int64_t k = 0; k < m; ++k) {
        Terms<T> t;
        ghost_pair_bar<T, KERNEL, VISC, ROT>(c, s, fm, sel[k], xa, ya, ua, va, pa, ia, da, wa,
                                             Aa, fb, mb + f * kFamily, cb, t);
        cb.morris += cx[a] * t.mx + cy[a] * t.my;
        cb.fdyn += cd[a] * t.fdyn;
      }
    }
    add_bar(fb + 8 * a, Aa);
  }
}

template <typename T, int KERNEL, bool ROT>
void by_viscosity_bar(int64_t visc, const T* f, const int32_t* i, const T* fm, const T* sc,
                      const Terms<T>* W, const T* ct, T* fb, T* mb, CoefBar<T>& cb,
                      const Shape& sh, const Coef<T>& c, int64_t b, int64_t e) {
  switch (visc) {
    case 1: rows_bar<T, KERNEL, 1, ROT>(f, i, fm, sc, W, ct, fb, mb, cb, sh, c, b, e); break;
    case 2: rows_bar<T, KERNEL, 2, ROT>(f, i, fm, sc, W, ct, fb, mb, cb, sh, c, b, e); break;
    case 3: rows_bar<T, KERNEL, 3, ROT>(f, i, fm, sc, W, ct, fb, mb, cb, sh, c, b, e); break;
    default: rows_bar<T, KERNEL, 0, ROT>(f, i, fm, sc, W, ct, fb, mb, cb, sh, c, b, e); break;
  }
}

template <typename T>
void by_kernel_bar(int64_t kernel, bool rolling, int64_t visc, const T* f, const int32_t* i,
                   const T* fm, const T* sc, const Terms<T>* W, const T* ct, T* fb, T* mb,
                   CoefBar<T>& cb, const Shape& sh, const Coef<T>& c, int64_t b, int64_t e) {
  if (kernel == 0 && !rolling)
    by_viscosity_bar<T, 0, false>(visc, f, i, fm, sc, W, ct, fb, mb, cb, sh, c, b, e);
  else if (kernel == 0)
    by_viscosity_bar<T, 0, true>(visc, f, i, fm, sc, W, ct, fb, mb, cb, sh, c, b, e);
  else if (!rolling)
    by_viscosity_bar<T, 1, false>(visc, f, i, fm, sc, W, ct, fb, mb, cb, sh, c, b, e);
  else
    by_viscosity_bar<T, 1, true>(visc, f, i, fm, sc, W, ct, fb, mb, cb, sh, c, b, e);
}

// The reverse of finish(): the cotangents W [n] of each particle's summed terms.
template <typename T>
void finish_bar(const T* ct, const T* sc, const Coef<T>& c, bool diffusion, bool morris,
                int64_t n, Terms<T>* W) {
  const T h = sc[0], v0 = sc[1], cs = sc[4];
  const T dcoef = diffusion ? T(2) * sc[6] * h * cs * v0 : T(0);
  const T mcoef = morris ? T(2) * c.nu * v0 : T(0);
  for (int64_t a = 0; a < n; ++a) {
    const T cx = ct[a], cy = ct[n + a], cd = ct[2 * n + a];
    W[a].gx = -v0 * cx; W[a].gy = -v0 * cy; W[a].mx = mcoef * cx; W[a].my = mcoef * cy;
    W[a].fvr = v0 * cd; W[a].fdyn = dcoef * cd;
  }
}

// The cotangents of the scalar row from cb (the constants' cotangents, by the chain rule
// through coefficients()).
template <typename T>
void scalars_bar(const CoefBar<T>& cb, const T* sc, bool diffusion, bool morris, T* sb) {
  const T h = sc[0], v0 = sc[1], alpha = sc[3], cs = sc[4];
  for (int i = 0; i < kScalars; ++i) sb[i] = T(0);
  sb[2] = cb.nu + (morris ? T(2) * v0 * cb.morris : T(0));
  sb[3] = cb.art * h * cs;
  sb[4] = cb.art * alpha * h - T(2) * cb.ics / (cs * cs * cs) +
          (diffusion ? T(2) * sc[6] * h * v0 * cb.fdyn : T(0));
  sb[5] = cb.eps * h * h;
  sb[6] = diffusion ? T(2) * h * cs * v0 * cb.fdyn : T(0);
  sb[7] = cb.fx;
  sb[8] = cb.fy;
  sb[11] = cb.px;
  sb[12] = cb.py;
  sb[13] = cb.w2;
  sb[14] = cb.wd;
}

template <typename T>
ffi::Error pairs_vjp_impl(ffi::ThreadPool pool, ffi::AnyBuffer fields, ffi::AnyBuffer idx,
                          ffi::AnyBuffer fams, ffi::AnyBuffer scalars, ffi::AnyBuffer cts,
                          ffi::Result<ffi::AnyBuffer> d_fields, ffi::Result<ffi::AnyBuffer> d_fams,
                          ffi::Result<ffi::AnyBuffer> d_scalars, int64_t kernel,
                          int64_t viscosity, bool hydrostatic, bool diffusion, bool periodic,
                          bool rolling, bool walls_only, int64_t threads) {
  auto fd = fields.dimensions();
  auto id = idx.dimensions();
  auto md = fams.dimensions();
  if (fd.size() < 2 || id.size() < 2 || md.size() < 2)
    return ffi::Error::InvalidArgument("sphjax pairs vjp: a buffer has too few dimensions");
  const int64_t B = batch_of(fields, 2);
  const Shape sh{fd[fd.size() - 2], id[id.size() - 2], id.back(), md[md.size() - 2], walls_only};
  if (fd.back() != 8 || sh.N + 1 != sh.P || md.back() != kFamily ||
      batch_of(idx, 2) != B || batch_of(fams, 2) != B || batch_of(scalars, 1) != B ||
      scalars.dimensions().back() != kScalars || batch_of(cts, 2) != B ||
      cts.dimensions().back() != sh.N)
    return ffi::Error::InvalidArgument("sphjax pairs vjp: buffer shapes do not agree");
  const T* F = reinterpret_cast<const T*>(fields.untyped_data());
  const int32_t* IX = reinterpret_cast<const int32_t*>(idx.untyped_data());
  const T* FM = reinterpret_cast<const T*>(fams.untyped_data());
  const T* S = reinterpret_cast<const T*>(scalars.untyped_data());
  const T* CT = reinterpret_cast<const T*>(cts.untyped_data());
  T* DF = reinterpret_cast<T*>(d_fields->untyped_data());
  T* DM = reinterpret_cast<T*>(d_fams->untyped_data());
  T* DS = reinterpret_cast<T*>(d_scalars->untyped_data());
  const int64_t n = sh.N, P = sh.P, nf = sh.F * kFamily;
  int64_t shares = std::min<int64_t>(threads, std::max<int64_t>(pool.num_threads(), 1));
  shares = std::max<int64_t>(1, std::min<int64_t>(shares, n / 256));
  std::vector<Terms<T>> W(static_cast<size_t>(n));
  // Per share: its own field and map cotangents (a pair adds to both its particles).
  std::vector<T> fbar(static_cast<size_t>(shares * 8 * P)), mbar(static_cast<size_t>(shares * nf));
  std::vector<CoefBar<T>> cbar(static_cast<size_t>(shares));
  for (int64_t bi = 0; bi < B; ++bi) {
    const T* f = F + bi * 8 * P;
    const int32_t* ix = IX + bi * n * sh.K;
    const T* fm = FM + bi * nf;
    const T* sc = S + bi * kScalars;
    const T* ct = CT + bi * 3 * n;
    const Coef<T> c = coefficients(sc, static_cast<int>(kernel), hydrostatic, diffusion, periodic);
    finish_bar(ct, sc, c, diffusion, viscosity == 3, n, W.data());
    std::fill(fbar.begin(), fbar.end(), T(0));
    std::fill(mbar.begin(), mbar.end(), T(0));
    std::fill(cbar.begin(), cbar.end(), CoefBar<T>{});
    in_shares(pool, shares, n, [&](int64_t lo, int64_t hi, int64_t j) {
      by_kernel_bar<T>(kernel, rolling, viscosity, f, ix, fm, sc, W.data(), ct,
                       &fbar[j * 8 * P], &mbar[j * nf], cbar[j], sh, c, lo, hi);
    });
    for (int64_t j = 1; j < shares; ++j) {
      for (int64_t i = 0; i < 8 * P; ++i) fbar[i] += fbar[j * 8 * P + i];
      for (int64_t i = 0; i < nf; ++i) mbar[i] += mbar[j * nf + i];
      cbar[0] += cbar[j];
    }
    std::copy(fbar.begin(), fbar.begin() + 8 * P, DF + bi * 8 * P);
    std::copy(mbar.begin(), mbar.begin() + nf, DM + bi * nf);
    scalars_bar(cbar[0], sc, diffusion, viscosity == 3, DS + bi * kScalars);
  }
  return ffi::Error::Success();
}

// ---- The neighbour list: a cell list built in one pass (sphjax.pairs.rebuild_list) ----
//
// For positions x [B, n, 2]: each particle's row [K] of the particles within the cutoff
// r_c (squared distance ≤ r_c² (1 + 64 eps), the periodic x wrapped), in cell order, padded
// with n; and the longest row's true length (more than K: the list overflowed, and the
// rows hold their first K). The cells are r_c or wider over the domain with a margin of
// 2 r_c beyond its walls (sphjax.neighbours' grid); a particle outside them, or not finite,
// lists nothing and is listed by none (the driver reports a blow-up).
template <typename T>
void cell_list(const T* x, int64_t n, int64_t K, double rc, double length, double height,
               bool periodic, int32_t* idx, int32_t& longest) {
  const double m = periodic ? 0.0 : 2.0 * rc;
  const double x0 = -m, lx = length + 2.0 * m, y0 = -2.0 * rc, ly = height + 4.0 * rc;
  const int64_t ncx = std::max<int64_t>(1, static_cast<int64_t>(lx / rc));
  const int64_t ncy = std::max<int64_t>(1, static_cast<int64_t>(ly / rc));
  const double cw = lx / double(ncx), ch = ly / double(ncy);
  std::vector<int64_t> cell(static_cast<size_t>(n));
  std::vector<int64_t> start(static_cast<size_t>(ncx * ncy + 2), 0);
  for (int64_t i = 0; i < n; ++i) {
    double px = double(x[2 * i]) - x0, py = double(x[2 * i + 1]) - y0;
    if (periodic) px -= lx * std::floor(px / lx);
    const bool on = std::isfinite(px) && std::isfinite(py) && px >= 0 && px < lx && py >= 0 &&
                    py < ly;
    cell[i] = on ? std::min<int64_t>(int64_t(py / ch), ncy - 1) * ncx +
                       std::min<int64_t>(int64_t(px / cw), ncx - 1)
                 : ncx * ncy;  // the bucket after the last cell, which no search visits
    ++start[cell[i] + 1];
  }
  for (int64_t c = 0; c <= ncx * ncy; ++c) start[c + 1] += start[c];
  std::vector<int32_t> order(static_cast<size_t>(n));
  {
    std::vector<int64_t> fill(start.begin(), start.end() - 1);
    for (int64_t i = 0; i < n; ++i) order[fill[cell[i]]++] = static_cast<int32_t>(i);
  }
  // The positions in cell order, so that a row of cells is one contiguous run.
  std::vector<T> sx(static_cast<size_t>(n)), sy(static_cast<size_t>(n));
  for (int64_t k = 0; k < n; ++k) {
    sx[k] = x[2 * order[k]];
    sy[k] = x[2 * order[k] + 1];
  }
  const T cut2 = T(rc * rc * (1.0 + 64.0 * std::numeric_limits<T>::epsilon()));
  const T len = T(length), inv_len = periodic ? T(1.0 / length) : T(0);
  std::vector<int32_t> buf(static_cast<size_t>(n) + 1);  // a row's candidates that pass
  int32_t most = 0;
  for (int64_t i = 0; i < n; ++i) {
    int32_t* row = idx + i * K;
    int64_t count = 0;
    const int64_t ci = cell[i];
    if (ci < ncx * ncy) {
      const int64_t cy = ci / ncx, cx = ci % ncx;
      // The runs of sorted indices to test: per row of cells, the columns cx-1..cx+1 as one
      // run, or (periodic) each distinct column alone.
      int64_t runs[18], nr = 0;
      for (int64_t r = std::max<int64_t>(cy - 1, 0); r <= std::min<int64_t>(cy + 1, ncy - 1);
           ++r) {
        if (!periodic) {
          const int64_t lo = std::max<int64_t>(cx - 1, 0), hi = std::min<int64_t>(cx + 1, ncx - 1);
          runs[nr++] = start[r * ncx + lo];
          runs[nr++] = start[r * ncx + hi + 1];
          continue;
        }
        int64_t cols[3], nc = 0;  // a short periodic domain has fewer than three
        for (int64_t d = -1; d <= 1; ++d) {
          const int64_t c = (cx + d + ncx) % ncx;
          bool seen = false;
          for (int64_t e = 0; e < nc; ++e) seen = seen || cols[e] == c;
          if (!seen) cols[nc++] = c;
        }
        for (int64_t e = 0; e < nc; ++e) {
          runs[nr++] = start[r * ncx + cols[e]];
          runs[nr++] = start[r * ncx + cols[e] + 1];
        }
      }
      const T xi = x[2 * i], yi = x[2 * i + 1];
      const int32_t self = static_cast<int32_t>(i);
      for (int64_t q = 0; q < nr; q += 2) {
        for (int64_t k = runs[q]; k < runs[q + 1]; ++k) {  // branchless: kept or overwritten
          T dx = xi - sx[k];
          dx = dx - len * std::nearbyint(dx * inv_len);
          const T dy = yi - sy[k];
          buf[count] = order[k];
          count += (dx * dx + dy * dy <= cut2) & (order[k] != self);
        }
      }
    }
    const int64_t kept = std::min<int64_t>(count, K);
    std::copy(buf.begin(), buf.begin() + kept, row);
    std::fill(row + kept, row + K, static_cast<int32_t>(n));
    most = std::max<int32_t>(most, static_cast<int32_t>(count));
  }
  longest = most;
}

template <typename T>
ffi::Error list_impl(ffi::AnyBuffer x, ffi::Result<ffi::AnyBuffer> idx,
                     ffi::Result<ffi::AnyBuffer> longest, double cutoff, double length,
                     double height, bool periodic) {
  auto xd = x.dimensions();
  auto id = idx->dimensions();
  if (xd.size() < 2 || xd.back() != 2 || id.size() < 2 || id[id.size() - 2] != xd[xd.size() - 2])
    return ffi::Error::InvalidArgument("sphjax list: positions [..., n, 2], rows [..., n, K]");
  const int64_t n = xd[xd.size() - 2], K = id.back(), B = batch_of(x, 2);
  const T* X = reinterpret_cast<const T*>(x.untyped_data());
  int32_t* I = reinterpret_cast<int32_t*>(idx->untyped_data());
  int32_t* L = reinterpret_cast<int32_t*>(longest->untyped_data());
  for (int64_t b = 0; b < B; ++b)
    cell_list<T>(X + b * 2 * n, n, K, cutoff, length, height, periodic, I + b * n * K, L[b]);
  return ffi::Error::Success();
}

}  // namespace

// Every handler's context and first inputs (fields, idx, fams, scalars), and its
// attributes (sphjax.pairs._attributes).
#define SPHJAX_INPUTS                                                            \
  Ctx<ffi::ThreadPool>().Arg<ffi::AnyBuffer>().Arg<ffi::AnyBuffer>()             \
      .Arg<ffi::AnyBuffer>().Arg<ffi::AnyBuffer>()
#define SPHJAX_ATTRIBUTES                                                        \
  Attr<int64_t>("kernel").Attr<int64_t>("viscosity").Attr<bool>("hydrostatic") \
      .Attr<bool>("diffusion").Attr<bool>("periodic").Attr<bool>("rolling")    \
      .Attr<bool>("walls_only").Attr<int64_t>("threads")

// SPHJAX_PART (0, 1, 2, 3) compiles one family of handlers alone (values, adjoint, tangent,
// the neighbour list), so that sphjax.pairs.build compiles them in parallel; without it, all.
// A family is its implementation in float and in double, bound alike.
#define SPHJAX_FAMILY(NAME, IMPL, BINDING)                                       \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(NAME##F32, IMPL<float>, BINDING);                \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(NAME##F64, IMPL<double>, BINDING)

// The sums: the sums out.
#define SPHJAX_BINDING ffi::Ffi::Bind().SPHJAX_INPUTS.Ret<ffi::AnyBuffer>().SPHJAX_ATTRIBUTES
#if !defined(SPHJAX_PART) || SPHJAX_PART == 0
SPHJAX_FAMILY(SphjaxPairs, pairs_impl, SPHJAX_BINDING);
#endif

// The adjoint: the cotangent of out in; those of fields, fams and scalars out.
#define SPHJAX_VJP_BINDING                                                       \
  ffi::Ffi::Bind().SPHJAX_INPUTS.Arg<ffi::AnyBuffer>().Ret<ffi::AnyBuffer>()     \
      .Ret<ffi::AnyBuffer>().Ret<ffi::AnyBuffer>().SPHJAX_ATTRIBUTES
#if !defined(SPHJAX_PART) || SPHJAX_PART == 1
SPHJAX_FAMILY(SphjaxPairsVjp, pairs_vjp_impl, SPHJAX_VJP_BINDING);
#endif

// The tangent: the tangents of fields, fams and scalars in; that of out out.
#define SPHJAX_JVP_BINDING                                                       \
  ffi::Ffi::Bind().SPHJAX_INPUTS.Arg<ffi::AnyBuffer>().Arg<ffi::AnyBuffer>()     \
      .Arg<ffi::AnyBuffer>().Ret<ffi::AnyBuffer>().SPHJAX_ATTRIBUTES
#if !defined(SPHJAX_PART) || SPHJAX_PART == 2
SPHJAX_FAMILY(SphjaxPairsJvp, pairs_jvp_impl, SPHJAX_JVP_BINDING);
#endif

// The neighbour list: positions in; rows and the longest row's length out.
#define SPHJAX_LIST_BINDING                                                      \
  ffi::Ffi::Bind().Arg<ffi::AnyBuffer>().Ret<ffi::AnyBuffer>().Ret<ffi::AnyBuffer>() \
      .Attr<double>("cutoff").Attr<double>("length").Attr<double>("height")      \
      .Attr<bool>("periodic")
#if !defined(SPHJAX_PART) || SPHJAX_PART == 3
SPHJAX_FAMILY(SphjaxList, list_impl, SPHJAX_LIST_BINDING);
#endif
