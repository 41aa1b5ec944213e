/* OpenSim's Thelen 2003 muscle (Thelen2003Muscle, OpenSim 4.6) with its compliant tendon, as
 * MuJoCo user actuator dynamics and bias: two activation states per muscle (activation and
 * normalised fibre length), the force the tendon's.
 *
 * An actuator is ours when dynprm[9] == PREDKIN_THELEN_TAG; every other user actuator is passed
 * to the callbacks that were installed before ours (envs/thelen.py, install), or gets zero.
 *
 * Parameters of one actuator (MJCF `general`, dyntype="user" actdim="2" gaintype="fixed"
 * biastype="user"; envs/thelen.py packs them):
 *   dynprm:  0 tau_act, 1 tau_deact, 2 tausmooth, 3 minimum activation, 4 mode, 5 path table
 *            (the index of a custom numeric, or -1: the transmission's own tendon), 6 the
 *            companion actuator (its index, or -1: none), 9 tag
 *   gainprm: 0 zero (the fixed gain: the force is all bias), 1 Flen, 2 fv extrapolation
 *            threshold, 3 maximum pennation angle, 4 half-width of the force-velocity blend at
 *            isometric (fraction of the isometric active force)
 *   biasprm: 0 Fmax, 1 optimal fibre length, 2 tendon slack length, 3 pennation at optimal,
 *            4 vmax (optimal lengths / s), 5 FmaxTendonStrain, 6 FmaxMuscleStrain,
 *            7 KshapeActive, 8 KshapePassive, 9 Af
 * State: act[adr] = activation, act[adr + 1] = fibre length / optimal fibre length.
 *
 * Path: the actuator's tendon (its length and speed are the path's, the force is applied along
 * it), or a table of the path length over one joint coordinate, for paths MuJoCo's wrapping cannot
 * follow: the actuator then acts on that joint (gear 1), the path length and OpenSim's moment arm r
 * are cubic Hermite interpolations of the table (table_path; linear beyond its ends), the
 * lengthening speed is -r qdot and the force is the joint torque F_T r. A muscle that crosses two
 * joints with a path separable in them (l = l1(q1) + l2(q2), as where a via point on the bone
 * between the joints fixes it) has a table per joint: its actuator acts on the first joint, and a
 * companion actuator on the second (dynprm: 0 the muscle's actuator index, 5 its table, 9
 * PREDKIN_COMPANION_TAG; no activation, a zero gain, biastype "user") applies F_T r2 there; the
 * lengthening speed is -(r1 qdot1 + r2 qdot2).
 *
 * mode 0: act_dot is the continuous derivative (for collocation and RK4). mode 1: the fibre
 * state is integrated implicitly within the actuator: act_dot[adr + 1] is the secant (y1 - y0) / h
 * of one step h = opt.timestep of a second-order L-stable implicit scheme (fiber_step), with the
 * path length extrapolated and the activation interpolated linearly over the step, so that
 * MuJoCo's explicit Euler update lands on the implicit solution. The fibre equation is stiff
 * where activation and tendon slack are small (eigenvalues beyond -1e4 / s); explicit Euler at
 * 1 ms would diverge there. The activation itself is OpenSim's first-order activation dynamics
 * (the time constants of mju_muscleDynamics, blended over tausmooth like it, or switched abruptly
 * as OpenSim does at tausmooth 0), stepped over h at the step's constant excitation to within
 * 1e-5 (activation_step); as in OpenSim the rate and the force clamp the activation to [minimum
 * activation, 1] and the state is not clamped below (activation_rate).
 */
#include <math.h>
#include <mujoco/mujoco.h>

#define PREDKIN_THELEN_TAG 2003.0
#define PREDKIN_COMPANION_TAG 2004.0
#define NEWTON_ITERATIONS 40
#define ACTIVATION_SUBSTEPS 2

static mjfAct previous_dyn = 0, previous_bias = 0;

typedef struct {
  double tau_act, tau_deact, tausmooth, min_act;
  double flen, fv_thresh, max_pennation, fv_blend;
  double fmax, lopt, lslack, pennation, vmax, e0_tendon, e0_muscle, k_active, k_passive, af;
  /* derived: MuscleFixedWidthPennationModel's parallelogram, and the curves' constants */
  double height, max_sin, min_fiber, e_toe, k_lin, toe_scale, passive_scale;
} Thelen;

