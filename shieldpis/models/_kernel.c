/*
 * The simulation frame of shieldpis.models.simulate.Simulator, compiled: highway-env 1.12.1's vehicle
 * behaviour (MDPVehicle controllers, IDM / linear HVs with MOBIL, the kinematic bicycle, the collision rule)
 * for a batch of scenes, frame after frame, in one call.
 *
 * This file follows the numpy models line by line (same formulas, same order of floating-point operations,
 * same tie-breaking); the Python modules of shieldpis.models document each rule and are the reference. The two
 * agree to the last bit: arctan, arcsin, tan and pow, which numpy computes with its own SIMD code on some CPUs
 * (rounding differently from the C library), are numpy's own loops, handed over by shieldpis_set_math.
 *
 * It is loaded with ctypes (shieldpis/models/_ckernel.py); the Python module object is only there so that
 * the build and the import system find it.
 */
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define ABI_VERSION 12
#define NONE (-1)

/* highway-env 1.12.1 constants (names as in shieldpis.models) */
static const double COMFORT_ACC_MAX = 3.0;
static const double DISTANCE_WANTED = 10.0;
static const double ACC_MAX = 6.0;
static const double LANE_CHANGE_DELAY = 1.0;
static const double LANE_CHANGE_MAX_BRAKING_IMPOSED = 2.0;
static const double POLITENESS = 0.0;
static const double MIN_LANE_CHANGE_SPEED = 1.0;
static const double VEHICLE_LENGTH = 5.0;
static const double ON_LANE_MARGIN = 1.0;
static const double NOT_ZERO_EPS = 1e-2;
static const double MAX_SPEED = 40.0;
static const double MIN_SPEED = -40.0;

/* per style (0 IDM, 1 aggressive, 2 defensive) */
static const int STYLE_IS_LINEAR[3] = {0, 1, 1};
static const double STYLE_TIME_WANTED[3] = {1.5, 2.5, 2.5};
static const double STYLE_MIN_ACC_GAIN[3] = {0.2, 1.0, 1.0};

typedef struct {
    int64_t n_lanes, n_candidates, n_obstacles, along_x, n_grid;
    const double *sx, *sy, *dx, *dy, *nx, *ny, *length, *width, *heading, *amplitude, *pulsation, *phase,
        *slope_scale, *speed_limit;
    const uint8_t *forbidden, *sine;
    const int64_t *command_left, *command_right, *side_left, *side_right, *next_candidates, *road_group;
    const double *obstacles; /* (O, 5): x, y, heading, length, width */
    const int64_t *obstacle_lane;
    const double *grid;
    const double *theta; /* (3 styles, 3) */
    double dt;
} RoadT;

typedef struct { /* (E, V) arrays, C order */
    double *x, *y, *heading, *speed;
    const double *length, *width;
    int64_t *lane, *target_lane;
    double *target_speed;
    uint8_t *crashed;
    double *timer;
    const double *delta;
    double *impact_x, *impact_y;
    const uint8_t *is_cav;
    const int64_t *style;
    const uint8_t *active;
} StateT;

typedef struct { /* the SEM's tests fused into a run (shieldpis_run's near) */
    int64_t C;
    const int64_t *cols;  /* (E, C) the CAV slots' vehicle columns */
    const uint8_t *valid; /* (E, C) */
    double reach_extra, within_at, d, tol;
    uint8_t *within, *short_; /* (E, C) outputs */
} NearT;

/* ------------------------------------------------------------------ numpy's elementwise semantics */

/* a numpy ufunc inner loop (PyUFuncGenericFunction) */
typedef void (*loop_fn)(char **args, const intptr_t *dimensions, const intptr_t *steps, void *data);
static loop_fn LOOP_ATAN, LOOP_ASIN, LOOP_TAN, LOOP_POW;
static void *DATA_ATAN, *DATA_ASIN, *DATA_TAN, *DATA_POW;

static inline double np_pow(double x, double y) {
    if (!LOOP_POW) return pow(x, y);
    double out;
    char *args[3] = {(char *)&x, (char *)&y, (char *)&out};
    const intptr_t n = 1, steps[3] = {sizeof(double), sizeof(double), sizeof(double)};
    LOOP_POW(args, &n, steps, DATA_POW);
    return out;
}

/* out[i] = f(in[i]) for n elements, in calls of numpy's loop (elementwise: the same values as n calls). f is an
   odd function with f(+-0) = +-0 (arctan, arcsin, tan: C99 Annex F, and numpy's loops, checked when they are
   installed), so zeros, the common case of a vehicle driving straight, are copied and the others passed on. */
static inline void unary_n(loop_fn f, void *data, double (*fallback)(double), const double *in, double *out,
                           intptr_t n) {
    const intptr_t steps[2] = {sizeof(double), sizeof(double)};
    double zin[64], zout[64];
    intptr_t zidx[64];
    for (intptr_t i = 0; i < n;) {
        intptr_t m = 0, j = i;
        for (; j < n && m < 64; j++) {
            if (in[j] == 0) out[j] = in[j];
            else zin[m] = in[j], zidx[m++] = j;
        }
        if (m && !f) {
            for (intptr_t k = 0; k < m; k++) out[zidx[k]] = fallback(zin[k]);
        } else if (m == j - i) { /* no zeros: in place, no copy */
            char *args[2] = {(char *)(in + i), (char *)(out + i)};
            f(args, &m, steps, data);
        } else if (m) {
            char *args[2] = {(char *)zin, (char *)zout};
            f(args, &m, steps, data);
            for (intptr_t k = 0; k < m; k++) out[zidx[k]] = zout[k];
        }
        i = j;
    }
}
/* sin and cos with their exact values at +-0 (sin(+-0) = +-0, cos(+-0) = 1: C99 Annex F) without the call */
static inline double sin0(double x) { return x == 0 ? x : sin(x); }
static inline double cos0(double x) { return x == 0 ? 1.0 : cos(x); }
static inline void pow_n(const double *x, const double *y, double *out, intptr_t n) {
    if (n <= 0) return;
    if (!LOOP_POW) {
        for (intptr_t i = 0; i < n; i++) out[i] = pow(x[i], y[i]);
        return;
    }
    char *args[3] = {(char *)x, (char *)y, (char *)out};
    const intptr_t steps[3] = {sizeof(double), sizeof(double), sizeof(double)};
    LOOP_POW(args, &n, steps, DATA_POW);
}
#define ATAN_N(in, out, n) unary_n(LOOP_ATAN, DATA_ATAN, atan, in, out, n)
#define ASIN_N(in, out, n) unary_n(LOOP_ASIN, DATA_ASIN, asin, in, out, n)
#define TAN_N(in, out, n) unary_n(LOOP_TAN, DATA_TAN, tan, in, out, n)

/* numpy's float64 loops of arctan, arcsin, tan and power (NULL: the C library's functions) */
void shieldpis_set_math(void *atan_loop, void *atan_data, void *asin_loop, void *asin_data, void *tan_loop,
                        void *tan_data, void *pow_loop, void *pow_data) {
    LOOP_ATAN = (loop_fn)atan_loop, DATA_ATAN = atan_data;
    LOOP_ASIN = (loop_fn)asin_loop, DATA_ASIN = asin_data;
    LOOP_TAN = (loop_fn)tan_loop, DATA_TAN = tan_data;
    LOOP_POW = (loop_fn)pow_loop, DATA_POW = pow_data;
}

/* np.dot of short 1-d vectors, as numpy computes it here: its BLAS's ddot, which sums ((0 + a0 b0) + a1 b1) + ...
   with each "+ ak bk" (k >= 1) one fused multiply-add where the BLAS's kernel for the CPU fuses them
   (OpenBLAS on FMA CPUs), a plain product and sum where it does not. highway-env takes its projections with
   np.dot, and their last bit settles ties (shieldpis/rounding.py); which rounding numpy's dot has is checked
   when the kernel loads and set by shieldpis_set_dot. */
static int DOT_FUSED = 0;

static inline double dot2(double a0, double a1, double b0, double b1) {
    double acc = 0.0 + a0 * b0;
    return DOT_FUSED ? fma(a1, b1, acc) : acc + a1 * b1;
}

static inline double dot3(const double a[3], const double b[3]) {
    double acc = 0.0 + a[0] * b[0];
    if (DOT_FUSED) return fma(a[2], b[2], fma(a[1], b[1], acc));
    return (acc + a[1] * b[1]) + a[2] * b[2];
}

void shieldpis_set_dot(int64_t fused) { DOT_FUSED = fused != 0; }

/* x ** y of a Python float or numpy float64 scalar: the C library's pow, not always correctly rounded, so not
   x * x for y = 2 (highway-env's LinearVehicle steering feature and RoadObject.diagonal raise scalars so). Called
   through a volatile pointer: the compiler would fold pow(x, 2.0) into x * x. */
static double (*volatile scalar_pow)(double, double) = pow;

/* the kernel's np.dot of two n-vectors (n = 2 or 3), for the load-time check against numpy's */
double shieldpis_dot(int64_t n, const double *a, const double *b) {
    return n == 3 ? dot3(a, b) : dot2(a[0], a[1], b[0], b[1]);
}

static inline double np_min(double a, double b) { return (isnan(a) || a < b) ? a : b; }
static inline double np_max(double a, double b) { return (isnan(a) || a > b) ? a : b; }
static inline double np_clip(double x, double lo, double hi) { return np_min(np_max(x, lo), hi); }
/* np_max(a, 0.0) but for the sign of a zero result (-0.0 for a = -0.0, where numpy gives +0.0): one maxsd, no
   branch. Used only as a term added to a sum that starts at a fabs (>= +0), where the two give the same sum. */
static inline double pos_part(double a) { return 0.0 > a ? 0.0 : a; }

static inline double not_zero(double x) {
    if (fabs(x) > NOT_ZERO_EPS) return x;
    return x >= 0 ? NOT_ZERO_EPS : -NOT_ZERO_EPS;
}

static inline double np_remainder(double a, double b) { /* numpy's float %, the sign of the divisor */
    double mod = fmod(a, b);
    if (b == 0) return mod;
    if (mod != 0) {
        if ((b < 0) != (mod < 0)) mod += b;
    } else {
        mod = copysign(0.0, b);
    }
    return mod;
}

static inline double wrap_to_pi(double a) {
    double u = a + M_PI, b = 2 * M_PI;
    /* np_remainder(u, b) without fmod where fmod(u, b) is u itself (|u| < b): the same value */
    if (0 < u && u < b) return u - M_PI;
    if (-b < u && u < 0) return (u + b) - M_PI;
    return np_remainder(u, b) - M_PI;
}

/* ------------------------------------------------------------------ lane geometry (shieldpis.road) */

static inline void lane_sr(const RoadT *R, int64_t l, double x, double y, double *s, double *r) {
    double ex = x - R->sx[l], ey = y - R->sy[l], ss, rr;
    if (R->along_x) {
        ss = ex;
        rr = ey;
    } else { /* StraightLane.local_coordinates: np.dot(delta, direction), np.dot(delta, direction_lateral) */
        ss = dot2(ex, ey, R->dx[l], R->dy[l]);
        rr = dot2(ex, ey, R->nx[l], R->ny[l]);
    }
    if (R->sine[l]) rr = rr - R->amplitude[l] * sin(R->pulsation[l] * ss + R->phase[l]);
    *s = ss;
    *r = rr;
}

