/* The position-limit crossing of an emulated joint's motion, in C: shared by firmware_emu/_climit.c
 * (limit_crossing, for Python) and firmware_emu/_cjoint.c (the joint's compiled command), so that both
 * compute it with the same operations. See _climit.c for what they mirror. */
#ifndef HIL_CLIMIT_H
#define HIL_CLIMIT_H

#include <math.h>

static inline double py_min(double a, double b) { return b < a ? b : a; }
static inline double py_max(double a, double b) { return b > a ? b : a; }

/* hil.core.plant.motion_at */
static inline void motion_at(double t0, double q0, double v0, double target, double accel, double t, double *q, double *v)
{
    double dt = t - t0, dv = target - v0, ramp = fabs(dv) / accel;
    if (dt < ramp) {
        double a = dv > 0 ? accel : -accel;
        *q = q0 + v0 * dt + 0.5 * a * dt * dt;
        *v = v0 + a * dt;
        return;
    }
    double q_ramp = q0 + 0.5 * (v0 + target) * ramp;
    *q = q_ramp + target * (dt - ramp);
    *v = target;
}

/* first_exceed: the first tau in [0, length) at which c0 + c1 tau + c2 tau^2 is at or beyond limit
 * while rising; NAN for none */
static inline double first_exceed(double c0, double c1, double c2, double limit, double length)
{
    double best = INFINITY;
    if (c0 >= limit && c1 > 0)
        return 0.0;
    if (c2 == 0.0) {
        if (c1 > 0)
            best = py_max(0.0, (limit - c0) / c1);
    } else {
        double disc = c1 * c1 - 4.0 * c2 * (c0 - limit);
        if (disc >= 0.0) {
            double root = sqrt(disc);
            double taus[2] = {(-c1 + root) / (2.0 * c2), (-c1 - root) / (2.0 * c2)};
            for (int k = 0; k < 2; k++)
                if (taus[k] >= 0.0 && c1 + 2.0 * c2 * taus[k] > 0.0)
                    best = py_min(best, taus[k]);
        }
        if (c2 > 0.0) {
            double tau_v = -c1 / (2.0 * c2);
            if (tau_v >= 0.0 && c0 + c1 * tau_v + c2 * tau_v * tau_v >= limit)
                best = py_min(best, tau_v);
        }
    }
    return best < length ? best : NAN;
}

/* limit_crossing's value (accel != 0: the caller checks) */
static inline double crossing(double t0, double q0, double v0, double target, double accel, double now, double lower,
                              double upper)
{
    double t_ramp = t0 + fabs(target - v0) / accel;  /* Segment.t_reach */
    double a = target > v0 ? accel : -accel;
    double p_t0[2], p_q0[2], p_v0[2], p_c2[2], p_len[2];
    int pieces = 0;
    double q, v;
    if (now < t_ramp) {
        motion_at(t0, q0, v0, target, accel, now, &q, &v);
        p_t0[pieces] = now; p_q0[pieces] = q; p_v0[pieces] = v; p_c2[pieces] = 0.5 * a; p_len[pieces] = t_ramp - now;
        pieces++;
    }
    double start = py_max(now, t_ramp);
    motion_at(t0, q0, v0, target, accel, start, &q, &v);
    p_t0[pieces] = start; p_q0[pieces] = q; p_v0[pieces] = target; p_c2[pieces] = 0.0; p_len[pieces] = INFINITY;
    pieces++;
    for (int k = 0; k < pieces; k++) {
        double hits[2];
        int nh = 0;
        if (upper < INFINITY)
            hits[nh++] = first_exceed(p_q0[k], p_v0[k], p_c2[k], upper, p_len[k]);
        if (lower > -INFINITY)
            hits[nh++] = first_exceed(-p_q0[k], -p_v0[k], -p_c2[k], -lower, p_len[k]);
        double found = NAN;
        int any = 0;
        for (int h = 0; h < nh; h++)
            if (!isnan(hits[h])) {
                found = any ? py_min(found, hits[h]) : hits[h];
                any = 1;
            }
        if (any)
            return p_t0[k] + found;
    }
    return INFINITY;
}


#endif