static void unpack(const double* dyn, const double* gain, const double* bias, Thelen* p) {
  p->tau_act = dyn[0]; p->tau_deact = dyn[1]; p->tausmooth = dyn[2]; p->min_act = dyn[3];
  p->flen = gain[1]; p->fv_thresh = gain[2]; p->max_pennation = gain[3]; p->fv_blend = gain[4];
  p->fmax = bias[0]; p->lopt = bias[1]; p->lslack = bias[2]; p->pennation = bias[3];
  p->vmax = bias[4]; p->e0_tendon = bias[5]; p->e0_muscle = bias[6]; p->k_active = bias[7];
  p->k_passive = bias[8]; p->af = bias[9];
  p->height = p->lopt * sin(p->pennation);
  p->max_sin = sin(p->max_pennation);
  p->min_fiber = p->max_pennation > 1e-12 && p->height > 0 ? p->height / p->max_sin : 0.01 * p->lopt;
  if (p->min_fiber < 0.01 * p->lopt) p->min_fiber = 0.01 * p->lopt;
  /* calcfse's exact toe: e_toe = 99 e0 e^3 / (166 e^3 - 67), k_lin = 0.67 / (e0 - e_toe) */
  const double e3 = exp(3.0);
  p->e_toe = 99.0 * p->e0_tendon * e3 / (166.0 * e3 - 67.0);
  p->k_lin = 0.67 / (p->e0_tendon - p->e_toe);
  p->toe_scale = 0.33 / (e3 - 1.0);
  p->passive_scale = 1.0 / (exp(p->k_passive) - 1.0);
}

static double clampd(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }

/* Tendon force-strain (calcfse) and its slope. */
static double tendon_force(const Thelen* p, double strain, double* slope) {
  if (strain > p->e_toe) { *slope = p->k_lin; return p->k_lin * (strain - p->e_toe) + 0.33; }
  if (strain > 0.0) {
    double e = exp(3.0 * strain / p->e_toe);
    *slope = p->toe_scale * 3.0 / p->e_toe * e;
    return p->toe_scale * (e - 1.0);
  }
  *slope = 0.0;
  return 0.0;
}

/* Active force-length (calcfal) and passive force-length (calcfpe), with slopes. */
static double active_fl(const Thelen* p, double l, double* slope) {
  double f = exp(-(l - 1.0) * (l - 1.0) / p->k_active);
  *slope = -2.0 * (l - 1.0) / p->k_active * f;
  return f;
}

static double passive_fl(const Thelen* p, double l, double* slope) {
  if (l <= 1.0) { *slope = 0.0; return 0.0; }
  double e = exp(p->k_passive * (l - 1.0) / p->e0_muscle);
  *slope = p->passive_scale * p->k_passive / p->e0_muscle * e;
  return p->passive_scale * (e - 1.0);
}

/* Thelen's curve (calcdlceN) and its partial derivatives in fm and afl, on one branch: concentric
 * (fm <= afl in OpenSim) or eccentric, each as a formula valid on both sides of isometric. */
static double fv_branch(const Thelen* p, double c, double afl, double fm, int eccentric, double* d_fm, double* d_afl) {
  double k = 2.0 + 2.0 / p->af, b, db_fm, db_afl;
  if (!eccentric) { b = afl + fm / p->af; db_fm = 1.0 / p->af; db_afl = 1.0; }
  else { b = k * (afl * p->flen - fm) / (p->flen - 1.0); db_fm = -k / (p->flen - 1.0); db_afl = k * p->flen / (p->flen - 1.0); }
  double v = c * (fm - afl) / b;
  *d_fm = c / b - v / b * db_fm;
  *d_afl = -c / b - v / b * db_afl;
  return v;
}

/* Normalised fibre velocity (per vmax) from the active fibre force fm = a*fal*fv (calcdlceN),
 * with its partial derivatives in fm and in afl = a*fal (calcDdlceDaFalFv and its twin). Thelen's
 * slope dv/dfm halves across isometric (fm = afl); within fv_blend * afl of it the two branches
 * are blended by a quintic smoothstep, so that the fibre dynamics are smooth for finite
 * differences and IPOPT (docs/decisions.md). */