/* RoadNetwork.next_lane without a route (Road.next_lane_many) */
static int64_t next_lane(const RoadT *R, int64_t l, double x, double y) {
    double s, r;
    lane_sr(R, l, x, y, &s, &r);
    double off = 0.0 + R->amplitude[l] * sin(R->pulsation[l] * s + R->phase[l]);
    double px = R->sx[l] + s * R->dx[l] + off * R->nx[l];
    double py = R->sy[l] + s * R->dy[l] + off * R->ny[l];
    int64_t best = -1;
    double best_d = INFINITY;
    for (int64_t k = 0; k < R->n_candidates; k++) {
        int64_t c = R->next_candidates[l * R->n_candidates + k];
        if (c < 0) continue;
        double cs, cr;
        lane_sr(R, c, px, py, &cs, &cr);
        double d = fabs(cr) + pos_part(cs - R->length[c]) + pos_part(-cs);
        if (best < 0) {
            best = c;
            best_d = d;
        } else if (!isnan(best_d) && (isnan(d) || d < best_d)) {
            best = c;
            best_d = d;
        }
    }
    return best >= 0 ? best : l;
}

/* ------------------------------------------------------------------ one scene's working arrays */

typedef struct {
    int64_t V, N, L;
    double *x, *y, *heading, *speed, *length, *width, *target_speed; /* (N) */
    double *cos_h, *sin_h; /* (N) cos, sin of the headings, where trig_done (evaluated when first needed) */
    uint8_t *trig_done;
    double *diag;                                                     /* (N) box diagonals */
    double *free_acc, *free_delta; /* (N) IDM free-road term of each object, for the delta it was made with */
    int64_t *lane;
    uint8_t *is_vehicle, *present;
    double *s, *r; /* (N, L) */
    uint8_t *on, *r_done;
    /* per vehicle */
    int64_t *target, *target_before, *final;
    double *steer, *acc, *t1, *t2, *t3, *dist, *heading_error;
    int64_t *idx, *heading_group, *order, *pairs; /* objects sorted by x; candidate pairs a N + b */
    int64_t n_order;
    uint8_t *linear, *mid;
    double *time_wanted, *min_acc_gain;
    const double **theta;
} Work;

#define S(w, n, l) ((w)->s[(n) * (w)->L + (l)])
static inline void trig(Work *w, int64_t n) {
    if (!w->trig_done[n]) {
        w->cos_h[n] = cos0(w->heading[n]);
        w->sin_h[n] = sin0(w->heading[n]);
        w->trig_done[n] = 1;
    }
}

#define R_AT(w, n, l) ((w)->r[(n) * (w)->L + (l)])
#define ON(w, n, l) ((w)->on[(n) * (w)->L + (l)])

/* The lateral coordinate of object n on lane l. On a sine lane it is evaluated when first asked for: until then
   r holds the straight part r_s, and r = r_s - A sin(w s + phi) (lane_sr's operations) replaces it. */
static inline double RR(const RoadT *R, Work *w, int64_t n, int64_t l) {
    int64_t k = n * w->L + l;
    if (!w->r_done[k]) {
        w->r[k] = w->r[k] - R->amplitude[l] * sin(R->pulsation[l] * w->s[k] + R->phase[l]);
        w->r_done[k] = 1;
    }
    return w->r[k];
}

/* A lower bound of |r| on a sine lane from its straight part: |r_s - A sin| >= |r_s| - |A| exactly, rounding
   is monotonic, and |A sin| rounds to at most |A|; so the computed |r| is never below this. */
static inline double abs_r_bound(const RoadT *R, const Work *w, int64_t n, int64_t l) {
    return fabs(w->r[n * w->L + l]) - fabs(R->amplitude[l]);
}

static void coordinates(const RoadT *R, Work *w, int64_t from, int64_t to) {
    int64_t L = w->L;
    for (int64_t l = 0; l < L; l++) {
        double sx = R->sx[l], sy = R->sy[l], dx = R->dx[l], dy = R->dy[l], nx = R->nx[l], ny = R->ny[l];
        double half = R->width[l] / 2 + ON_LANE_MARGIN, lo = -VEHICLE_LENGTH, hi = R->length[l] + VEHICLE_LENGTH;
        double *ws = w->s + l, *wr = w->r + l;
        uint8_t *on = w->on + l, *done = w->r_done + l;
        const double *x = w->x, *y = w->y;
        const uint8_t *present = w->present;
        if (!R->sine[l]) { /* a straight lane: no branch (one loop per road kind) */
            if (R->along_x)
                for (int64_t n = from; n < to; n++) {
                    double s = x[n] - sx, r = y[n] - sy;
                    ws[n * L] = s;
                    wr[n * L] = r;
                    done[n * L] = 1;
                    on[n * L] = (uint8_t)((lo <= s) & (s < hi) & (present[n] != 0) & (fabs(r) <= half));
                }
            else
                for (int64_t n = from; n < to; n++) {
                    double ex = x[n] - sx, ey = y[n] - sy;
                    double s = ex * dx + ey * dy, r = ex * nx + ey * ny;
                    ws[n * L] = s;
                    wr[n * L] = r;
                    done[n * L] = 1;
                    on[n * L] = (uint8_t)((lo <= s) & (s < hi) & (present[n] != 0) & (fabs(r) <= half));
                }
            continue;
        }
        int along_x = (int)R->along_x;
        for (int64_t n = from; n < to; n++) {
            int64_t k = n * L + l;
            double ex = x[n] - sx, ey = y[n] - sy;
            double s = along_x ? ex : ex * dx + ey * dy, r = along_x ? ey : ex * nx + ey * ny;
            w->s[k] = s;
            w->r[k] = r;
            w->r_done[k] = 0;
            if (!((lo <= s) && (s < hi) && present[n]))
                ON(w, n, l) = 0;
            else if (abs_r_bound(R, w, n, l) > half)
                ON(w, n, l) = 0; /* |r| > half for sure */
            else
                ON(w, n, l) = fabs(RR(R, w, n, l)) <= half;
        }
    }
}

/* One object at s in the neighbour search of an ego at s_ego: the leader is the last of the smallest s >= s_ego,
   the follower the first of the largest s < s_ego (neighbours.neighbours_of's tie rules) */
static inline void neighbour_step(double s_ego, double s, int64_t n, double *best_f, int64_t *f, double *best_r,
                                  int64_t *b) {
    if (s_ego <= s) {
        if (s <= *best_f) {
            *best_f = s;
            *f = n;
        }
    } else if (s < s_ego) {
        if (s > *best_r) {
            *best_r = s;
            *b = n;
        }
    }
}

/* neighbours.neighbours_of: the leader (last on ties) and follower (first on ties) of ego on lane l */
static void neighbours(const Work *w, int64_t ego, int64_t l, int64_t *front, int64_t *rear) {
    double s_ego = S(w, ego, l), best_f = INFINITY, best_r = -INFINITY;
    int64_t f = NONE, b = NONE;
    for (int64_t n = 0; n < w->N; n++) {
        if (n == ego || !ON(w, n, l)) continue;
        double s = S(w, n, l);
        neighbour_step(s_ego, s, n, &best_f, &f, &best_r, &b);
    }
    *front = best_f < INFINITY ? f : NONE;
    if (rear) *rear = best_r > -INFINITY ? b : NONE;
}

/* IDMVehicle.desired_gap of object e behind object f (cos / sin of the headings taken from the frame's cache) */
static inline double desired_gap(Work *w, int64_t e, int64_t f, double time_wanted) {
    trig(w, e);
    trig(w, f);
    double v = w->speed[e], vf = w->speed[f], c = w->cos_h[e], s = w->sin_h[e];
    double dv = dot2(v * c - vf * w->cos_h[f], v * s - vf * w->sin_h[f], c, s);
    return DISTANCE_WANTED + v * time_wanted + v * dv / (2 * sqrt(-COMFORT_ACC_MAX * -5.0));
}

/* idm.acceleration: the evaluator's model acceleration of ego behind front */
static double acceleration(const RoadT *R, Work *w, int64_t ego, int64_t front, int linear, double delta,
                           double time_wanted, const double *theta) {
    int has_ego = ego != NONE, has_front = front != NONE;
    int64_t ei = has_ego ? ego : 0, fi = has_front ? front : 0;
    int ego_is_vehicle = has_ego && w->is_vehicle[ei];
    double v = w->speed[ei], v0 = w->target_speed[ei];
    int64_t lane = w->lane[ei];
    double d = S(w, fi, lane) - S(w, ei, lane);
    double v_front = w->speed[fi];
    if (!linear) {
        if (!ego_is_vehicle) return 0.0; /* numpy's where(ego_is_vehicle, idm, 0), whatever idm is */
        double v0_idm = np_clip(v0, 0, R->speed_limit[lane]);
        double free;
        if (w->free_delta[ei] == delta) { /* the same ego, speed, target and lane this frame: the same term */
            free = w->free_acc[ei];
        } else {
            free = COMFORT_ACC_MAX * (1 - np_pow(np_max(v, 0) / fabs(not_zero(v0_idm)), delta));
            w->free_acc[ei] = free;
            w->free_delta[ei] = delta;
        }
        if (!has_front) return free; /* the interaction term is not used (its gap only fills caches) */
        double gap = desired_gap(w, ei, fi, time_wanted);
        double q = gap / not_zero(d);
        double interaction = COMFORT_ACC_MAX * (q * q);
        return free - interaction;
    }
    double vt = ego_is_vehicle ? v0 - v : 0.0;
    double d_safe = DISTANCE_WANTED + np_max(v, 0) * time_wanted;
    double dv = has_front ? np_min(v_front - v, 0) : 0.0;
    double dp = has_front ? np_min(d - d_safe, 0) : 0.0;
    const double features[3] = {vt, dv, dp};
    double lin = dot3(theta, features); /* np.dot(ACCELERATION_PARAMETERS, features) */
    return has_ego ? lin : 0.0;
}

/* mobil.mobil_targets for one eligible HV i */
static int64_t mobil(const RoadT *R, Work *w, int64_t i, int64_t chosen, double delta) {
    int64_t own = w->lane[i];
    double x = w->x[i], y = w->y[i], v = w->speed[i];
    int64_t sides[2];
    int consider[2];
    for (int q = 0; q < 2; q++) {
        int64_t cand = q == 0 ? R->side_left[own] : R->side_right[own];
        int64_t safe = cand >= 0 ? cand : own;
        double s, r;
        lane_sr(R, safe, x, y, &s, &r);
        int reachable = (fabs(r) <= 2 * R->width[safe]) && (0 <= s) && (s < R->length[safe] + VEHICLE_LENGTH) &&
                        !R->forbidden[safe];
        sides[q] = safe;
        consider[q] = (cand >= 0) && reachable && (fabs(v) >= MIN_LANE_CHANGE_SPEED);
    }
    if (!consider[0] && !consider[1]) return chosen;
    int linear = w->linear[i];
    double tw = w->time_wanted[i];
    const double *th = w->theta[i];
    int64_t p_old, f_old;
    neighbours(w, i, own, &p_old, &f_old);
    double self_a = acceleration(R, w, i, p_old, linear, delta, tw, th);
    double old_following_a = acceleration(R, w, f_old, i, linear, delta, tw, th);
    double old_following_pred_a = acceleration(R, w, f_old, p_old, linear, delta, tw, th);
    for (int q = 0; q < 2; q++) {
        if (!consider[q]) continue;
        int64_t p_new, f_new;
        neighbours(w, i, sides[q], &p_new, &f_new);
        double new_following_a = acceleration(R, w, f_new, p_new, linear, delta, tw, th);
        double new_following_pred_a = acceleration(R, w, f_new, i, linear, delta, tw, th);
        double self_pred_a = acceleration(R, w, i, p_new, linear, delta, tw, th);
        int unsafe = new_following_pred_a < -LANE_CHANGE_MAX_BRAKING_IMPOSED;
        double jerk = self_pred_a - self_a +
                      POLITENESS * (new_following_pred_a - new_following_a + old_following_pred_a - old_following_a);
        if (!unsafe && !(jerk < w->min_acc_gain[i])) chosen = sides[q];
    }
    return chosen;
}

