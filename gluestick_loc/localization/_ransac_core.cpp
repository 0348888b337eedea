// Compiled inner loop of the hybrid point+line RANSAC (gluestick_loc.localization.hybrid_ransac).
//
// One call runs the sequential loop of ``estimate_pose`` -- adaptive solver choice, sampling, a
// PoseLib minimal solver, cheirality, truncated MSAC scoring with an exact early exit -- until a
// sample beats the best cost so far, a stopping rule holds or the iteration budget is spent. The
// caller (Python) then does what happens rarely: local optimisation of an improvement, the new
// inlier ratios, the final refinement. The Python loop stays the reference the tests compare with.
//
// The minimal solvers are PoseLib's own (p3p, p2p1ll, p1p2ll, p3ll): ``bind`` looks them up in the
// poselib extension module Python has already loaded, so both loops solve with the same code.
// Their arguments are std::vector<Eigen::Vector3d> and std::vector<poselib::CameraPose>; the
// structs below have the same layout (three doubles; a quaternion w, x, y, z then a translation,
// 16-byte aligned), which ``bind``'s caller checks against PoseLib's Python binding at import.
//
// Conventions (as in hybrid_ransac.py): poses are world-to-camera, x_cam = R X + t; errors are
// squared pixels of the undistorted pinhole camera; observations are normalised coordinates.

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <dlfcn.h>

#include <cmath>
#include <cstdint>
#include <cstring>
#include <exception>
#include <limits>
#include <new>
#include <vector>