static double fiber_velocity(const Thelen* p, double a, double afl, double fm, double* d_fm, double* d_afl) {
  double c = 0.25 + 0.75 * a, k = 2.0 + 2.0 / p->af, asy_e = afl * p->flen;
  double b, db_fm, db_afl;
  if (fm > 0.0 && fm < asy_e * p->fv_thresh) {
    double w = p->fv_blend * afl, x = w > 0.0 ? (fm - afl) / w : (fm > afl ? 1.0 : -1.0);
    if (x <= -1.0 || x >= 1.0) return fv_branch(p, c, afl, fm, fm > afl, d_fm, d_afl);
    double vc_fm, vc_afl, ve_fm, ve_afl;
    double vc = fv_branch(p, c, afl, fm, 0, &vc_fm, &vc_afl), ve = fv_branch(p, c, afl, fm, 1, &ve_fm, &ve_afl);
    double u = 0.5 * (x + 1.0), s = u * u * u * (u * (6.0 * u - 15.0) + 10.0);
    double ds_dx = 0.5 * 30.0 * u * u * (u - 1.0) * (u - 1.0);
    double dx_fm = 1.0 / w, dx_afl = -fm / (p->fv_blend * afl * afl);
    *d_fm = (1.0 - s) * vc_fm + s * ve_fm + ds_dx * dx_fm * (ve - vc);
    *d_afl = (1.0 - s) * vc_afl + s * ve_afl + ds_dx * dx_afl * (ve - vc);
    return (1.0 - s) * vc + s * ve;
  }
  /* linear extrapolation from the last point fm0 of Thelen's curve */
  double fm0, dfm0_afl;
  if (fm <= 0.0) { fm0 = 0.0; dfm0_afl = 0.0; b = afl; db_fm = 1.0 / p->af; db_afl = 1.0; }
  else {
    fm0 = p->fv_thresh * asy_e; dfm0_afl = p->fv_thresh * p->flen;
    b = k * (asy_e - fm0) / (p->flen - 1.0); db_fm = -k / (p->flen - 1.0);
    db_afl = k * (p->flen - dfm0_afl) / (p->flen - 1.0);
  }
  double v0 = c * (fm0 - afl) / b;
  double slope = c / b - v0 / b * db_fm;
  /* d/dafl of v0 + slope (fm - fm0), with b, v0 and slope functions of afl through fm0 and b */
  double dv0 = c * (dfm0_afl - 1.0) / b - v0 / b * db_afl;
  double dslope = -c / (b * b) * db_afl - (dv0 * b - v0 * db_afl) / (b * b) * db_fm;
  *d_fm = slope;
  *d_afl = dv0 + dslope * (fm - fm0) - slope * dfm0_afl;
  return v0 + slope * (fm - fm0);
}

typedef struct { double tendon_force, fiber_rate, d_rate; } Fiber;

/* Tendon force (N), d(lceN)/dt (1/s) and its derivative in lceN at activation a, normalised fibre
 * length y and path length lmt (calcMuscleLengthInfo + calcFiberVelocityInfo; Thelen's fibre
 * velocity follows from the force balance, not from the path's speed). */
static Fiber fiber(const Thelen* p, double a, double y, double lmt) {
  Fiber out;
  double lce = y * p->lopt;
  int at_min = lce <= p->min_fiber;
  if (at_min) lce = p->min_fiber;
  /* pennation: sin(phi) = height / lce up to the maximum angle (calcPennationAngle) */
  double cos_phi = 1.0, dcos = 0.0;
  if (p->pennation > 1e-16) {
    double sin_phi = p->height / lce;
    if (sin_phi < p->max_sin) {
      cos_phi = sqrt(1.0 - sin_phi * sin_phi);
      dcos = sin_phi * sin_phi / (lce * cos_phi);
    } else {
      cos_phi = cos(p->max_pennation);
    }
  }
  double lt = lmt - lce * cos_phi, dlt = -(cos_phi + lce * dcos);
  double dfse, dfal, dfpe;
  double fse = tendon_force(p, lt / p->lslack - 1.0, &dfse);
  double ln = lce / p->lopt;
  double fal = active_fl(p, ln, &dfal), fpe = passive_fl(p, ln, &dfpe);
  a = clampd(a, p->min_act, 1.0);
  double fm = fse / cos_phi - fpe;
  double dfm = dfse * dlt / p->lslack / cos_phi - fse / (cos_phi * cos_phi) * dcos - dfpe / p->lopt;
  double v_fm, v_afl;
  double rate = fiber_velocity(p, a, a * fal, fm, &v_fm, &v_afl) * p->vmax;
  double d_rate = (v_fm * dfm + v_afl * a * dfal / p->lopt) * p->vmax * p->lopt;
  if (at_min) {
    d_rate = 0.0;
    if (rate <= 0.0) rate = 0.0; /* isFiberStateClamped */
  }
  out.tendon_force = fse * p->fmax;
  out.fiber_rate = rate;
  out.d_rate = d_rate;
  return out;
}