/* ------------------------------------------------------------------ controllers */

static const double KP_A = 1 / 0.6;
static const double KP_HEADING = 1 / 0.2;
static const double KP_LATERAL = 1 / 0.6;
static const double TAU_PURSUIT = 0.5 * 0.2;

static inline double linear_steering_law(double r, double future_heading, double heading, double v, double length) {
    const double k_heading = 1 / 0.2, k_lateral = 1 / 0.2 * KP_LATERAL;
    double f_heading = wrap_to_pi(future_heading - heading) * length / v;
    double f_lateral = -r * length / scalar_pow(v, 2.0);
    return dot2(k_heading, k_lateral, f_heading, f_lateral); /* np.dot(STEERING_PARAMETERS, features) */
}

/* ------------------------------------------------------------------ collisions */

static void polygon(double x, double y, double c, double s, double length, double width, double out[4][2]) {
    double hl = length / 2, hw = width / 2;
    const double lx[4] = {-hl, -hl, hl, hl}, ly[4] = {-hw, hw, hw, -hw};
    for (int k = 0; k < 4; k++) { /* numpy's (rotation @ local): the second product fused into the first */
        out[k][0] = fma(-s, ly[k], c * lx[k]) + x;
        out[k][1] = fma(c, ly[k], s * lx[k]) + y;
    }
}

/* the unit normal of edge k (corner k to corner k + 1) of polygon p */
static inline void normal_of(double p[4][2], int k, double out[2]) {
    int j = (k + 1) % 4;
    double nx = -p[j][1] + p[k][1], ny = p[j][0] - p[k][0];
    double norm = sqrt(dot2(nx, ny, nx, ny)); /* np.linalg.norm */
    out[0] = nx / norm;
    out[1] = ny / norm;
}

static inline double interval_distance(double min_a, double max_a, double min_b, double max_b) {
    return min_a < min_b ? min_b - max_a : min_a - max_b;
}

static inline void project(const double n[2], double p[4][2], double *lo, double *hi) {
    double mn = 0, mx = 0;
    for (int c = 0; c < 4; c++) {
        double v = dot2(p[c][0], p[c][1], n[0], n[1]); /* p.dot(axis) */
        if (c == 0) {
            mn = mx = v;
        } else {
            mn = np_min(mn, v);
            mx = np_max(mx, v);
        }
    }
    *lo = mn;
    *hi = mx;
}

/* collision.sat_with_lookahead for one pair. The axes are visited in highway-env's order (a's edge normals,
   then b's); once one axis has shown both a gap now and a gap over the step, the result is settled (not
   intersecting, not going to: translation 0) whatever the other axes give, and they are not evaluated. */
static void sat_pair(double pa[4][2], double pb[4][2], const double da[2], const double db[2], int *intersecting,
                     int *will, double translation[2]) {
    double normals[8][2];
    double rel0 = da[0] - db[0], rel1 = da[1] - db[1];
    int inter = 1, wi = 1;
    double distance[8];
    for (int k = 0; k < 8; k++) {
        normal_of(k < 4 ? pa : pb, k % 4, normals[k]);
        double min_a, max_a, min_b, max_b;
        project(normals[k], pa, &min_a, &max_a);
        project(normals[k], pb, &min_b, &max_b);
        if (interval_distance(min_a, max_a, min_b, max_b) > 0) inter = 0;
        double vp = dot2(normals[k][0], normals[k][1], rel0, rel1);
        if (vp < 0) min_a = min_a + vp;
        else max_a = max_a + vp;
        distance[k] = interval_distance(min_a, max_a, min_b, max_b);
        if (distance[k] > 0) wi = 0;
        if (!inter && !wi) {
            *intersecting = *will = 0;
            translation[0] = translation[1] = 0.0;
            return;
        }
    }
    int best = 0;
    double best_d = fabs(distance[0]);
    for (int k = 1; k < 8 && !isnan(best_d); k++) {
        double d = fabs(distance[k]);
        if (isnan(d) || d < best_d) {
            best = k;
            best_d = d;
        }
    }
    double ca[2], cb[2];
    for (int d = 0; d < 2; d++) {
        ca[d] = (((pa[0][d] + pa[1][d]) + pa[2][d]) + pa[3][d]) / 4;
        cb[d] = (((pb[0][d] + pb[1][d]) + pb[2][d]) + pb[3][d]) / 4;
    }
    double sign = dot2(ca[0] - cb[0], ca[1] - cb[1], normals[best][0], normals[best][1]) > 0 ? 1.0 : -1.0;
    *intersecting = inter;
    *will = wi;
    translation[0] = wi ? best_d * (sign * normals[best][0]) : 0.0;
    translation[1] = wi ? best_d * (sign * normals[best][1]) : 0.0;
}

/* collision.handle_collisions: crashes (OR-ed into crashed) and the impacts of the next step */
/* One checked pair (a, b), a a vehicle before b in road order: highway-env's tests and effects */
static void collide_pair(Work *w, int64_t a, int64_t b, double dt, uint8_t *crashed, double *impact_x,
                         double *impact_y) {
    int64_t V = w->V;
    double dx = w->x[b] - w->x[a], dy = w->y[b] - w->y[a];
    double reach = (w->diag[a] + w->diag[b]) / 2 + w->speed[a] * dt;
    /* np.linalg.norm(dx, dy): never below max(|dx|, |dy|), so the first two tests only save the third */
    if (!(fabs(dx) <= reach && fabs(dy) <= reach && sqrt(dot2(dx, dy, dx, dy)) <= reach)) return;
    double pa[4][2], pb[4][2], da[2], db[2], t[2];
    trig(w, a);
    trig(w, b);
    polygon(w->x[a], w->y[a], w->cos_h[a], w->sin_h[a], w->length[a], w->width[a], pa);
    polygon(w->x[b], w->y[b], w->cos_h[b], w->sin_h[b], w->length[b], w->width[b], pb);
    da[0] = w->speed[a] * w->cos_h[a] * dt;
    da[1] = w->speed[a] * w->sin_h[a] * dt;
    db[0] = w->speed[b] * w->cos_h[b] * dt;
    db[1] = w->speed[b] * w->sin_h[b] * dt;
    int inter, will;
    sat_pair(pa, pb, da, db, &inter, &will, t);
    int b_vehicle = b < V;
    if (inter) {
        crashed[a] = 1;
        if (b_vehicle) crashed[b] = 1;
    }
    if (will) {
        double share = b_vehicle ? 0.5 : 1.0;
        impact_x[a] = t[0] * share;
        impact_y[a] = t[1] * share;
        if (b_vehicle) {
            impact_x[b] = t[0] * -0.5;
            impact_y[b] = t[1] * -0.5;
        }
    }
}

/* collision.handle_collisions: crashes (OR-ed into crashed) and the impacts of the next step.

   Pairs are checked in highway-env's order (for each vehicle a: the vehicles after it, then the obstacles); a
   later pair overwrites an earlier impact. Only pairs that can pass the first test, |dx| <= reach, are
   visited: with the present objects sorted by x, a pair more than B = max diagonal + max speed dt apart in x
   fails it (reach = (d_a + d_b) / 2 + v_a dt rounds to at most B, rounding being monotonic, and so does every
   pair further along the sorted order), so each object's scan stops there. The candidates are then taken
   in road order, and each runs the full test. Non-finite positions or speeds take the plain double loop. */
static void handle_collisions(Work *w, double dt, uint8_t *crashed, double *impact_x, double *impact_y) {
    int64_t V = w->V, N = w->N, m = 0;
    for (int64_t i = 0; i < V; i++) impact_x[i] = impact_y[i] = NAN;
    double max_diag = 0, max_speed = 0;
    int finite = 1;
    for (int64_t n = 0; n < N; n++) {
        if (!w->present[n]) continue;
        if (!isfinite(w->x[n]) || !isfinite(w->speed[n]) || !isfinite(w->diag[n])) finite = 0;
        if (w->diag[n] > max_diag) max_diag = w->diag[n];
        if (fabs(w->speed[n]) > max_speed) max_speed = fabs(w->speed[n]);
    }
    if (!finite) {
        for (int64_t a = 0; a < V; a++) {
            if (!w->present[a]) continue;
            for (int64_t b = a + 1; b < N; b++)
                if (w->present[b]) collide_pair(w, a, b, dt, crashed, impact_x, impact_y);
        }
        return;
    }
    int64_t *order = w->order; /* the present objects (a scene's presence is fixed), in the last frame's x
                                  order: nearly sorted, so insertion sort is cheap */
    m = w->n_order;
    for (int64_t k = 1; k < m; k++) {
        int64_t o = order[k], j = k - 1;
        while (j >= 0 && w->x[order[j]] > w->x[o]) {
            order[j + 1] = order[j];
            j--;
        }
        order[j + 1] = o;
    }
    double bound = max_diag + max_speed * dt;
    int64_t n_cand = 0, *cand = w->pairs;
    for (int64_t p = 0; p < m; p++) {
        int64_t u = order[p];
        for (int64_t q = p + 1; q < m; q++) {
            int64_t v = order[q];
            if (w->x[v] - w->x[u] > bound) break;
            int64_t a = u < v ? u : v, b = u < v ? v : u;
            if (a < V) cand[n_cand++] = a * N + b; /* obstacle pairs are not checked */
        }
    }
    for (int64_t k = 1; k < n_cand; k++) { /* road order */
        int64_t c = cand[k], j = k - 1;
        while (j >= 0 && cand[j] > c) {
            cand[j + 1] = cand[j];
            j--;
        }
        cand[j + 1] = c;
    }
    for (int64_t k = 0; k < n_cand; k++) collide_pair(w, cand[k] / N, cand[k] % N, dt, crashed, impact_x, impact_y);
}

/* ------------------------------------------------------------------ the frame */

