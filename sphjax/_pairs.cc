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
#include <mutex>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr double kE9 = 1.2340980408667956e-04;  // exp(-9)
constexpr double kPi = 3.14159265358979323846;
constexpr double kGaussNorm = 1.0 / (kPi * (1.0 - 10.0 * kE9));
constexpr double kWendlandNorm = 7.0 / (4.0 * kPi);
constexpr int kScalars = 15;
constexpr int kFamily = 11;

// exp(x) for x <= 0, in a form the compiler vectorises: Cody-Waite reduction to
// |r| <= ln2/2 and Cephes's polynomial (float) or rational (double) approximation, within a
// few units in the last place of std::exp. Arguments below the cutoff give 0-ish (masked).
inline float exp_neg(float x) {
  x = std::max(x, -80.0f);
  const float n = std::floor(x * 1.44269504088896341f + 0.5f);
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
  const double n = std::floor(x * 1.4426950408889634073599 + 0.5);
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
  const T s = T(1) - T(0.5) * std::sqrt(std::min(q2, T(4)));
  return q2 < T(4) ? c.cf * s * s * s : T(0);
}

// One pair within the support: target (xa..da) with source (xb..db, ib).
template <typename T, int KERNEL, int VISC, bool ROT>
inline void pair(const Coef<T>& c, T xa, T ya, T ua, T va, T pa, T ia, T da, T xb, T yb, T ub,
                 T vb, T pb, T ib, T db, Terms<T>& t) {
  T rx = xa - xb;
  rx = rx - c.length * std::nearbyint(rx * c.inv_length);  // periodic (else length = 0)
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
  if (kind == 0) return std::abs(xa - fam[9]) < r;
  if (kind == 1) return std::abs(ya - fam[10]) < r;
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
  const T sup2 = KERNEL == 0 ? T(9) : T(4);  // the support, in q^2
  const int64_t K = sh.K, n = sh.N;
  std::vector<int32_t> sel_store(static_cast<size_t>(K + 1));
  int32_t* sel = sel_store.data();
  for (int64_t a = begin; a < end; ++a) {
    const T xa = s.x(a), ya = s.y(a), ua = s.u(a), va = s.v(a), pa = s.pt(a), ia = s.inv(a),
            da = s.d(a);
    const int32_t* row = idx + a * K;
    Terms<T> own;
    // The slots that interact, compacted without branches (which the slots' order would
    // make unpredictable), then evaluated: each pair once, from its lower index's row.
    int64_t m = 0;
    for (int64_t k = 0; k < K * fluid; ++k) {
      const int32_t b = row[k];  // the pad (n) lies outside every support
      T rx = xa - s.x(b);
      rx = rx - c.length * std::nearbyint(rx * c.inv_length);
      const T ry = ya - s.y(b);
      sel[m] = b;
      m += (b > a) & ((rx * rx + ry * ry) * c.inv_h2 < sup2);
    }
    for (int64_t k = 0; k < m; ++k) {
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
      m = 0;
      for (int64_t k = 0; k <= K; ++k) {  // the images of the row and of a itself
        const int32_t b = k < K ? row[k] : static_cast<int32_t>(a);
        T rx = xa - (fm[1] + fm[0] * s.x(b));
        rx = rx - c.length * std::nearbyint(rx * c.inv_length);
        const T ry = ya - (fm[3] + fm[2] * s.y(b));
        sel[m] = b;
        m += (b < n) & ((rx * rx + ry * ry) * c.inv_h2 < sup2);
      }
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

template <typename T>
ffi::Error pairs_impl(ffi::ThreadPool pool, ffi::AnyBuffer fields, ffi::AnyBuffer idx,
                      ffi::AnyBuffer fams, ffi::AnyBuffer scalars,
                      ffi::Result<ffi::AnyBuffer> out, int64_t kernel, int64_t viscosity,
                      bool hydrostatic, bool diffusion, bool periodic, bool rolling,
                      bool walls_only, int64_t threads) {
  auto fd = fields.dimensions();
  auto id = idx.dimensions();
  auto md = fams.dimensions();
  if (fd.size() < 2 || id.size() < 2 || md.size() < 2)
    return ffi::Error::InvalidArgument("sphjax pairs: a buffer has too few dimensions");
  const int64_t B = batch_of(fields, 2);
  const Shape sh{fd[fd.size() - 2], id[id.size() - 2], id.back(), md[md.size() - 2], walls_only};
  if (fd.back() != 8 || sh.N + 1 != sh.P || md.back() != kFamily ||
      batch_of(idx, 2) != B || batch_of(fams, 2) != B || batch_of(scalars, 1) != B ||
      scalars.dimensions().back() != kScalars)
    return ffi::Error::InvalidArgument("sphjax pairs: buffer shapes do not agree");
  const T* F = reinterpret_cast<const T*>(fields.untyped_data());
  const int32_t* IX = reinterpret_cast<const int32_t*>(idx.untyped_data());
  const T* FM = reinterpret_cast<const T*>(fams.untyped_data());
  const T* S = reinterpret_cast<const T*>(scalars.untyped_data());
  T* O = reinterpret_cast<T*>(out->untyped_data());
  const int64_t n = sh.N;
  int64_t shares = std::min<int64_t>(threads, std::max<int64_t>(pool.num_threads(), 1));
  shares = std::max<int64_t>(1, std::min<int64_t>(shares, n / 256));  // worth a task
  // One accumulator per share: a share's pairs add to particles of other shares' rows.
  std::vector<Terms<T>> acc(static_cast<size_t>(shares * n));
  for (int64_t bi = 0; bi < B; ++bi) {
    const T* f = F + bi * 8 * sh.P;
    const int32_t* ix = IX + bi * n * sh.K;
    const T* fm = FM + bi * sh.F * kFamily;
    const T* sc = S + bi * kScalars;
    const Coef<T> c = coefficients(sc, static_cast<int>(kernel), hydrostatic, diffusion, periodic);
    std::fill(acc.begin(), acc.end(), Terms<T>{});
    // Rows split so that the shares hold about equal numbers of pairs (row a evaluates its
    // neighbours above a: about K (n - a) / n of them).
    auto bound = [&](int64_t j) {
      return static_cast<int64_t>(n * (1.0 - std::sqrt(1.0 - double(j) / double(shares))));
    };
    auto run = [&](int64_t j) {
      const int64_t lo = bound(j), hi = j + 1 == shares ? n : bound(j + 1);
      by_kernel<T>(kernel, rolling, viscosity, f, ix, fm, sc, &acc[j * n], sh, c, lo, hi);
    };
    if (shares > 1) {
      std::mutex mu;
      std::condition_variable cv;
      int64_t left = shares - 1;
      for (int64_t j = 1; j < shares; ++j) {
        pool.Schedule([&, j] {
          run(j);
          std::lock_guard<std::mutex> lock(mu);
          if (--left == 0) cv.notify_one();
        });
      }
      run(0);
      std::unique_lock<std::mutex> lock(mu);
      cv.wait(lock, [&] { return left == 0; });
      for (int64_t j = 1; j < shares; ++j)
        for (int64_t a = 0; a < n; ++a) acc[a] += acc[j * n + a];
    } else {
      run(0);
    }
    finish(acc.data(), sc, c, diffusion, viscosity == 3, n, O + bi * 3 * n);
  }
  return ffi::Error::Success();
}

}  // namespace

#define SPHJAX_PAIRS_HANDLER(NAME, T)                          \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(NAME, pairs_impl<T>,           \
                                ffi::Ffi::Bind()               \
                                    .Ctx<ffi::ThreadPool>()    \
                                    .Arg<ffi::AnyBuffer>()     \
                                    .Arg<ffi::AnyBuffer>()     \
                                    .Arg<ffi::AnyBuffer>()     \
                                    .Arg<ffi::AnyBuffer>()     \
                                    .Ret<ffi::AnyBuffer>()     \
                                    .Attr<int64_t>("kernel")   \
                                    .Attr<int64_t>("viscosity") \
                                    .Attr<bool>("hydrostatic") \
                                    .Attr<bool>("diffusion")   \
                                    .Attr<bool>("periodic")    \
                                    .Attr<bool>("rolling")     \
                                    .Attr<bool>("walls_only")  \
                                    .Attr<int64_t>("threads"));

SPHJAX_PAIRS_HANDLER(SphjaxPairsF32, float)
SPHJAX_PAIRS_HANDLER(SphjaxPairsF64, double)