/* The implicit stage z = base + ch f(z) at activation a and path length lmt, by Newton from base,
 * falling back on bisection in a bracket where Newton would leave it. */
static double implicit_stage(const Thelen* p, double a, double base, double lmt, double ch) {
  double lo = p->min_fiber / p->lopt, hi = INFINITY, y = base > lo ? base : lo;
  for (int k = 0; k < NEWTON_ITERATIONS; k++) {
    Fiber f = fiber(p, a, y, lmt);
    double g = y - base - ch * f.fiber_rate, gp = 1.0 - ch * f.d_rate;
    if (g == 0.0) return y;
    if (g < 0.0) lo = y; else hi = y;
    if (g > 0.0 && y <= p->min_fiber / p->lopt) return y;  /* the fibre rests on its minimum */
    double next = gp > 0.0 ? y - g / gp : NAN;
    if (!(next > lo && next < hi)) next = isinf(hi) ? (lo > y ? lo : y) + 0.05 * (1.0 + k) : 0.5 * (lo + hi);
    if (fabs(next - y) <= 1e-12 * (1.0 + fabs(y))) return next;
    y = next;
  }
  return y;
}

/* One step of the fibre over h from y0, activation and path length linear from (a0, lmt0) to
 * (a1, lmt1): Alexander's two-stage SDIRK, second order and L-stable (stiffly accurate: the
 * second stage is the step's end). */
static double fiber_step(const Thelen* p, double a0, double a1, double y0, double lmt0, double lmt1, double h) {
  const double gamma = 1.0 - 0.70710678118654752440;
  double y_1 = implicit_stage(p, a0 + gamma * (a1 - a0), y0, lmt0 + gamma * (lmt1 - lmt0), gamma * h);
  double k1 = (y_1 - y0) / (gamma * h);
  return implicit_stage(p, a1, y0 + (1.0 - gamma) * h * k1, lmt1, gamma * h);
}

/* OpenSim's MuscleFirstOrderActivationDynamicModel::calcDerivative: the activation is clamped to
 * [minimum activation, 1] inside the rate, the state itself is not, so an excitation below the
 * minimum keeps lowering the state, and the force (which uses the clamped activation) answers a
 * later rise in excitation only once the state has climbed back to the minimum. */
static double activation_rate(const Thelen* p, double u, double a) {
  u = clampd(u, 0.0, 1.0);
  double ac = clampd(a, p->min_act, 1.0);
  double tau_act = p->tau_act * (0.5 + 1.5 * ac), tau_deact = p->tau_deact / (0.5 + 1.5 * ac);
  double du = u - ac, tau;
  if (p->tausmooth < mjMINVAL) {
    tau = du > 0 ? tau_act : tau_deact;
  } else {
    double x = du / p->tausmooth + 0.5;
    double s = x <= 0 ? 0 : (x >= 1 ? 1 : x * x * x * (3 * x * (2 * x - 5) + 10));
    tau = tau_deact + (tau_act - tau_deact) * s;
  }
  return du / (tau > mjMINVAL ? tau : mjMINVAL);
}

/* The activation after a step h at the constant excitation u, from a. Below the minimum the clamp
 * holds the rate constant, so that stretch is exact; from the minimum on, classic RK4 in
 * ACTIVATION_SUBSTEPS substeps, where the rate is continuous (at the abrupt switch too, since it
 * vanishes at a = u) and its time constant is no shorter than 5 ms. An explicit Euler step of the
 * activation at 1 ms errs by up to 0.04 when the excitation jumps (docs/decisions.md). */
static double activation_step(const Thelen* p, double u, double a, double h) {
  if (a < p->min_act) {
    double rate = activation_rate(p, u, a);
    if (rate <= 0.0 || a + h * rate <= p->min_act) return a + h * rate;
    h -= (p->min_act - a) / rate;
    a = p->min_act;
  }
  double hs = h / ACTIVATION_SUBSTEPS;
  for (int k = 0; k < ACTIVATION_SUBSTEPS; k++) {
    double k1 = activation_rate(p, u, a), k2 = activation_rate(p, u, a + 0.5 * hs * k1);
    double k3 = activation_rate(p, u, a + 0.5 * hs * k2), k4 = activation_rate(p, u, a + hs * k3);
    a += hs / 6.0 * (k1 + 2.0 * (k2 + k3) + k4);
  }
  return a;
}