static void frame(const RoadT *R, Work *w, StateT *st, int64_t row, const int64_t *actions, const double *override,
                  int first_frame) {
    int64_t V = w->V, L = w->L;
    double *x = st->x + row, *y = st->y + row, *heading = st->heading + row, *speed = st->speed + row;
    const double *length = st->length + row, *delta = st->delta + row;
    int64_t *lane = st->lane + row, *tl = st->target_lane + row;
    double *ts = st->target_speed + row, *timer = st->timer + row, *ix = st->impact_x + row, *iy = st->impact_y + row;
    uint8_t *crashed = st->crashed + row;
    const uint8_t *is_cav = st->is_cav + row, *active = st->active + row;

    for (int64_t i = 0; i < V; i++) { /* the vehicles' columns of the objects (positions from the state) */
        w->x[i] = x[i];
        w->y[i] = y[i];
        w->heading[i] = heading[i];
        w->speed[i] = speed[i];
        w->lane[i] = lane[i];
        w->target_speed[i] = ts[i];
    }
    if (first_frame) { /* later frames: the coordinates and trigonometry the last step ended with */
        coordinates(R, w, 0, V);
        for (int64_t i = 0; i < V; i++) w->trig_done[i] = 0;
    }
    for (int64_t n = 0; n < w->N; n++) w->free_delta[n] = NAN; /* no IDM free-road term cached yet */

    /* 1. decisions */
    if (actions) {
        for (int64_t i = 0; i < V; i++) {
            int64_t a = actions[i];
            if (!(is_cav[i] && active[i]) || a < 0) continue;
            if (S(w, i, tl[i]) > R->length[tl[i]] - VEHICLE_LENGTH / 2) tl[i] = next_lane(R, tl[i], x[i], y[i]);
            if (a == 3 || a == 4) { /* FASTER / SLOWER */
                int64_t n = R->n_grid;
                double u = (speed[i] - R->grid[0]) / (R->grid[n - 1] - R->grid[0]);
                int64_t index = (int64_t)np_clip(nearbyint(u * (double)(n - 1)), 0, (double)(n - 1));
                int64_t next = a == 3 ? index + 1 : index - 1;
                next = next < 0 ? 0 : (next > n - 1 ? n - 1 : next);
                ts[i] = R->grid[next];
                w->target_speed[i] = ts[i];
            } else if (a == 0 || a == 2) { /* LANE_LEFT / LANE_RIGHT */
                int64_t c = a == 0 ? R->command_left[tl[i]] : R->command_right[tl[i]];
                double s = S(w, i, c), r = RR(R, w, i, c);
                if ((fabs(r) <= 2 * R->width[c]) && (0 <= s) && (s < R->length[c] + VEHICLE_LENGTH) && !R->forbidden[c])
                    tl[i] = c;
            }
        }
    }

    /* 2. act */
    {   /* the IDM free-road term of every HV for its own delta (its own acceleration needs it, and MOBIL's
           evaluations whenever the evaluator's delta is the same), in one call of numpy's power; a CAV's is
           computed when a MOBIL evaluation asks for it (np_pow: the same loop, the same value) */
        double *base = w->t1, *ex = w->t2, *val = w->t3;
        int64_t m = 0;
        for (int64_t i = 0; i < V; i++) {
            if (is_cav[i] || !active[i]) continue;
            double v0_idm = np_clip(w->target_speed[i], 0, R->speed_limit[w->lane[i]]);
            w->idx[m] = i;
            base[m] = np_max(w->speed[i], 0) / fabs(not_zero(v0_idm));
            ex[m++] = delta[i];
        }
        pow_n(base, ex, val, m);
        for (int64_t k = 0; k < m; k++) {
            w->free_acc[w->idx[k]] = COMFORT_ACC_MAX * (1 - val[k]);
            w->free_delta[w->idx[k]] = delta[w->idx[k]];
        }
    }
    for (int64_t i = 0; i < V; i++) {
        int hv = !is_cav[i] && active[i];
        int acts = (is_cav[i] && active[i]) || (hv && !crashed[i]);
        w->target_before[i] = tl[i];
        int64_t t = tl[i];
        if (acts && S(w, i, t) > R->length[t] - VEHICLE_LENGTH / 2) t = next_lane(R, t, x[i], y[i]);
        w->target[i] = t;
        w->mid[i] = hv && !crashed[i] && lane[i] != t;
    }
    for (int64_t i = 0; i < V; i++) { /* MOBIL for the HVs whose timer is due and that are not mid change */
        int live_hv = !is_cav[i] && active[i] && !crashed[i];
        if (!live_hv || w->mid[i] || !(LANE_CHANGE_DELAY < timer[i])) continue;
        timer[i] = 0.0;
        w->target[i] = mobil(R, w, i, w->target[i], delta[i]);
    }
    memcpy(w->final, w->target, V * sizeof(int64_t));
    for (int64_t i = 0; i < V; i++) { /* the abort rule, in road order */
        if (!w->mid[i]) continue;
        if (R->road_group[lane[i]] != R->road_group[w->target[i]]) continue;
        int64_t tgt = w->final[i], own = lane[i];
        double s_i = S(w, i, own);
        int abort = 0;
        for (int64_t j = 0; j < V && !abort; j++) {
            if (j == i || !w->present[j]) continue;
            int64_t seen = j < i ? w->final[j] : w->target_before[j];
            if (seen != tgt || lane[j] == tgt) continue;
            double d = S(w, j, own) - s_i;
            double gap = desired_gap(w, i, j, w->time_wanted[i]);
            if (0 < d && d < gap) abort = 1;
        }
        if (abort) w->final[i] = own;
    }
    for (int64_t i = 0; i < V; i++) {
        int hv = !is_cav[i] && active[i];
        int acts = (is_cav[i] && active[i]) || (hv && !crashed[i]);
        if (acts) tl[i] = w->final[i];
    }

    /* steering (both laws, the transcendental steps over all vehicles at once), then acceleration */
    double *arg = w->t1, *val = w->t2, *future = w->t3;
    int64_t m = 0;
    for (int64_t i = 0; i < V; i++) { /* look-ahead heading on the target lane (the sine lanes' slope) */
        int64_t t = tl[i];
        if (!R->sine[t]) continue;
        w->idx[m] = i;
        arg[m++] = R->slope_scale[t] * cos(R->pulsation[t] * (S(w, i, t) + speed[i] * TAU_PURSUIT) + R->phase[t]);
    }
    ATAN_N(arg, val, m);
    for (int64_t i = 0; i < V; i++) future[i] = R->heading[tl[i]];
    for (int64_t k = 0; k < m; k++) future[w->idx[k]] = R->heading[tl[w->idx[k]]] + val[k];
    for (int64_t i = 0; i < V; i++) {
        int64_t t = tl[i];
        double lateral_speed_command = -KP_LATERAL * RR(R, w, i, t);
        arg[i] = np_clip(lateral_speed_command / not_zero(speed[i]), -1, 1);
    }
    ASIN_N(arg, val, V); /* heading command */
    for (int64_t i = 0; i < V; i++) {
        double v = not_zero(speed[i]);
        double heading_ref = future[i] + np_clip(val[i], -M_PI / 4, M_PI / 4);
        double heading_rate_command = KP_HEADING * wrap_to_pi(heading_ref - heading[i]);
        arg[i] = np_clip(length[i] / 2 / v * heading_rate_command, -1, 1);
    }
    ASIN_N(arg, val, V); /* slip angle */
    TAN_N(val, arg, V);
    for (int64_t i = 0; i < V; i++) arg[i] = 2 * arg[i];
    ATAN_N(arg, val, V);
    for (int64_t i = 0; i < V; i++) {
        int hv = !is_cav[i] && active[i];
        int64_t t = tl[i];
        double steer = np_clip(val[i], -M_PI / 3, M_PI / 3);
        if (w->linear[i] && hv)
            steer = linear_steering_law(RR(R, w, i, t), future[i], heading[i], not_zero(speed[i]), length[i]);
        if (hv) steer = np_clip(steer, -M_PI / 3, M_PI / 3);
        w->steer[i] = steer;
        double acc = KP_A * (ts[i] - speed[i]);
        if (is_cav[i] && active[i] && override && !isnan(override[i])) acc = override[i];
        if (hv) {
            int64_t own = lane[i], front;
            int linear = w->linear[i];
            neighbours(w, i, own, &front, NULL);
            double hv_acc = acceleration(R, w, i, front, linear, delta[i], w->time_wanted[i], w->theta[i]);
            if (own != t) {
                neighbours(w, i, t, &front, NULL);
                double target_acc = acceleration(R, w, i, front, linear, delta[i], w->time_wanted[i], w->theta[i]);
                hv_acc = np_min(hv_acc, target_acc);
            }
            acc = np_clip(hv_acc, -ACC_MAX, ACC_MAX);
        }
        w->acc[i] = acc;
    }

    /* 3. step */
    double dt = R->dt;
    for (int64_t i = 0; i < V; i++) { /* clip_actions */
        double v = speed[i];
        if (crashed[i]) {
            w->steer[i] = 0.0;
            w->acc[i] = -1.0 * v;
        }
        if (v > MAX_SPEED) w->acc[i] = np_min(w->acc[i], 1.0 * (MAX_SPEED - v));
        else if (v < MIN_SPEED) w->acc[i] = np_max(w->acc[i], 1.0 * (MIN_SPEED - v));
    }
    TAN_N(w->steer, arg, V);
    for (int64_t i = 0; i < V; i++) arg[i] = 1.0 / 2 * arg[i];
    ATAN_N(arg, val, V); /* slip angle at the centre of gravity */
    for (int64_t i = 0; i < V; i++) {
        if (!is_cav[i] && active[i]) timer[i] = timer[i] + dt;
        double acc = w->acc[i], v = speed[i], beta = val[i];
        double course = heading[i] + beta;
        double nx = x[i] + v * cos0(course) * dt;
        double ny = y[i] + v * sin0(course) * dt;
        if (!isnan(ix[i])) {
            nx = nx + ix[i];
            ny = ny + iy[i];
            if (active[i]) crashed[i] = 1;
        }
        heading[i] = heading[i] + v * sin0(beta) / (length[i] / 2) * dt;
        speed[i] = v + acc * dt;
        x[i] = nx;
        y[i] = ny;
        w->x[i] = x[i];
        w->y[i] = y[i];
        w->heading[i] = heading[i];
        w->speed[i] = speed[i];
        w->trig_done[i] = 0;
    }
    coordinates(R, w, 0, V);
    /* on_state_update: the closest lane, heading included (numpy's argmin: the first minimum). The straight
       lanes first; a sine lane whose distance is certainly above their minimum (its |r| bound alone exceeds it)
       cannot be the argmin and is not evaluated; the others get their exact distance, the lane headings of
       those in one call of numpy's arctan per lane. */
    double *best_straight = w->t3;
    for (int64_t i = 0; i < V; i++) best_straight[i] = INFINITY;
    for (int64_t l = 0; l < L; l++) {
        if (R->sine[l]) continue;
        int64_t g = w->heading_group[l];
        for (int64_t i = 0; i < V; i++) {
            double s = S(w, i, l);
            /* the heading error, once per group of straight lanes of equal heading (the same value) */
            double he = g == l ? fabs(wrap_to_pi(heading[i] - R->heading[l])) : w->heading_error[i * L + g];
            w->heading_error[i * L + l] = he;
            double d = fabs(R_AT(w, i, l)) + pos_part(s - R->length[l]) + pos_part(-s) + he;
            w->dist[i * L + l] = d;
            if (d < best_straight[i]) best_straight[i] = d;
        }
    }
    for (int64_t l = 0; l < L; l++) {
        if (!R->sine[l]) continue;
        int64_t m = 0;
        for (int64_t i = 0; i < V; i++) {
            double s = S(w, i, l);
            double bound = abs_r_bound(R, w, i, l) + pos_part(s - R->length[l]) + pos_part(-s);
            if (!active[i] || bound > best_straight[i]) {
                w->dist[i * L + l] = INFINITY; /* above a straight lane's distance (or no vehicle): not the minimum */
                continue;
            }
            w->idx[m] = i;
            arg[m] = R->slope_scale[l] * cos(R->pulsation[l] * s + R->phase[l]);
            m++;
        }
        ATAN_N(arg, val, m);
        for (int64_t k = 0; k < m; k++) {
            int64_t i = w->idx[k];
            double s = S(w, i, l);
            w->dist[i * L + l] = fabs(RR(R, w, i, l)) + pos_part(s - R->length[l]) + pos_part(-s) +
                                 fabs(wrap_to_pi(heading[i] - (R->heading[l] + val[k])));
        }
    }
    for (int64_t i = 0; i < V; i++) {
        if (!active[i]) continue;
        int64_t best = 0;
        double best_d = w->dist[i * L];
        for (int64_t l = 1; l < L && !isnan(best_d); l++) {
            double d = w->dist[i * L + l];
            if (isnan(d) || d < best_d) {
                best = l;
                best_d = d;
            }
        }
        lane[i] = best;
        w->lane[i] = best;
    }
    handle_collisions(w, dt, crashed, ix, iy);
}