namespace {

struct V3 {
  double v[3];
};
struct alignas(16) PLPose {
  double q[4];  // w, x, y, z
  double t[3];
};
static_assert(sizeof(V3) == 24, "Eigen::Vector3d is three packed doubles");
static_assert(sizeof(PLPose) == 64, "poselib::CameraPose is a Vector4d and a Vector3d");

using Vec3List = std::vector<V3>;
using PoseList = std::vector<PLPose>;
using P3PFn = int (*)(const Vec3List&, const Vec3List&, PoseList*);
using PPLFn = int (*)(const Vec3List&, const Vec3List&, const Vec3List&, const Vec3List&,
                      const Vec3List&, PoseList*);
using P3LFn = int (*)(const Vec3List&, const Vec3List&, const Vec3List&, PoseList*);

P3PFn g_p3p = nullptr;
PPLFn g_p2p1l = nullptr;
PPLFn g_p1p2l = nullptr;
P3LFn g_p3l = nullptr;

const char* kSymbols[4] = {
    "_ZN7poselib3p3pERKSt6vectorIN5Eigen6MatrixIdLi3ELi1ELi0ELi3ELi1EEESaIS3_EES7_PS0_INS_"
    "10CameraPoseESaIS8_EE",
    "_ZN7poselib6p2p1llERKSt6vectorIN5Eigen6MatrixIdLi3ELi1ELi0ELi3ELi1EEESaIS3_EES7_S7_S7_S7_"
    "PS0_INS_10CameraPoseESaIS8_EE",
    "_ZN7poselib6p1p2llERKSt6vectorIN5Eigen6MatrixIdLi3ELi1ELi0ELi3ELi1EEESaIS3_EES7_S7_S7_S7_"
    "PS0_INS_10CameraPoseESaIS8_EE",
    "_ZN7poselib4p3llERKSt6vectorIN5Eigen6MatrixIdLi3ELi1ELi0ELi3ELi1EEESaIS3_EES7_S7_PS0_INS_"
    "10CameraPoseESaIS8_EE",
};

// Solver i needs kPoints[i] points and kLines[i] lines (order of SOLVER_SPECS).
const int kPoints[4] = {3, 2, 1, 0};
const int kLines[4] = {0, 1, 2, 3};
const double kMinViewingPlaneSine = 1e-6;  // solvers.MIN_VIEWING_PLANE_SINE

// Row layouts of the per-query tables the caller packs once.
// points: bearing (3), world point (3), normalised observation (2)
constexpr int PW = 8;
// lines: homogeneous 2D line (3), world endpoint A (3), endpoint B (3), unit direction (3),
//        normalised observed endpoints q1 (2), q2 (2)
constexpr int LW = 16;
// run()'s out: R (9), t (3), cost, index of the solver that drew the sample. Exported as
// OUT_SIZE so that Python refuses a build of an older layout.
constexpr int kOutSize = 14;

// xoshiro256** (Blackman & Vigna), seeded by splitmix64 on the Python side.
struct Rng {
  uint64_t s[4];
  static uint64_t rotl(uint64_t x, int k) { return (x << k) | (x >> (64 - k)); }
  uint64_t next() {
    const uint64_t r = rotl(s[1] * 5, 7) * 9;
    const uint64_t t = s[1] << 17;
    s[2] ^= s[0];
    s[3] ^= s[1];
    s[1] ^= s[2];
    s[0] ^= s[3];
    s[2] ^= t;
    s[3] = rotl(s[3], 45);
    return r;
  }
  double uniform() { return (next() >> 11) * 0x1.0p-53; }  // [0, 1)
  int64_t below(int64_t n) { return (int64_t)(uniform() * (double)n); }
};

// k distinct indices in [0, n) by rejection, k <= 3 <= n or k <= n.
void sample(Rng& rng, int64_t n, int k, int64_t* out) {
  for (;;) {
    for (int i = 0; i < k; ++i) out[i] = rng.below(n);
    bool ok = true;
    for (int i = 0; i < k && ok; ++i)
      for (int j = i + 1; j < k; ++j)
        if (out[i] == out[j]) ok = false;
    if (ok) return;
  }
}

void quat_to_R(const double* q, double* R) {
  const double w = q[0], x = q[1], y = q[2], z = q[3];
  R[0] = 1.0 - 2.0 * (y * y + z * z);
  R[1] = 2.0 * (x * y - w * z);
  R[2] = 2.0 * (x * z + w * y);
  R[3] = 2.0 * (x * y + w * z);
  R[4] = 1.0 - 2.0 * (x * x + z * z);
  R[5] = 2.0 * (y * z - w * x);
  R[6] = 2.0 * (x * z - w * y);
  R[7] = 2.0 * (y * z + w * x);
  R[8] = 1.0 - 2.0 * (x * x + y * y);
}

inline void transform(const double* R, const double* t, const double* X, double* Y) {
  Y[0] = R[0] * X[0] + R[1] * X[1] + R[2] * X[2] + t[0];
  Y[1] = R[3] * X[0] + R[4] * X[1] + R[5] * X[2] + t[1];
  Y[2] = R[6] * X[0] + R[7] * X[1] + R[8] * X[2] + t[2];
}

// Squared reprojection error of point row p (inf behind the camera).
inline double point_error(const double* R, const double* t, const double* p, double fx, double fy) {
  double Y[3];
  transform(R, t, p + 3, Y);
  if (!(Y[2] > 0)) return INFINITY;
  const double iz = 1.0 / Y[2];
  const double du = (Y[0] * iz - p[6]) * fx, dv = (Y[1] * iz - p[7]) * fy;
  return du * du + dv * dv;
}

// Camera-frame endpoints a, b of line row l; false where a line is behind the camera or its
// viewing plane is undefined (the camera centre on the line).
inline bool line_in_front(const double* a, const double* b, double* n) {
  n[0] = a[1] * b[2] - a[2] * b[1];
  n[1] = a[2] * b[0] - a[0] * b[2];
  n[2] = a[0] * b[1] - a[1] * b[0];
  const double n2 = n[0] * n[0] + n[1] * n[1] + n[2] * n[2];
  const double ab2 = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]) * (b[0] * b[0] + b[1] * b[1] + b[2] * b[2]);
  return a[2] > 0 && b[2] > 0 && n2 > ab2 * (kMinViewingPlaneSine * kMinViewingPlaneSine);
}