/* Cubic Hermite interpolation of values v with slopes dv on a uniform grid, linear beyond it; NaN at NaN. */
static double hermite(double start, double step, int n, const mjtNum* v, const mjtNum* dv, double q) {
  if (isnan(q)) return NAN; /* a diverged state: no grid index to read */
  double end = start + step * (n - 1);
  if (q <= start) return v[0] + dv[0] * (q - start);
  if (q >= end) return v[n - 1] + dv[n - 1] * (q - end);
  int k = (int)((q - start) / step);
  if (k > n - 2) k = n - 2;
  double u = (q - start) / step - k, u2 = u * u, u3 = u2 * u;
  return (2 * u3 - 3 * u2 + 1) * v[k] + (u3 - 2 * u2 + u) * step * dv[k] + (3 * u2 - 2 * u3) * v[k + 1]
         + (u3 - u2) * step * dv[k + 1];
}

/* A tabulated path at coordinate q: its length, and in *slope the negative of its moment arm, by
 * which OpenSim applies the tension and computes the lengthening speed (with wrapping, OpenSim's
 * moment arm is not exactly the derivative of its path length). Table: start, step, n, then n
 * each of lengths, their slopes, moment arms, their slopes. */
static double table_path(const mjtNum* t, double q, double* slope) {
  double start = t[0], step = t[1];
  int n = (int)t[2];
  const mjtNum* v = t + 3;
  *slope = -hermite(start, step, n, v + 2 * n, v + 3 * n, q);
  return hermite(start, step, n, v, v + n, q);
}

static int companion_of(const mjModel* m, int id) {
  return (int)m->actuator_dynprm[id * mjNDYN + 6];
}

static int is_companion(const mjModel* m, int id) {
  return m->actuator_dynprm[id * mjNDYN + 9] == PREDKIN_COMPANION_TAG && m->actuator_actnum[id] == 0;
}

/* The tabulated part of actuator id's path at its joint: length, and in *slope minus the moment arm. */
static double table_of(const mjModel* m, const mjData* d, int id, double* slope) {
  int table = (int)m->actuator_dynprm[id * mjNDYN + 5];
  return table_path(m->numeric_data + m->numeric_adr[table], d->actuator_length[id], slope);
}

/* The muscle's path length, lengthening speed and dl/d(actuator length) (1 for a tendon). */
static double path(const mjModel* m, const mjData* d, int id, double* speed, double* slope) {
  int table = (int)m->actuator_dynprm[id * mjNDYN + 5];
  double q = d->actuator_length[id];
  if (table < 0) { *slope = 1.0; *speed = d->actuator_velocity[id]; return q; }
  double l = table_of(m, d, id, slope);
  *speed = *slope * d->actuator_velocity[id];
  int other = companion_of(m, id);
  if (other >= 0) {
    double slope2;
    l += table_of(m, d, other, &slope2);
    *speed += slope2 * d->actuator_velocity[other];
  }
  return l;
}

static int ours(const mjModel* m, int id) {
  return m->actuator_dynprm[id * mjNDYN + 9] == PREDKIN_THELEN_TAG && m->actuator_actnum[id] == 2;
}

static void params(const mjModel* m, int id, Thelen* p) {
  unpack(m->actuator_dynprm + id * mjNDYN, m->actuator_gainprm + id * mjNGAIN,
         m->actuator_biasprm + id * mjNBIAS, p);
}

mjtNum predkin_thelen_act_dyn(const mjModel* m, const mjData* d, int id) {
  if (!ours(m, id)) return previous_dyn ? previous_dyn(m, d, id) : 0.0;
  Thelen p;
  params(m, id, &p);
  int adr = m->actuator_actadr[id];
  double a = d->act[adr], y = d->act[adr + 1];
  double vmt, slope, lmt = path(m, d, id, &vmt, &slope);
  mjtNum* act_dot = ((mjData*)d)->act_dot;
  if (m->actuator_dynprm[id * mjNDYN + 4] == 0.0) {
    act_dot[adr] = activation_rate(&p, d->ctrl[id], a);
    act_dot[adr + 1] = fiber(&p, a, y, lmt).fiber_rate;
    return 0.0;
  }
  double h = m->opt.timestep;
  double a1 = activation_step(&p, d->ctrl[id], a, h);
  act_dot[adr] = (a1 - a) / h;
  act_dot[adr + 1] = (fiber_step(&p, a, a1, y, lmt, lmt + h * vmt, h) - y) / h;
  return 0.0;
}