/* A vehicle that a frame leaves as it is, and that takes part in no other vehicle's frame: inactive (so absent
   from every neighbour, lane-change and collision test), at rest (speed +0, set-point 0: its acceleration is +-0
   and its speed stays +0, also crashed), no pending impact, and a finite position, heading and nonzero length
   none of which is -0 (its displacement and turn are then +-0, and x + (+-0) is x for x other than -0). */
static inline int resting(const StateT *st, int64_t k) {
    double x = st->x[k], y = st->y[k], h = st->heading[k], v = st->speed[k], l = st->length[k];
    return !st->active[k] && v == 0 && !signbit(v) && st->target_speed[k] == 0 && isnan(st->impact_x[k]) &&
           isfinite(x) && isfinite(y) && isfinite(h) && isfinite(l) && l != 0 && !(x == 0 && signbit(x)) &&
           !(y == 0 && signbit(y)) && !(h == 0 && signbit(h));
}

/* ------------------------------------------------------------------ separations of roll-outs (the SEM's tests) */

/* geometry.sat.separation of boxes a and b, its operations in its order */
static inline double sat_separation(double ax, double ay, double ah, double al, double aw, double bx, double by,
                                    double bh, double bl, double bw) {
    double ca = cos0(ah), sa = sin0(ah), cb = cos0(bh), sb = sin0(bh);
    double la = al / 2, wa = aw / 2, lb = bl / 2, wb = bw / 2;
    double dx = bx - ax, dy = by - ay;
    double cos_d = fabs(ca * cb + sa * sb), sin_d = fabs(sa * cb - ca * sb);
    double g0 = fabs(dx * ca + dy * sa) - la - (lb * cos_d + wb * sin_d);
    double g1 = fabs(-dx * sa + dy * ca) - wa - (lb * sin_d + wb * cos_d);
    double g2 = fabs(dx * cb + dy * sb) - lb - (la * cos_d + wa * sin_d);
    double g3 = fabs(-dx * sb + dy * cb) - wb - (la * sin_d + wa * cos_d);
    return np_max(np_max(g0, g1), np_max(g2, g3));
}

/* The SEM's two tests (shieldpis_near_flags) on one roll-out: sk (V, T, 4) as recorded, the vehicles' sizes and
   presence (V), the CAV slots' columns and validity (C); the obstacles' bounds in slots V .. V + O - 1 of the
   work arrays lo_x, hi_x, lo_y, hi_y, half (N = V + O), filled by the caller. */
static void scene_near_flags(int64_t V, int64_t T, int64_t C, int64_t O, const double *sk, const double *length,
                             const double *width, const uint8_t *active, const int64_t *cols, const uint8_t *valid,
                             const double *obstacles, double reach_extra, double within_at, double d, double tol,
                             double *buf, uint8_t *within, uint8_t *short_) {
    int64_t N = V + O;
    double *lo_x = buf, *hi_x = buf + N, *lo_y = buf + 2 * N, *hi_y = buf + 3 * N, *half = buf + 4 * N;
    for (int64_t i = 0; i < V; i++) {
        const double *p = sk + i * T * 4;
        double ax = p[0], bx = p[0], ay = p[1], by = p[1];
        for (int64_t t = 1; t < T; t++) {
            double x = p[4 * t], y = p[4 * t + 1];
            ax = np_min(ax, x), bx = np_max(bx, x), ay = np_min(ay, y), by = np_max(by, y);
        }
        lo_x[i] = ax, hi_x[i] = bx, lo_y[i] = ay, hi_y[i] = by;
        half[i] = hypot(length[i], width[i]) / 2;
    }
    for (int64_t c = 0; c < C; c++) {
        within[c] = short_[c] = 0;
        if (!valid[c]) continue;
        int64_t m = cols[c];
        const double *pm = sk + m * T * 4;
        double ml = length[m], mw = width[m];
        for (int64_t j = 0; j < N && !(within[c] && short_[c]); j++) {
            if (j == m || (j < V && !active[j])) continue;
            double reach = half[m] + half[j] + reach_extra;
            double gx = np_max(np_max(lo_x[j] - hi_x[m], lo_x[m] - hi_x[j]), 0.0);
            double gy = np_max(np_max(lo_y[j] - hi_y[m], lo_y[m] - hi_y[j]), 0.0);
            if (!(gx * gx + gy * gy <= 2 * reach * reach)) continue;
            double reach2 = 2 * (reach * reach);
            const double *pj = j < V ? sk + j * T * 4 : NULL, *box = j < V ? NULL : obstacles + 5 * (j - V);
            double jl = j < V ? length[j] : box[3], jw = j < V ? width[j] : box[4];
            for (int64_t t = 0; t < T; t++) {
                double jx = pj ? pj[4 * t] : box[0], jy = pj ? pj[4 * t + 1] : box[1];
                double jh = pj ? pj[4 * t + 2] : box[2];
                double dx = jx - pm[4 * t], dy = jy - pm[4 * t + 1];
                if (!(dx * dx + dy * dy <= reach2)) continue;
                double sep = sat_separation(pm[4 * t], pm[4 * t + 1], pm[4 * t + 2], ml, mw, jx, jy, jh, jl, jw);
                if (sep <= within_at) within[c] = 1;
                if (sep - d <= tol) short_[c] = 1;
                if (within[c] && short_[c]) break;
            }
        }
    }
}

/* the obstacles' bounds in the work arrays of scene_near_flags (slots V .. V + O - 1); returns the buffer */
static double *near_buffer(int64_t V, int64_t O, const double *obstacles) {
    int64_t N = V + O;
    double *buf = malloc((5 * N + 1) * sizeof(double));
    if (!buf) return NULL;
    for (int64_t o = 0; o < O; o++) {
        const double *box = obstacles + 5 * o;
        buf[V + o] = buf[N + V + o] = box[0];
        buf[2 * N + V + o] = buf[3 * N + V + o] = box[1];
        buf[4 * N + V + o] = hypot(box[3], box[4]) / 2;
    }
    return buf;
}

/*
 * The SEM's two tests on K roll-outs, without the separation array: states (K, V, T, 4) as recorded, the
 * vehicles' sizes length, width and presence active (K, V), the CAV slots' columns cols (K, C) and validity
 * valid (K, C), the road's O obstacle boxes (x, y, heading, length, width). For every valid slot (k, c), over
 * every sample and every other present object (vehicles and obstacles):
 *   within[k, c] = some separation <= within_at,   short[k, c] = some (separation - d) <= tol.
 * Pairs are skipped where batch._near_separations proves them beyond within_at (the same bound, reach =
 * R_a + R_b + reach_extra); both tests can only hold within it. Returns 0, or -1 when out of memory.
 */
int64_t shieldpis_near_flags(int64_t K, int64_t V, int64_t T, int64_t C, int64_t O, const double *states,
                             const double *length, const double *width, const uint8_t *active, const int64_t *cols,
                             const uint8_t *valid, const double *obstacles, double reach_extra, double within_at,
                             double d, double tol, uint8_t *within, uint8_t *short_) {
    double *buf = near_buffer(V, O, obstacles);
    if (!buf) return -1;
    for (int64_t k = 0; k < K; k++)
        scene_near_flags(V, T, C, O, states + k * V * T * 4, length + k * V, width + k * V, active + k * V,
                         cols + k * C, valid + k * C, obstacles, reach_extra, within_at, d, tol, buf, within + k * C,
                         short_ + k * C);
    free(buf);
    return 0;
}

/* ------------------------------------------------------------------ the entry point */

int64_t shieldpis_abi(void) { return ABI_VERSION; }

/*
 * Run n_frames frames of E scenes of V vehicles, in place on st.
 * schedule (E, H, V): meta-action codes of the decisions (frames k with k % frames_per_decision == 0 take row
 * k / frames_per_decision; -1 = no action), or NULL. accelerations (E, n_frames, V): CAV overrides (NaN: none),
 * or NULL. rec_* (E, V, n_frames + 1 [, 4]): the states (x, y, heading, speed), crashed, lane, target lane and
 * target speed of every sample, sample 0 the input; each NULL where not recorded. kept: NULL, or a state whose
 * written fields receive each scene's state after frame keep_frame (1 .. n_frames) of this run.
 * near: NULL, or the SEM's two tests to run on each scene's recorded states as soon as its frames are done
 * (shieldpis_near_flags, the road's obstacles; needs rec_states), into near->within and near->short_ (E, C);
 * where the crashes are recorded too, a crash of a slot's vehicle at any sample sets both (within only for
 * valid slots), as the SEM's conflict and certificate rules read it.
 * src: NULL, or the state to copy st from first, every field: scene e of st is scene rows[e] of src (rows NULL:
 * scene e); st's own fields are then outputs only.
 * Returns 0; -1 when out of memory; -2 when a lane or target lane index is not a lane of the road.
 */