// Summed squared distances of the observed endpoints to the projected line (inf if invalid).
inline double line_error(const double* R, const double* t, const double* l, double fx, double fy) {
  double a[3], b[3], n[3];
  transform(R, t, l + 3, a);
  transform(R, t, l + 6, b);
  if (!line_in_front(a, b, n)) return INFINITY;
  const double sx = n[0] / fx, sy = n[1] / fy;
  const double s2 = sx * sx + sy * sy;
  if (!(s2 > 0)) return INFINITY;
  const double e1 = n[0] * l[12] + n[1] * l[13] + n[2];
  const double e2 = n[0] * l[14] + n[1] * l[15] + n[2];
  return (e1 * e1 + e2 * e2) / s2;
}

struct Problem {
  const double* P;
  int64_t N;
  const double* L;
  int64_t M;
  double fx, fy, tp2, tl2, wp, wl;
  bool points_first;
};

// Truncated MSAC cost of (R, t), or +inf once it reaches bound (exact: both terms are sums of
// non-negative values).
double msac_cost(const Problem& pr, const double* R, const double* t, double bound) {
  double cost = 0.0;
  for (int pass = 0; pass < 2; ++pass) {
    const bool points = (pass == 0) == pr.points_first;
    double s = 0.0;
    if (points) {
      for (int64_t i = 0; i < pr.N; ++i) {
        const double e = point_error(R, t, pr.P + PW * i, pr.fx, pr.fy);
        s += e < pr.tp2 ? e : pr.tp2;
        if (cost + pr.wp * s >= bound) return INFINITY;
      }
      cost += pr.wp * s;
    } else {
      for (int64_t j = 0; j < pr.M; ++j) {
        const double e = line_error(R, t, pr.L + LW * j, pr.fx, pr.fy);
        s += e < pr.tl2 ? e : pr.tl2;
        if (cost + pr.wl * s >= bound) return INFINITY;
      }
      cost += pr.wl * s;
    }
  }
  return cost;
}

// Scratch vectors reused across samples (the solvers clear and fill them).
struct Scratch {
  Vec3List x, X, l, LX, LV;
  PoseList poses;
  Scratch() {
    for (Vec3List* v : {&x, &X, &l, &LX, &LV}) v->reserve(3);
    poses.reserve(16);
  }
};

// Run solver s on the sample; append valid hypotheses (R row-major 9, t 3) to out.
void solve(const Problem& pr, int s, const int64_t* ip, const int64_t* il, Scratch& w,
           std::vector<double>& out) {
  w.x.clear(), w.X.clear(), w.l.clear(), w.LX.clear(), w.LV.clear();
  for (int i = 0; i < kPoints[s]; ++i) {
    const double* p = pr.P + PW * ip[i];
    w.x.push_back({{p[0], p[1], p[2]}});
    w.X.push_back({{p[3], p[4], p[5]}});
  }
  for (int j = 0; j < kLines[s]; ++j) {
    const double* l = pr.L + LW * il[j];
    w.l.push_back({{l[0], l[1], l[2]}});
    w.LX.push_back({{l[3], l[4], l[5]}});
    w.LV.push_back({{l[9], l[10], l[11]}});
  }
  w.poses.clear();
  switch (s) {
    case 0: g_p3p(w.x, w.X, &w.poses); break;
    case 1: g_p2p1l(w.x, w.X, w.l, w.LX, w.LV, &w.poses); break;
    case 2: g_p1p2l(w.x, w.X, w.l, w.LX, w.LV, &w.poses); break;
    default: g_p3l(w.l, w.LX, w.LV, &w.poses); break;
  }
  for (const PLPose& pose : w.poses) {
    double Rt[12];
    quat_to_R(pose.q, Rt);
    std::memcpy(Rt + 9, pose.t, sizeof(pose.t));
    bool ok = true;
    for (double v : Rt) ok &= std::isfinite(v);
    // PoseLib's P3P only returns solutions with positive depths; its line solvers do not.
    if (ok && s != 0) {
      double Y[3], a[3], b[3], n[3];
      for (int i = 0; i < kPoints[s] && ok; ++i) {
        transform(Rt, Rt + 9, pr.P + PW * ip[i] + 3, Y);
        ok = Y[2] > 0;
      }
      for (int j = 0; j < kLines[s] && ok; ++j) {
        const double* l = pr.L + LW * il[j];
        transform(Rt, Rt + 9, l + 3, a);
        transform(Rt, Rt + 9, l + 6, b);
        ok = line_in_front(a, b, n);
      }
    }
    if (ok) out.insert(out.end(), Rt, Rt + 12);
  }
}