/* The muscle's tendon force at the current state. */
static double tendon_force_now(const mjModel* m, const mjData* d, int id, double* slope) {
  Thelen p;
  params(m, id, &p);
  int adr = m->actuator_actadr[id];
  double vmt, lmt = path(m, d, id, &vmt, slope);
  return fiber(&p, d->act[adr], d->act[adr + 1], lmt).tendon_force;
}

mjtNum predkin_thelen_act_bias(const mjModel* m, const mjData* d, int id) {
  if (is_companion(m, id)) {
    int muscle = (int)m->actuator_dynprm[id * mjNDYN];
    double slope, slope2, force = tendon_force_now(m, d, muscle, &slope);
    table_of(m, d, id, &slope2);
    return -force * slope2;
  }
  if (!ours(m, id)) return previous_bias ? previous_bias(m, d, id) : 0.0;
  double slope, force = tendon_force_now(m, d, id, &slope);
  return -force * slope;
}

/* --- the library's interface (ctypes) --------------------------------------------------------- */

int predkin_thelen_mj_version(void) { return mjVERSION_HEADER; }
double predkin_thelen_tag(void) { return PREDKIN_THELEN_TAG; }
double predkin_thelen_companion_tag(void) { return PREDKIN_COMPANION_TAG; }

/* The callbacks that were installed before ours; ours delegate foreign actuators to them. */
void predkin_thelen_chain(void* dyn, void* bias) {
  previous_dyn = (mjfAct)dyn;
  previous_bias = (mjfAct)bias;
}

/* Tendon force (N), fibre rate (1/s) and its slope in the normalised fibre length of n states;
 * prm is the actuator's (dynprm, gainprm, biasprm). */
void predkin_thelen_eval(const double* prm, int n, const double* a, const double* y,
                         const double* lmt, double* force, double* rate, double* d_rate) {
  Thelen p;
  unpack(prm, prm + mjNDYN, prm + mjNDYN + mjNGAIN, &p);
  for (int i = 0; i < n; i++) {
    Fiber f = fiber(&p, a[i], y[i], lmt[i]);
    force[i] = f.tendon_force;
    rate[i] = f.fiber_rate;
    d_rate[i] = f.d_rate;
  }
}

/* The fibres of one muscle along a prescribed motion: from y[0], for k = 1 .. n - 1, y[k] is the
 * actuator's step over h from activation a[k-1] and path length lmt[k-1] to a[k] and lmt[k]. */
void predkin_thelen_replay(const double* prm, int n, const double* a, const double* lmt, double h,
                           double* y) {
  Thelen p;
  unpack(prm, prm + mjNDYN, prm + mjNDYN + mjNGAIN, &p);
  for (int k = 1; k < n; k++) y[k] = fiber_step(&p, a[k - 1], a[k], y[k - 1], lmt[k - 1], lmt[k], h);
}

/* Path lengths and slopes of a table (numeric data as in the header) at n coordinates. */
void predkin_thelen_table(const double* table, int n, const double* q, double* length, double* slope) {
  for (int i = 0; i < n; i++) length[i] = table_path(table, q[i], slope + i);
}

/* Normalised fibre lengths at rest (fibre velocity zero) for n (activation, path length) pairs:
 * the root of the fibre rate by bisection then Newton (OpenSim's computeInitialFiberEquilibrium
 * at zero speed). A path shorter than slack plus the minimum fibre gives the minimum fibre. */
void predkin_thelen_equilibrium(const double* prm, int n, const double* a, const double* lmt,
                                double* y) {
  Thelen p;
  unpack(prm, prm + mjNDYN, prm + mjNDYN + mjNGAIN, &p);
  for (int i = 0; i < n; i++) {
    double lo = p.min_fiber / p.lopt, hi = lmt[i] / p.lopt + 1e-9;
    if (fiber(&p, a[i], lo, lmt[i]).fiber_rate <= 0.0) { y[i] = lo; continue; }
    /* the rate falls with y from lo (tendon stretched) to hi (tendon slack) */
    for (int k = 0; k < 200 && hi - lo > 1e-15 * hi; k++) {
      double mid = 0.5 * (lo + hi);
      if (fiber(&p, a[i], mid, lmt[i]).fiber_rate > 0.0) lo = mid; else hi = mid;
    }
    y[i] = 0.5 * (lo + hi);
  }
}