int64_t shieldpis_run(const RoadT *R, StateT *st, int64_t E, int64_t V, int64_t n_frames, int64_t frames_per_decision,
                      const int64_t *schedule, int64_t H, const double *accelerations, double *rec_states,
                      uint8_t *rec_crashed, int64_t *rec_lane, int64_t *rec_target, double *rec_target_speed,
                      int64_t keep_frame, StateT *kept, const NearT *near, const StateT *src, const int64_t *rows) {
    int64_t O = R->n_obstacles, N = V + O, L = R->n_lanes, T = n_frames + 1;
    if (src) {
        for (int64_t e = 0; e < E; e++) {
            int64_t to = e * V, from = (rows ? rows[e] : e) * V;
#define GATHER(f, type) memcpy((type *)st->f + to, src->f + from, V * sizeof(type))
            GATHER(x, double), GATHER(y, double), GATHER(heading, double), GATHER(speed, double);
            GATHER(length, double), GATHER(width, double), GATHER(lane, int64_t), GATHER(target_lane, int64_t);
            GATHER(target_speed, double), GATHER(crashed, uint8_t), GATHER(timer, double), GATHER(delta, double);
            GATHER(impact_x, double), GATHER(impact_y, double), GATHER(is_cav, uint8_t), GATHER(style, int64_t);
            GATHER(active, uint8_t);
#undef GATHER
        }
    }
    int recording = rec_states || rec_crashed || rec_lane || rec_target || rec_target_speed;
    for (int64_t k = 0; k < E * V; k++)
        if (st->lane[k] < 0 || st->lane[k] >= L || st->target_lane[k] < 0 || st->target_lane[k] >= L) return -2;
    Work w;
    w.V = V;
    w.N = N;
    w.L = L;
    size_t nd = 12 * N + 2 * N * L + 8 * V + 2 * V * L, ni = N + 4 * V + L + N + N * N, nb = 3 * N + 2 * N * L + 2 * V;
    /* at least one element each: malloc(0) may return NULL, which would read as out of memory */
    if (near && !rec_states) return -3;
    double *dbuf = malloc((nd + 1) * sizeof(double));
    int64_t *ibuf = malloc((ni + 1) * sizeof(int64_t));
    uint8_t *bbuf = malloc(nb + 1);
    const double **tbuf = malloc((V + 1) * sizeof(double *));
    double *nbuf = near ? near_buffer(V, O, R->obstacles) : NULL;
    if (!dbuf || !ibuf || !bbuf || !tbuf || (near && !nbuf)) {
        free(dbuf), free(ibuf), free(bbuf), free(tbuf), free(nbuf);
        return -1;
    }
    double *dp = dbuf;
    w.x = dp, dp += N;
    w.y = dp, dp += N;
    w.heading = dp, dp += N;
    w.speed = dp, dp += N;
    w.length = dp, dp += N;
    w.width = dp, dp += N;
    w.target_speed = dp, dp += N;
    w.cos_h = dp, dp += N;
    w.diag = dp, dp += N;
    w.sin_h = dp, dp += N;
    w.free_acc = dp, dp += N;
    w.free_delta = dp, dp += N;
    w.s = dp, dp += N * L;
    w.r = dp, dp += N * L;
    w.steer = dp, dp += V;
    w.acc = dp, dp += V;
    w.t1 = dp, dp += V;
    w.t2 = dp, dp += V;
    w.t3 = dp, dp += V;
    w.dist = dp, dp += V * L;
    w.heading_error = dp, dp += V * L;
    w.time_wanted = dp, dp += V;
    w.min_acc_gain = dp, dp += V;
    w.lane = ibuf;
    w.target = ibuf + N;
    w.target_before = ibuf + N + V;
    w.final = ibuf + N + 2 * V;
    w.idx = ibuf + N + 3 * V;
    w.heading_group = ibuf + N + 4 * V;
    w.order = w.heading_group + L;
    w.pairs = w.order + N;
    for (int64_t l = 0; l < L; l++) { /* the first straight lane of the same heading */
        w.heading_group[l] = l;
        for (int64_t m = 0; m < l; m++)
            if (!R->sine[m] && !R->sine[l] && R->heading[m] == R->heading[l]) {
                w.heading_group[l] = m;
                break;
            }
    }
    w.is_vehicle = bbuf;
    w.present = bbuf + N;
    w.on = bbuf + 2 * N;
    w.linear = bbuf + 2 * N + N * L;
    w.mid = w.linear + V;
    w.r_done = w.mid + V;
    w.trig_done = w.r_done + N * L;
    w.theta = tbuf;

    for (int64_t e = 0; e < E; e++) {
        int64_t row = e * V;
        /* the frames visit the vehicles before the scene's trailing run of resting ones (padding): a resting
           vehicle's frame leaves its state as it is, and it takes part in no one else's */
        int64_t Ve = V;
        while (Ve > 0 && resting(st, row + Ve - 1)) Ve--;
        int64_t Ne = Ve + O;
        w.V = Ve;
        w.N = Ne;
        for (int64_t i = 0; i < Ve; i++) {
            int64_t style = st->style[row + i] < 0 ? 0 : st->style[row + i];
            if (style > 2) style = 0;
            w.linear[i] = (uint8_t)STYLE_IS_LINEAR[style];
            w.time_wanted[i] = STYLE_TIME_WANTED[style];
            w.min_acc_gain[i] = STYLE_MIN_ACC_GAIN[style];
            w.theta[i] = R->theta + 3 * style;
            w.length[i] = st->length[row + i];
            w.width[i] = st->width[row + i];
            w.is_vehicle[i] = 1;
            w.present[i] = st->active[row + i];
        }
        for (int64_t o = 0; o < O; o++) {
            const double *box = R->obstacles + 5 * o;
            int64_t n = Ve + o;
            w.x[n] = box[0];
            w.y[n] = box[1];
            w.heading[n] = box[2];
            w.speed[n] = 0.0;
            w.length[n] = box[3];
            w.width[n] = box[4];
            w.lane[n] = R->obstacle_lane[o];
            w.target_speed[n] = NAN;
            w.trig_done[n] = 0;
            w.is_vehicle[n] = 0;
            w.present[n] = 1;
        }
        w.n_order = 0; /* the scene's present objects, for the collision pass's x order */
        for (int64_t n = 0; n < Ne; n++)
            if (w.present[n]) w.order[w.n_order++] = n;
        coordinates(R, &w, Ve, Ne);
        for (int64_t n = 0; n < Ne; n++) w.diag[n] = sqrt(scalar_pow(w.length[n], 2.0) + scalar_pow(w.width[n], 2.0));

#define RECORD(k)                                                                          \
    for (int64_t i = 0; i < V && recording; i++) {                                         \
        int64_t at = (row + i) * T + (k);                                                  \
        if (rec_states) {                                                                  \
            double *p = rec_states + at * 4;                                               \
            p[0] = st->x[row + i];                                                         \
            p[1] = st->y[row + i];                                                         \
            p[2] = st->heading[row + i];                                                   \
            p[3] = st->speed[row + i];                                                     \
        }                                                                                  \
        if (rec_crashed) rec_crashed[at] = st->crashed[row + i];                           \
        if (rec_lane) rec_lane[at] = st->lane[row + i];                                    \
        if (rec_target) rec_target[at] = st->target_lane[row + i];                         \
        if (rec_target_speed) rec_target_speed[at] = st->target_speed[row + i];            \
    }

        RECORD(0)
        for (int64_t k = 0; k < n_frames; k++) {
            const int64_t *actions = NULL;
            if (schedule && k % frames_per_decision == 0 && k / frames_per_decision < H)
                actions = schedule + (e * H + k / frames_per_decision) * V;
            const double *override = accelerations ? accelerations + (e * n_frames + k) * V : NULL;
            frame(R, &w, st, row, actions, override, k == 0);
            for (int64_t i = row + Ve; i < row + V; i++) st->impact_x[i] = st->impact_y[i] = NAN; /* as the
                                                                            collision pass sets every vehicle's */
            RECORD(k + 1)
            if (kept && k + 1 == keep_frame) {
                for (int64_t i = row; i < row + V; i++) {
                    kept->x[i] = st->x[i];
                    kept->y[i] = st->y[i];
                    kept->heading[i] = st->heading[i];
                    kept->speed[i] = st->speed[i];
                    kept->lane[i] = st->lane[i];
                    kept->target_lane[i] = st->target_lane[i];
                    kept->target_speed[i] = st->target_speed[i];
                    kept->crashed[i] = st->crashed[i];
                    kept->timer[i] = st->timer[i];
                    kept->impact_x[i] = st->impact_x[i];
                    kept->impact_y[i] = st->impact_y[i];
                }
            }
        }
#undef RECORD
        if (near) { /* while its record is in cache */
            int64_t C = near->C;
            const int64_t *cols = near->cols + e * C;
            uint8_t *within = near->within + e * C, *short_ = near->short_ + e * C;
            scene_near_flags(V, T, C, O, rec_states + row * T * 4, st->length + row, st->width + row,
                             st->active + row, cols, near->valid + e * C, R->obstacles, near->reach_extra,
                             near->within_at, near->d, near->tol, nbuf, within, short_);
            for (int64_t c = 0; c < C && rec_crashed; c++) { /* a crash of the slot's vehicle in the roll-out: both */
                const uint8_t *crash = rec_crashed + (row + cols[c]) * T;
                uint8_t any = 0;
                for (int64_t t = 0; t < T; t++) any |= crash[t];
                short_[c] |= any;
                within[c] = (uint8_t)((within[c] | any) & (near->valid[e * C + c] != 0));
            }
        }
    }
    free(nbuf);
    free(dbuf);
    free(ibuf);
    free(bbuf);
    free(tbuf);
    return 0;
}



/* neighbours.neighbours_of on a batch state, for one query: the leader (the last on ties) and follower (the
   first on ties) on lane l of vehicle ego of a scene whose V vehicles have positions x, y and presence active,
   among its present vehicles and the road's obstacles (object V + o), NONE where there is none. An object is on
   l as in the neighbour search: |r| <= width / 2 + 1 m and -5 m <= s < length + 5 m (lane_sr's coordinates, the
   operations of Road.lane_coordinates). */
static void neighbours_on(const RoadT *R, int64_t V, const double *x, const double *y, const uint8_t *active,
                          int64_t ego, int64_t l, int64_t *front, int64_t *rear) {
    double half = R->width[l] / 2 + ON_LANE_MARGIN, lo = -VEHICLE_LENGTH, hi = R->length[l] + VEHICLE_LENGTH;
    double s_ego, r_ego, best_f = INFINITY, best_r = -INFINITY;
    int64_t f = NONE, b = NONE;
    lane_sr(R, l, x[ego], y[ego], &s_ego, &r_ego);
    for (int64_t n = 0; n < V + R->n_obstacles; n++) {
        if (n == ego || (n < V && !active[n])) continue;
        const double *box = n < V ? NULL : R->obstacles + 5 * (n - V);
        double s, r;
        lane_sr(R, l, box ? box[0] : x[n], box ? box[1] : y[n], &s, &r);
        if (!((fabs(r) <= half) && (lo <= s) && (s < hi))) continue;
        neighbour_step(s_ego, s, n, &best_f, &f, &best_r, &b);
    }
    *front = best_f < INFINITY ? f : NONE;
    *rear = best_r > -INFINITY ? b : NONE;
}

/*
 * batch._margins, each operation numpy's in its order. Query k: vehicle ego[k] of scene rows[k] of the batch
 * state (x, y, lane, active: (E, V)) taking candidate cands[k], its roll-out row srows[k] of states (S, V, T, 4)
 * as recorded (srows NULL: row k), whose last target lane is target_lane[k]. Its neighbours on the initial state: front and rear on its lane
 * lane0 and on target_lane (neighbours_on). On lane0, the longitudinal coordinate s of the ego and of each
 * neighbour at every sample; the gap to the front s_1 - s_0 or, for a lane change to another lane, the
 * smallest |s_j - s_0| of the four (+inf for none); the margin is the smallest min(gap, cap) over the samples
 * (a NaN propagates, as in numpy's minimum).
 */
void shieldpis_margins(const RoadT *R, int64_t K, int64_t V, int64_t T, const double *states, const double *x,
                       const double *y, const int64_t *lane, const uint8_t *active, const int64_t *rows,
                       const int64_t *ego, const int64_t *cands, const int64_t *target_lane, const int64_t *srows,
                       double cap, double *out) {
    for (int64_t k = 0; k < K; k++) {
        int64_t row = rows[k] * V, l = lane[row + ego[k]], c[5], src = srows ? srows[k] : k;
        int change = (cands[k] == 0 || cands[k] == 2) && target_lane[k] != l; /* LANE_LEFT, LANE_RIGHT */
        c[0] = ego[k];
        neighbours_on(R, V, x + row, y + row, active + row, ego[k], l, &c[1], &c[2]);
        neighbours_on(R, V, x + row, y + row, active + row, ego[k], target_lane[k], &c[3], &c[4]);
        double sx = R->sx[l], sy = R->sy[l], dx = R->dx[l], dy = R->dy[l], best = INFINITY;
        for (int64_t t = 0; t < T; t++) {
            double s[5];
            for (int j = 0; j < 5; j++) {
                int64_t col = c[j] < 0 ? c[0] : c[j];
                double px, py;
                if (col < V) {
                    const double *p = states + ((src * V + col) * T + t) * 4;
                    px = p[0], py = p[1];
                } else {
                    const double *box = R->obstacles + 5 * (col - V);
                    px = box[0], py = box[1];
                }
                double ex = px - sx, ey = py - sy;
                s[j] = R->along_x ? ex : ex * dx + ey * dy;
            }
            double d;
            if (change) {
                double g[4];
                for (int j = 1; j < 5; j++) g[j - 1] = c[j] < 0 ? INFINITY : fabs(s[j] - s[0]);
                d = np_min(np_min(np_min(g[0], g[1]), g[2]), g[3]);
            } else {
                d = c[1] < 0 ? INFINITY : s[1] - s[0];
            }
            best = np_min(best, np_min(d, cap)); /* from +inf: np_min(inf, m) is m, a NaN included */
        }
        out[k] = best;
    }
}