bool bound_ok() { return g_p3p && g_p2p1l && g_p1p2l && g_p3l; }

// ---------------------------------------------------------------------------------------------
// Python entry points.

PyObject* py_bind(PyObject*, PyObject* args) {
  const char* path;
  if (!PyArg_ParseTuple(args, "s", &path)) return nullptr;
  void* h = dlopen(path, RTLD_NOW | RTLD_LOCAL);
  if (!h) {
    PyErr_Format(PyExc_ImportError, "cannot open %s: %s", path, dlerror());
    return nullptr;
  }
  void* f[4];
  for (int i = 0; i < 4; ++i) {
    f[i] = dlsym(h, kSymbols[i]);
    if (!f[i]) {
      PyErr_Format(PyExc_ImportError, "%s does not export PoseLib's minimal solver %s", path, kSymbols[i]);
      return nullptr;
    }
  }
  g_p3p = reinterpret_cast<P3PFn>(f[0]);
  g_p2p1l = reinterpret_cast<PPLFn>(f[1]);
  g_p1p2l = reinterpret_cast<PPLFn>(f[2]);
  g_p3l = reinterpret_cast<P3LFn>(f[3]);
  Py_RETURN_NONE;
}

struct Buffers {
  std::vector<Py_buffer> views;
  ~Buffers() {
    for (Py_buffer& v : views) PyBuffer_Release(&v);
  }
  // A C-contiguous float64 / int64 buffer of at least n items.
  template <typename T>
  T* get(PyObject* o, Py_ssize_t n, bool writable, const char* name) {
    Py_buffer v;
    if (PyObject_GetBuffer(o, &v, (writable ? PyBUF_WRITABLE : 0) | PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
      return nullptr;
    views.push_back(v);
    if (v.itemsize != (Py_ssize_t)sizeof(T) || v.len < n * (Py_ssize_t)sizeof(T)) {
      PyErr_Format(PyExc_ValueError, "%s: need %zd items of %zd bytes", name, n, (Py_ssize_t)sizeof(T));
      return nullptr;
    }
    return static_cast<T*>(v.buf);
  }
  // The correspondence buffers of a Problem: points (N x PW) and lines (M x LW) float64.
  bool correspondences(PyObject* po, Py_ssize_t N, PyObject* lo, Py_ssize_t M, Problem& pr) {
    pr.P = get<double>(po, N * PW, false, "points");  // an empty buffer may have a null pointer
    if (PyErr_Occurred()) return false;
    pr.L = get<double>(lo, M * LW, false, "lines");
    if (PyErr_Occurred()) return false;
    pr.N = N, pr.M = M;
    return true;
  }
};

// solve(s, points, lines, point_idx, line_idx) -> float64 (H*12) bytes: R row-major, t.
PyObject* py_solve(PyObject*, PyObject* args) {
  int s;
  PyObject *po, *lo, *ipo, *ilo;
  Py_ssize_t N, M;
  if (!PyArg_ParseTuple(args, "iOnOnOO", &s, &po, &N, &lo, &M, &ipo, &ilo)) return nullptr;
  if (!bound_ok()) return PyErr_Format(PyExc_RuntimeError, "PoseLib solvers not bound");
  if (s < 0 || s > 3) return PyErr_Format(PyExc_ValueError, "solver index %d not in 0..3", s);
  Buffers b;
  Problem pr{};
  if (!b.correspondences(po, N, lo, M, pr)) return nullptr;
  const int64_t* ip = b.get<int64_t>(ipo, kPoints[s], false, "point_idx");
  if (PyErr_Occurred()) return nullptr;
  const int64_t* il = b.get<int64_t>(ilo, kLines[s], false, "line_idx");
  if (PyErr_Occurred()) return nullptr;
  for (int i = 0; i < kPoints[s]; ++i)
    if (ip[i] < 0 || ip[i] >= N) return PyErr_Format(PyExc_IndexError, "point index out of range");
  for (int j = 0; j < kLines[s]; ++j)
    if (il[j] < 0 || il[j] >= M) return PyErr_Format(PyExc_IndexError, "line index out of range");
  Scratch w;
  std::vector<double> out;
  solve(pr, s, ip, il, w, out);
  return PyBytes_FromStringAndSize(reinterpret_cast<const char*>(out.data()),
                                   (Py_ssize_t)(out.size() * sizeof(double)));
}

// run(points, N, lines, M, fparams, iparams, state, out) -> status
//   fparams (14): fx, fy, tp2, tl2, wp, wl, ratio_p, ratio_l, best_cost, log_fail, log_prior[4]
//   iparams (5): solver mask (bit s), min_iterations, max_iterations, joint stop, points first
//   state (9, int64, updated): iterations, counts[4], rng[4]
//   out (14, float64, written on status 0): R row-major (9), t (3), cost, solver index s
// Status: 0 a sample beat best_cost (out holds its best hypothesis), 1 the stopping rule holds,
// 2 max_iterations reached, 3 no enabled solver can draw an all-inlier sample.
PyObject* py_run(PyObject*, PyObject* args) {
  PyObject *po, *lo, *fo, *io, *so, *oo;
  Py_ssize_t N, M;
  if (!PyArg_ParseTuple(args, "OnOnOOOO", &po, &N, &lo, &M, &fo, &io, &so, &oo)) return nullptr;
  if (!bound_ok()) return PyErr_Format(PyExc_RuntimeError, "PoseLib solvers not bound");
  Buffers b;
  Problem pr{};
  if (!b.correspondences(po, N, lo, M, pr)) return nullptr;
  const double* fp = b.get<double>(fo, 14, false, "fparams");
  if (PyErr_Occurred()) return nullptr;
  const int64_t* ipar = b.get<int64_t>(io, 5, false, "iparams");
  if (PyErr_Occurred()) return nullptr;
  int64_t* st = b.get<int64_t>(so, 9, true, "state");
  if (PyErr_Occurred()) return nullptr;
  double* out = b.get<double>(oo, kOutSize, true, "out");
  if (PyErr_Occurred()) return nullptr;

  pr.fx = fp[0], pr.fy = fp[1], pr.tp2 = fp[2], pr.tl2 = fp[3], pr.wp = fp[4], pr.wl = fp[5];
  pr.points_first = ipar[4] != 0;
  const double ratio_p = fp[6], ratio_l = fp[7], best_cost = fp[8], log_fail = fp[9];
  const double* log_prior = fp + 10;
  const int64_t mask = ipar[0], min_iters = ipar[1], max_iters = ipar[2];
  const bool joint = ipar[3] != 0;
  for (int s = 0; s < 4; ++s)
    if (((mask >> s) & 1) && (kPoints[s] > N || kLines[s] > M))
      return PyErr_Format(PyExc_ValueError, "solver %d needs more correspondences than given", s);

  Rng rng;
  std::memcpy(rng.s, st + 5, sizeof(rng.s));
  int64_t iterations = st[0];
  int64_t* counts = st + 1;

  // Per-solver chance of an all-inlier sample and the iterations the per-solver rule needs;
  // fixed within the call (the ratios change only with a new best model, in the caller).
  double pg[4], log1m[4], required[4];
  bool on[4];
  for (int s = 0; s < 4; ++s) {
    on[s] = (mask >> s) & 1;
    pg[s] = std::pow(ratio_p, kPoints[s]) * std::pow(ratio_l, kLines[s]);
    log1m[s] = std::log1p(-std::fmin(pg[s], 1.0 - 1e-9));
    required[s] = pg[s] <= 0 ? INFINITY : pg[s] >= 1 ? 1.0 : log_fail / std::log1p(-pg[s]);
  }

  Scratch w;
  std::vector<double> hyps;
  hyps.reserve(16 * 12);
  int status = 2;
  while (iterations < max_iters) {
    // Adaptive choice: P_s (1 - P_s)^(k_s - 1) prior_s, in log space.
    double logw[4], top = -INFINITY;
    for (int s = 0; s < 4; ++s) {
      const double p = std::fmin(pg[s], 1.0 - 1e-9);
      logw[s] = (on[s] && p > 0) ? std::log(p) + (double)(counts[s] - 1) * log1m[s] + log_prior[s] : -INFINITY;
      if (logw[s] > top) top = logw[s];
    }
    if (top == -INFINITY) {
      status = 3;
      break;
    }
    double wsum = 0.0, ws[4];
    int last = 0;
    for (int s = 0; s < 4; ++s) {
      ws[s] = on[s] ? std::exp(logw[s] - top) : 0.0;
      wsum += ws[s];
      if (on[s]) last = s;
    }
    const double u = rng.uniform() * wsum;
    int s = last;
    double acc = 0.0;
    for (int k = 0; k < 4; ++k) {
      if (!on[k]) continue;
      acc += ws[k];
      if (u < acc) {
        s = k;
        break;
      }
    }
    int64_t ip[3], il[3];
    sample(rng, N, kPoints[s], ip);
    sample(rng, M, kLines[s], il);
    counts[s] += 1;
    iterations += 1;

    hyps.clear();
    solve(pr, s, ip, il, w, hyps);
    double bound = best_cost;
    int best = -1;
    for (size_t h = 0; h < hyps.size() / 12; ++h) {
      const double c = msac_cost(pr, &hyps[12 * h], &hyps[12 * h + 9], bound);
      if (c < bound) bound = c, best = (int)h;
    }
    if (best >= 0) {
      std::memcpy(out, &hyps[12 * best], 12 * sizeof(double));
      out[12] = bound;
      out[13] = (double)s;  // the solver whose sample won
      status = 0;
      break;
    }
    if (iterations >= min_iters) {
      bool stop = false;
      if (joint) {
        double total = 0.0;
        for (int k = 0; k < 4; ++k) {
          if (!on[k] || !counts[k] || !(pg[k] > 0)) continue;
          if (pg[k] >= 1) {
            total = -INFINITY;
            break;
          }
          total += (double)counts[k] * std::log1p(-pg[k]);
        }
        stop = total <= log_fail;
      } else {
        for (int k = 0; k < 4; ++k) stop |= on[k] && (double)counts[k] >= required[k];
      }
      if (stop) {
        status = 1;
        break;
      }
    }
  }
  st[0] = iterations;
  std::memcpy(st + 5, rng.s, sizeof(rng.s));
  return PyLong_FromLong(status);
}

// No C++ exception may cross into Python (an allocation failure in a solver would abort).
template <PyObject* (*F)(PyObject*, PyObject*)>
PyObject* guarded(PyObject* self, PyObject* args) {
  try {
    return F(self, args);
  } catch (const std::bad_alloc&) {
    return PyErr_NoMemory();
  } catch (const std::exception& e) {
    return PyErr_Format(PyExc_RuntimeError, "RANSAC core: %s", e.what());
  }
}

PyMethodDef kMethods[] = {
    {"bind", guarded<py_bind>, METH_VARARGS, "bind(path): look up PoseLib's minimal solvers in its extension module"},
    {"solve", guarded<py_solve>, METH_VARARGS, "solve(s, points, N, lines, M, point_idx, line_idx) -> bytes"},
    {"run", guarded<py_run>, METH_VARARGS, "run(points, N, lines, M, fparams, iparams, state, out) -> status"},
    {nullptr, nullptr, 0, nullptr},
};

PyModuleDef kModule = {PyModuleDef_HEAD_INIT, "_ransac_core",
                       "Compiled inner loop of the hybrid point+line RANSAC.", -1, kMethods};

}  // namespace

PyMODINIT_FUNC PyInit__ransac_core(void) {
  PyObject* m = PyModule_Create(&kModule);
  if (m && PyModule_AddIntConstant(m, "OUT_SIZE", kOutSize) < 0) {
    Py_DECREF(m);
    return nullptr;
  }
  return m;
}