/* ------------------------------------------------------------------ available actions */

/*
 * DiscreteMetaAction.get_available_actions (intent.available_actions, fast_merge.action_masks) of the vehicles
 * cols (E, C) of E scenes of V vehicles (x, y, lane, target_speed: (E, V)), into out (E, C, 5): IDLE; LANE_LEFT /
 * LANE_RIGHT where the side lane of the current lane exists and is reachable from the position (not forbidden,
 * |r| <= 2 width, 0 <= s < length + 5 m); FASTER / SLOWER unless the set-point's grid index is the top / the
 * bottom one. With agents (E, C), the slots where it is 0 get IDLE only.
 */
void shieldpis_available(const RoadT *R, int64_t E, int64_t V, int64_t C, const double *x, const double *y,
                         const int64_t *lane, const double *target_speed, const int64_t *cols, const uint8_t *agents,
                         uint8_t *out) {
    int64_t n = R->n_grid;
    for (int64_t e = 0; e < E; e++) {
        for (int64_t c = 0; c < C; c++) {
            int64_t at = e * C + c, i = e * V + cols[at], own = lane[i];
            uint8_t *m = out + 5 * at, agent = agents ? agents[at] != 0 : 1;
            m[1] = 1; /* IDLE */
            for (int q = 0; q < 2; q++) {
                int64_t side = q == 0 ? R->side_left[own] : R->side_right[own];
                int reachable = 0;
                if (side >= 0) {
                    double s_, r_;
                    lane_sr(R, side, x[i], y[i], &s_, &r_);
                    reachable = (fabs(r_) <= 2 * R->width[side]) && (0 <= s_) &&
                                (s_ < R->length[side] + VEHICLE_LENGTH) && !R->forbidden[side];
                }
                m[q == 0 ? 0 : 2] = (uint8_t)(reachable && agent);
            }
            double u = (target_speed[i] - R->grid[0]) / (R->grid[n - 1] - R->grid[0]);
            double rounded = np_clip(nearbyint(u * (double)(n - 1)), 0, (double)(n - 1));
            int64_t index = isnan(rounded) ? INT64_MIN : (int64_t)rounded; /* numpy's cast of a NaN on x86-64 */
            m[3] = (uint8_t)(index < n - 1 && agent); /* FASTER */
            m[4] = (uint8_t)(index > 0 && agent);     /* SLOWER */
        }
    }
}

/* ------------------------------------------------------------------ headway distances */

/*
 * PaperMergeEnv.headway_distance (and the SEM priorities' headway) of the vehicles cols (E, C) of E scenes
 * of V vehicles (x, y, lane, active (E, V)): the smallest x gap to an active vehicle ahead whose lane is the
 * vehicle's own or next_lane of it, at most def, into out (E, C).
 */
void shieldpis_headways(const RoadT *R, int64_t E, int64_t V, int64_t C, const double *x, const double *y,
                        const int64_t *lane, const uint8_t *active, const int64_t *cols, double def, double *out) {
    for (int64_t e = 0; e < E; e++) {
        const double *xe = x + e * V;
        const int64_t *le = lane + e * V;
        const uint8_t *ae = active + e * V;
        for (int64_t c = 0; c < C; c++) {
            int64_t i = cols[e * C + c], l = le[i];
            int64_t nxt = next_lane(R, l, xe[i], y[e * V + i]);
            double best = INFINITY;
            for (int64_t j = 0; j < V; j++)
                if (xe[j] > xe[i] && (le[j] == l || le[j] == nxt) && ae[j]) best = np_min(best, xe[j] - xe[i]);
            out[e * C + c] = np_min(best, def);
        }
    }
}

/* ------------------------------------------------------------------ observations */

/*
 * fast_merge.observe for E scenes of V vehicles whose first C are the CAV slots (x, y, speed, heading, lane,
 * active (E, V); agents_mask (E, C)): per slot the rows [1, x, y, vx, vy] of the ego (absolute) and of its
 * 4 nearest candidates along its lane (relative), each feature f as -1 + (v - lo_f) * 2 / (hi_f - lo_f)
 * (ranges: lo_0, hi_0, ..., lo_3, hi_3), zero rows where nobody is left, as float32 into obs (E, C, 5, 5).
 * Returns 0, or 1 where a distance lies within 1e-9 of the perception distance or a key is not finite (numpy
 * function then decides; obs is then incomplete).
 */
int64_t shieldpis_observe(const RoadT *R, int64_t E, int64_t V, int64_t C, const double *x, const double *y,
                          const double *speed, const double *heading, const int64_t *lane, const uint8_t *active,
                          const uint8_t *agents_mask, double perception, const double *ranges, float *obs) {
    double *buf = malloc((3 * V + 1) * sizeof(double));
    if (!buf) return -1;
    double *vx = buf, *vy = buf + V, *key = buf + 2 * V;
    double scale[4];
    for (int f = 0; f < 4; f++) scale[f] = ranges[2 * f + 1] - ranges[2 * f];
    for (int64_t e = 0; e < E; e++) {
        const double *xe = x + e * V, *ye = y + e * V;
        for (int64_t j = 0; j < V; j++) {
            vx[j] = speed[e * V + j] * cos0(heading[e * V + j]);
            vy[j] = speed[e * V + j] * sin0(heading[e * V + j]);
        }
        for (int64_t i = 0; i < C; i++) {
            float *out = obs + (e * C + i) * 25;
            for (int q = 0; q < 25; q++) out[q] = 0.0f;
            if (!agents_mask[e * C + i]) continue;
            int64_t l = lane[e * V + i];
            double sx = R->sx[l], sy = R->sy[l], ux = R->dx[l], uy = R->dy[l];
            double ex = xe[i], ey = ye[i];
            double s_ego = (ex - sx) * ux + (ey - sy) * uy;
            int64_t count = 0;
            for (int64_t j = 0; j < V; j++) {
                double dx = xe[j] - ex, dy = ye[j] - ey;
                double dist = sqrt(dx * dx + dy * dy);
                if (fabs(dist - perception) <= 1e-9 * perception) {
                    free(buf);
                    return 1;
                }
                int cand = dist < perception && active[e * V + j] && j != i;
                double s_j = (xe[j] - sx) * ux + (ye[j] - sy) * uy;
                key[j] = cand ? fabs(s_j - s_ego) : INFINITY;
                if (cand && !isfinite(key[j])) {
                    free(buf);
                    return 1;
                }
                count += cand;
            }
            if (count > 4) count = 4;
            double ego[4] = {ex, ey, vx[i], vy[i]};
            for (int f = 0; f < 4; f++) out[1 + f] = (float)(-1.0 + (ego[f] - ranges[2 * f]) * 2.0 / scale[f]);
            out[0] = 1.0f;
            for (int64_t r = 0; r < count; r++) { /* the r-th smallest key, the first index on ties */
                int64_t best = -1;
                for (int64_t j = 0; j < V; j++)
                    if (key[j] < INFINITY && (best < 0 || key[j] < key[best])) best = j;
                key[best] = INFINITY;
                double rel[4] = {xe[best] - ex, ye[best] - ey, vx[best] - vx[i], vy[best] - vy[i]};
                float *row = out + 5 * (r + 1);
                row[0] = 1.0f;
                for (int f = 0; f < 4; f++) row[1 + f] = (float)(-1.0 + (rel[f] - ranges[2 * f]) * 2.0 / scale[f]);
            }
        }
    }
    free(buf);
    return 0;
}

static struct PyModuleDef kernel_module = {PyModuleDef_HEAD_INIT, "_kernel",
                                           "The compiled simulation frame (used through ctypes).", -1, NULL};

PyMODINIT_FUNC PyInit__kernel(void) { return PyModule_Create(&kernel_module); }

/* ------------------------------------------------------------------ the SEM's rank loop */

typedef struct { /* the batched SEM's decision loop (shieldpis_sem): inputs, and the arrays it updates */
    int64_t C, H, frames_per_decision, repeat, fallback_brake, log_cap;
    double reach_extra, within_at, d, tol, margin_cap;
    const int64_t *cav_cols, *order, *counts, *cand_order; /* (E, C), (E, C), (E,), (5,) */
    const uint8_t *valid, *available;                       /* (E, C), (E, C, 5) */
    int64_t *current;                                       /* (E, C) the actions, updated */
    double *states;                                         /* (E, V, T, 4) the current final roll-outs */
    uint8_t *crashed;                                       /* (E, V, T) */
    int64_t *targets;                                       /* (E, V, T) target lanes */
    uint8_t *conflict, *short_;                             /* (E, C) the roll-outs' two tests */
    StateT *next;                                           /* NULL, or the next state: its written fields */
    int64_t *rollouts, *snapshots, *fallback, *repaired, *n_repaired; /* (E,), (C, E, C), (E, C), (E, log_cap), (E,) */
} SemT;

/* one roll-out of scene k with the actions sets (C) into slot j of the scratch */
typedef struct {
    int64_t V, T, C;
    StateT st, kept[5];
    double *states[5];
    uint8_t *crashed[5], *within[5], *short_[5];
    int64_t *targets[5], *schedule;
    void *block;
} Scratch;

static void scratch_state(StateT *s, int64_t V, char *p) { /* the 17 fields of one scene, laid out from p */
    double *d = (double *)p;
    s->x = d, s->y = d + V, s->heading = d + 2 * V, s->speed = d + 3 * V, s->length = d + 4 * V, s->width = d + 5 * V;
    s->target_speed = d + 6 * V, s->timer = d + 7 * V, s->delta = d + 8 * V, s->impact_x = d + 9 * V;
    s->impact_y = d + 10 * V;
    int64_t *i = (int64_t *)(d + 11 * V);
    s->lane = i, s->target_lane = i + V, s->style = i + 2 * V;
    uint8_t *b = (uint8_t *)(i + 3 * V);
    s->crashed = b, s->is_cav = b + V, s->active = b + 2 * V;
}

static int scratch_init(Scratch *s, int64_t V, int64_t T, int64_t C, int64_t H) {
    size_t state_bytes = (size_t)V * (11 * 8 + 3 * 8 + 3) + 16;
    state_bytes = (state_bytes + 7) / 8 * 8;
    size_t per = (size_t)V * T * 4 * 8 + (size_t)V * T * 8 + (size_t)V * T + 2 * (size_t)C + 16;
    per = (per + 7) / 8 * 8;
    size_t total = 6 * state_bytes + 5 * per + (size_t)H * V * 8 + 64;
    char *p = malloc(total);
    if (!p) return -1;
    s->block = p, s->V = V, s->T = T, s->C = C;
    scratch_state(&s->st, V, p);
    p += state_bytes;
    for (int j = 0; j < 5; j++) {
        scratch_state(&s->kept[j], V, p);
        p += state_bytes;
    }
    for (int j = 0; j < 5; j++) {
        char *q = p;
        s->states[j] = (double *)q, q += (size_t)V * T * 4 * 8;
        s->targets[j] = (int64_t *)q, q += (size_t)V * T * 8;
        s->crashed[j] = (uint8_t *)q, q += (size_t)V * T;
        s->within[j] = (uint8_t *)q, q += C;
        s->short_[j] = (uint8_t *)q;
        p += per;
    }
    s->schedule = (int64_t *)p;
    return 0;
}

/* the roll-out of scene k (of the batch state src) with CAV actions sets (C), into scratch slot j */
static int64_t sem_rollout(const RoadT *R, const SemT *q, const StateT *src, Scratch *s, int64_t k,
                           const int64_t *sets, int j) {
    int64_t V = s->V, C = q->C, H = q->H, fpd = q->frames_per_decision;
    const int64_t *cols = q->cav_cols + k * C;
    const uint8_t *valid = q->valid + k * C;
    for (int64_t n = 0; n < H * V; n++) s->schedule[n] = NONE;
    for (int64_t c = 0; c < C; c++) {
        if (!valid[c]) continue;
        for (int64_t h = 0; h < H; h++) s->schedule[h * V + cols[c]] = (h == 0 || q->repeat) ? sets[c] : 1; /* IDLE */
    }
    NearT near = {C, cols, valid, q->reach_extra, q->within_at, q->d, q->tol, s->within[j], s->short_[j]};
    int64_t row = k;
    return shieldpis_run(R, &s->st, 1, V, H * fpd, fpd, s->schedule, H, NULL, s->states[j], s->crashed[j], NULL,
                         s->targets[j], NULL, q->next ? fpd : 0, q->next ? &s->kept[j] : NULL, &near, src, &row);
}

/* the margin of vehicle ego of scene k taking cand, its roll-out states (one scene, or the batch's row k) */
static double sem_margin(const RoadT *R, const StateT *src, int64_t V, int64_t T, int64_t k, int64_t ego,
                         int64_t cand, const double *states, const int64_t *targets, int batch, double cap) {
    int64_t tl = targets[((batch ? k * V : 0) + ego) * T + T - 1], srow = k;
    double out;
    shieldpis_margins(R, 1, V, T, states, src->x, src->y, src->lane, src->active, &k, &ego, &cand, &tl,
                      batch ? &srow : NULL, cap, &out);
    return out;
}

/* batch._first_best on one query's n candidates: the first acceptable of largest margin (NaN the largest) */
static int first_best(int n, const uint8_t *acceptable, const double *m) {
    double best = -INFINITY;
    int nan = 0;
    for (int j = 0; j < n; j++)
        if (acceptable[j]) {
            if (isnan(m[j])) nan = 1;
            else if (m[j] > best) best = m[j];
        }
    for (int j = 0; j < n; j++)
        if (acceptable[j] && (nan ? isnan(m[j]) : m[j] == best)) return j;
    return -1;
}

/* make scratch slot j the current final roll-out of scene k */
static void sem_adopt(const SemT *q, Scratch *s, int64_t k, int j) {
    int64_t V = s->V, T = s->T, C = q->C;
    memcpy(q->states + k * V * T * 4, s->states[j], (size_t)V * T * 4 * sizeof(double));
    memcpy(q->crashed + k * V * T, s->crashed[j], (size_t)V * T);
    memcpy(q->targets + k * V * T, s->targets[j], (size_t)V * T * sizeof(int64_t));
    memcpy(q->conflict + k * C, s->within[j], (size_t)C);
    memcpy(q->short_ + k * C, s->short_[j], (size_t)C);
    if (q->next) {
        const StateT *a = &s->kept[j];
        StateT *b = q->next;
        int64_t o = k * V;
#define KEEP(f, type) memcpy((type *)b->f + o, a->f, V * sizeof(type))
        KEEP(x, double), KEEP(y, double), KEEP(heading, double), KEEP(speed, double), KEEP(lane, int64_t);
        KEEP(target_lane, int64_t), KEEP(target_speed, double), KEEP(crashed, uint8_t), KEEP(timer, double);
        KEEP(impact_x, double), KEEP(impact_y, double);
#undef KEEP
    }
}

/* sem._set_points' value of candidate a of vehicle i (its speed's grid index), or NAN with *bad on a NaN index */
static double set_point(const RoadT *R, const StateT *src, int64_t i, int64_t a, int *bad) {
    int64_t n = R->n_grid;
    double u = (src->speed[i] - R->grid[0]) / (R->grid[n - 1] - R->grid[0]);
    double rounded = np_clip(nearbyint(u * (double)(n - 1)), 0, (double)(n - 1));
    if (isnan(rounded)) {
        *bad = 1;
        return NAN;
    }
    int64_t index = (int64_t)rounded;
    if (a == 3) return R->grid[index + 1 < n - 1 ? index + 1 : n - 1]; /* FASTER */
    if (a == 4) return R->grid[index - 1 > 0 ? index - 1 : 0];         /* SLOWER */
    return src->target_speed[i];
}

/* np.argmin / np.argmax of n values: the first extreme one, the first NaN where there is one */
static int arg_extreme(int n, const double *v, int largest) {
    int best = 0;
    for (int j = 0; j < n; j++) {
        if (isnan(v[j])) return j;
        if (largest ? v[j] > v[best] : v[j] < v[best]) best = j;
    }
    return best;
}

typedef struct { /* one conflicted CAV's candidates (sem_query) */
    int n, any, ran[5];
    int64_t cands[5];
    uint8_t acceptable[5];
    double m[5];
} Query;

/* The candidates of CAV slot of scene k in candidate order (not its current action with skip_current), each
   roll-out run into scratch slot j, except the current action's: the current final roll-out. A candidate is
   acceptable when neither the slot nor any slot of keep (C) is in conflict in its roll-out. Margins of the
   acceptable ones (first_best reads no other), of every one where none is and all_if_none is set (the
   max-margin fallback). Returns shieldpis_run's code. */
static int64_t sem_query(const RoadT *R, const SemT *q, const StateT *src, Scratch *s, int64_t k, int64_t slot,
                         int skip_current, const uint8_t *keep, int all_if_none, int64_t *sets, Query *out) {
    int64_t C = q->C, V = s->V, T = s->T, *cur = q->current + k * C, ego = q->cav_cols[k * C + slot];
    const uint8_t *avail = q->available + (k * C + slot) * 5, *conflict = q->conflict + k * C;
    out->n = out->any = 0;
    for (int a = 0; a < 5; a++) {
        int64_t cand = q->cand_order[a];
        int n = out->n, ran = cand != cur[slot];
        if (!avail[cand] || (skip_current && !ran)) continue;
        if (ran) {
            memcpy(sets, cur, C * sizeof(int64_t));
            sets[slot] = cand;
            int64_t code = sem_rollout(R, q, src, s, k, sets, n);
            if (code) return code;
        }
        const uint8_t *f = ran ? s->within[n] : conflict;
        int ok = !f[slot];
        for (int64_t c = 0; c < C && ok; c++)
            if (f[c] && keep[c]) ok = 0;
        out->cands[n] = cand, out->ran[n] = ran, out->acceptable[n] = (uint8_t)ok;
        out->any |= ok;
        out->n++;
    }
    for (int j = 0; j < out->n; j++) {
        int ran = out->ran[j];
        out->m[j] = out->acceptable[j] || (!out->any && all_if_none)
                        ? sem_margin(R, src, V, T, k, ego, out->cands[j], ran ? s->states[j] : q->states,
                                     ran ? s->targets[j] : q->targets, !ran, q->margin_cap)
                        : -INFINITY;
    }
    return 0;
}

/*
 * batch._sem_batch's decision loop, scene by scene (the scenes are independent): the ranks in priority order
 * (q->order), then the repair passes, with the current final roll-outs given (the joint roll-outs of the
 * proposed actions, as recorded by shieldpis_run with near) and updated in place. Each candidate roll-out is a
 * shieldpis_run of one scene. Returns 0; -1 out of memory; -2 a lane index out of range; -4 a scene's repair log
 * is full; -5 a NaN set-point index (the Python loop then runs instead, as it does for every nonzero return).
 */
int64_t shieldpis_sem(const RoadT *R, const StateT *src, int64_t E, int64_t V, int64_t T, const SemT *q) {
    int64_t C = q->C;
    Scratch s;
    if (scratch_init(&s, V, T, C, q->H)) return -1;
    uint8_t *decided = malloc(C + 1), *keep = malloc(C + 1);
    int64_t *sets = malloc((C + 1) * sizeof(int64_t));
    if (!decided || !sets || !keep) {
        free(s.block), free(decided), free(sets), free(keep);
        return -1;
    }
    int64_t code = 0;
    Query qu;
    for (int64_t k = 0; k < E && code == 0; k++) {
        int64_t *cur = q->current + k * C;
        const int64_t *order = q->order + k * C, count = q->counts[k];
        const uint8_t *valid = q->valid + k * C;
        uint8_t *conflict = q->conflict + k * C;
        memset(decided, 0, C);
        q->rollouts[k] = 1;
        q->n_repaired[k] = 0;
        for (int64_t c = 0; c < C; c++) q->fallback[k * C + c] = NONE;
        for (int64_t r = 0; r < C && code == 0; r++) {
            if (r < count) {
                int64_t slot = order[r];
                if (conflict[slot]) {
                    for (int64_t c = 0; c < C; c++) keep[c] = decided[c] && !conflict[c];
                    if ((code = sem_query(R, q, src, &s, k, slot, 0, keep, !q->fallback_brake, sets, &qu))) break;
                    q->rollouts[k] += qu.n;
                    int pick = first_best(qu.n, qu.acceptable, qu.m);
                    if (pick < 0 && qu.n > 0) { /* no acceptable candidate: the fallback */
                        if (q->fallback_brake) {
                            double sp[5];
                            int bad = 0;
                            for (int j = 0; j < qu.n; j++)
                                sp[j] = set_point(R, src, k * V + q->cav_cols[k * C + slot], qu.cands[j], &bad);
                            if (bad) {
                                code = -5;
                                break;
                            }
                            pick = arg_extreme(qu.n, sp, 0);
                        } else {
                            pick = arg_extreme(qu.n, qu.m, 1);
                        }
                        q->fallback[k * C + slot] = qu.cands[pick];
                    }
                    if (pick >= 0) {
                        cur[slot] = qu.cands[pick];
                        if (qu.ran[pick]) sem_adopt(q, &s, k, pick);
                    }
                }
                decided[slot] = 1;
            }
            memcpy(q->snapshots + (r * E + k) * C, cur, C * sizeof(int64_t));
        }
        /* the repair passes: while the last pass repaired a CAV and some CAV is still in conflict */
        int sweeping = 0;
        for (int64_t c = 0; c < C; c++) sweeping |= conflict[c];
        while (sweeping && code == 0) {
            int repaired_now = 0;
            for (int64_t r = 0; r < count && code == 0; r++) {
                int64_t slot = order[r];
                if (!conflict[slot]) continue;
                for (int64_t c = 0; c < C; c++) keep[c] = valid[c] && !conflict[c];
                if ((code = sem_query(R, q, src, &s, k, slot, 1, keep, 0, sets, &qu))) break;
                q->rollouts[k] += qu.n;
                if (!qu.any) continue;
                int pick = first_best(qu.n, qu.acceptable, qu.m);
                cur[slot] = qu.cands[pick];
                q->fallback[k * C + slot] = NONE;
                if (q->n_repaired[k] >= q->log_cap) {
                    code = -4;
                    break;
                }
                q->repaired[k * q->log_cap + q->n_repaired[k]++] = slot;
                repaired_now = 1;
                sem_adopt(q, &s, k, pick);
            }
            int still = 0;
            for (int64_t c = 0; c < C; c++) still |= conflict[c];
            sweeping = repaired_now && still;
        }
    }
    free(s.block), free(decided), free(sets), free(keep);
    return code;
}
