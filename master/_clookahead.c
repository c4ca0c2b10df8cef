/* The lookahead schedulers' rollout (master.lookahead.rollout_reference), compiled: schemes G, H and
 * J play every candidate forward over the next slots at every bus slot, and in numpy on arrays of a
 * few numbers that was some 250 calls of per-call overhead a decision (about 0.4 ms).
 *
 * rollout(jac, jinv, p, velocity, running, accel, max_velocity, col_norm, joints, values, p_ref,
 *         pd, dpd, surface, params, out)
 *   the Model's arrays (jac m x n, jinv n x m, p m, velocity/running/accel/max_velocity/col_norm n),
 *   the candidates (joints, values), the task's reference at the substeps (p_ref, T x m) and at each
 *   slot's start (pd, dpd, slots x m), the surface height at the substeps (T, or None outside the
 *   force task); params: (slots, substeps, stride, base_policy, force_task, a, kp, ki, target,
 *   limit, k, force, integral, h, c_err) with c_err = position_weight * k * k.
 *
 * Every operation is numpy's, in its order: elementwise arithmetic as written (no contraction:
 * -ffp-contract=off), np.minimum/maximum/max/clip propagating NaN, argmax the first largest (a NaN
 * first), a stable argsort's first `stride` joints (ties to the lower index, NaN last), each row's
 * sum of squares column after column, and the products `x @ M.T` as this machine's OpenBLAS rounds
 * them: a fused multiply-add chain from 0 in index order (as in hil/arm/_cchain.c).
 * tests/test_lookahead_compiled.py probes numpy's rounding and compares the rollout with its reference.
 *
 * rollout(..., out): the costs into `out` (float64, one per candidate).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include "../hil/_cargs.h"
#include <math.h>
#include <string.h>

#define MAX_N 31 /* numpy's dgemm rounds x @ M.T as an fma chain up to 31 summed terms (master.lookahead._compilable) */
#define MAX_M 8
#define MAX_C 64

static inline double np_minimum(double a, double b) { return (a != a || b != b) ? NAN : (a < b ? a : b); }
static inline double np_maximum(double a, double b) { return (a != a || b != b) ? NAN : (a > b ? a : b); }

/* one row of x @ M.T (M rows x cols, x cols): out[i] = sum_l x[l] M[i, l], a fused multiply-add chain
 * from 0 (OpenBLAS's dgemm kernel on this machine kind) */
static inline void times_transpose(int rows, int cols, const double *x, const double *M, double *out)
{
    for (int i = 0; i < rows; i++) {
        const double *row = M + (size_t)i * cols;
        double acc = 0.0;
        for (int l = 0; l < cols; l++)
            acc = fma(x[l], row[l], acc);
        out[i] = acc;
    }
}

/* the reference's _squares of one row: e0 e0 + e1 e1 + ..., left to right */
static inline double sum_squares(int m, const double *e)
{
    double acc = e[0] * e[0];
    for (int j = 1; j < m; j++)
        acc = acc + e[j] * e[j];
    return acc;
}

/* numpy's float less for sorting: NaN last */
static inline int sort_less(double a, double b) { return a < b || (b != b && a == a); }

typedef struct {
    Py_buffer b;
    int held;
} Buf;

static int take(Buf *x, PyObject *o, Py_ssize_t count, const char *what)
{
    if (get_buffer(o, &x->b, count, 0, what) < 0)
        return -1;
    x->held = 1;
    return 0;
}

static PyObject *lookahead_rollout(PyObject *module, PyObject *args)
{
    (void)module;
    PyObject *o[15];
    int slots, substeps, stride, base_policy, force_task;
    double a, kp, ki, target, limit, k, force0, integral0, h, c_err;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOOOOO(iiippdddddddddd)O", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5],
                          &o[6], &o[7], &o[8], &o[9], &o[10], &o[11], &o[12], &o[13], &slots, &substeps, &stride,
                          &base_policy, &force_task, &a, &kp, &ki, &target, &limit, &k, &force0, &integral0, &h,
                          &c_err, &o[14]))
        return NULL;
    PyObject *jac_o = o[0], *joints_o = o[8];
    /* the sizes from the arrays themselves */
    Py_buffer probe;
    if (PyObject_GetBuffer(jac_o, &probe, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_ND) < 0)
        return NULL;
    int ndim = probe.ndim;
    Py_ssize_t m = ndim == 2 ? probe.shape[0] : 0, n = ndim == 2 ? probe.shape[1] : 0;
    PyBuffer_Release(&probe);
    Py_ssize_t count = PySequence_Size(joints_o);
    if (count < 0)
        return NULL;
    if (ndim != 2 || m < 1 || m > MAX_M || n < 1 || n > MAX_N || count < 1 || count > MAX_C || slots < 1
        || substeps < 1 || stride < 1 || slots > 1000000 / substeps || (force_task && m < 3)) {
        PyErr_SetString(PyExc_ValueError, "rollout: a 1..8 x 1..31 Jacobian, 1..64 candidates, slots, substeps and "
                                          "stride >= 1 (the force task with z as coordinate 2)");
        return NULL;
    }
    Py_ssize_t T = (Py_ssize_t)slots * substeps;
    Buf jac = {0}, jinv = {0}, p0 = {0}, vel0 = {0}, run0 = {0}, acc = {0}, vmax = {0}, cn = {0}, vals = {0},
        pref = {0}, pd = {0}, dpd = {0}, surf = {0}, out = {0};
    PyObject *result = NULL;
    double *work = NULL;
    int *joint = NULL;
    if (take(&jac, o[0], m * n, "jac") < 0 || take(&jinv, o[1], n * m, "jinv") < 0 || take(&p0, o[2], m, "p") < 0
        || take(&vel0, o[3], n, "velocity") < 0 || take(&run0, o[4], n, "running") < 0
        || take(&acc, o[5], n, "accel") < 0 || take(&vmax, o[6], n, "max_velocity") < 0
        || take(&cn, o[7], n, "col_norm") < 0 || take(&vals, o[9], count, "values") < 0
        || take(&pref, o[10], T * m, "p_ref") < 0 || take(&pd, o[11], (Py_ssize_t)slots * m, "pd") < 0
        || take(&dpd, o[12], (Py_ssize_t)slots * m, "dpd") < 0
        || (force_task && take(&surf, o[13], T, "surface") < 0))
        goto done;
    if (get_buffer(o[14], &out.b, count, 1, "out") < 0)
        goto done;
    out.held = 1;
    joint = PyMem_Malloc(sizeof(int) * (size_t)count);
    work = PyMem_Malloc(sizeof(double) * (size_t)count * (size_t)(4 * n + 2 * m + 2));
    if (joint == NULL || work == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    for (Py_ssize_t c = 0; c < count; c++) {
        PyObject *item = PySequence_GetItem(joints_o, c);
        long v = item == NULL ? -1 : PyLong_AsLong(item);
        Py_XDECREF(item);
        if (v == -1 && PyErr_Occurred())
            goto done;
        if (v < -n || v >= n) {
            PyErr_SetString(PyExc_IndexError, "rollout: a candidate's joint out of range");
            goto done;
        }
        joint[c] = (int)(v < 0 ? v + n : v);
    }
    const double *J = jac.b.buf, *JI = jinv.b.buf, *P0 = p0.b.buf, *V0 = vel0.b.buf, *R0 = run0.b.buf,
        *A = acc.b.buf, *VM = vmax.b.buf, *CN = cn.b.buf, *VAL = vals.b.buf, *PR = pref.b.buf, *PD = pd.b.buf,
        *DPD = dpd.b.buf, *S = force_task ? surf.b.buf : NULL;
    double *running = work, *velocity = running + count * n, *dq = velocity + count * n, *u = dq + count * n,
        *force = u + count * n, *integral = force + count, *p = integral + count, *e = p + count * m,
        *cost = out.b.buf;
    for (Py_ssize_t c = 0; c < count; c++) {
        memcpy(running + c * n, R0, sizeof(double) * (size_t)n);
        memcpy(velocity + c * n, V0, sizeof(double) * (size_t)n);
        memset(dq + c * n, 0, sizeof(double) * (size_t)n);
        running[c * n + joint[c]] = VAL[c];
        force[c] = force0;
        integral[c] = integral0;
        cost[c] = 0.0;
    }
    for (int j = 0; j < slots; j++) {
        if (j && base_policy) {
            for (Py_ssize_t c = 0; c < count; c++) {
                double *pc = p + c * m, *uc = u + c * n, *rc = running + c * n, vd[MAX_M];
                times_transpose((int)m, (int)n, dq + c * n, J, pc); /* p = model.p + dq @ jac.T */
                for (Py_ssize_t i = 0; i < m; i++)
                    pc[i] = P0[i] + pc[i];
                for (Py_ssize_t i = 0; i < m; i++)
                    vd[i] = a * (PD[j * m + i] - pc[i]) + DPD[j * m + i];
                if (force_task)
                    vd[2] = -(kp * (target - force[c]) + ki * integral[c]);
                times_transpose((int)n, (int)m, vd, JI, uc); /* u = v_d @ jinv.T */
                /* ratio = max(|u| / max_velocity) (NaN if any is); u /= maximum(ratio, 1) */
                double ratio = -INFINITY;
                int nan = 0;
                for (Py_ssize_t l = 0; l < n; l++) {
                    double r = fabs(uc[l]) / VM[l];
                    if (r != r)
                        nan = 1;
                    else if (r > ratio)
                        ratio = r;
                }
                double div = nan ? NAN : np_maximum(ratio, 1.0);
                for (Py_ssize_t l = 0; l < n; l++)
                    uc[l] = uc[l] / div;
                double scores[MAX_N];
                for (Py_ssize_t l = 0; l < n; l++)
                    scores[l] = fabs(uc[l] - rc[l]) * CN[l];
                if (stride == 1) {
                    int best = 0; /* argmax: the first largest, the first NaN */
                    for (int l = 0; l < n && scores[best] == scores[best]; l++)
                        if (scores[l] != scores[l] || scores[l] > scores[best])
                            best = l;
                    rc[best] = uc[best];
                } else if (stride >= n) {
                    memcpy(rc, uc, sizeof(double) * (size_t)n);
                } else {
                    /* argsort(-scores, kind="stable")[:stride]: the smallest -score not yet taken, the
                     * lower index of equal ones, NaN last */
                    char taken[MAX_N] = {0};
                    for (int i = 0; i < stride; i++) {
                        int best = -1;
                        for (int q = 0; q < n; q++)
                            if (!taken[q] && (best < 0 || sort_less(-scores[q], -scores[best])))
                                best = q;
                        taken[best] = 1;
                        rc[best] = uc[best];
                    }
                }
            }
        }
        for (int s = 0; s < substeps; s++) {
            Py_ssize_t i = (Py_ssize_t)j * substeps + s;
            for (Py_ssize_t c = 0; c < count; c++) {
                double *rc = running + c * n, *vc = velocity + c * n, *dc = dq + c * n, *pc = p + c * m,
                    *ec = e + c * m;
                for (Py_ssize_t l = 0; l < n; l++) {
                    double dv = rc[l] - vc[l];
                    double ramp = fabs(dv) / A[l];
                    double within = np_minimum(ramp, h);
                    double step = copysign(A[l], dv);
                    dc[l] = dc[l] + ((vc[l] * within + 0.5 * step * within * within) + rc[l] * (h - within));
                    vc[l] = ramp > h ? vc[l] + step * h : rc[l];
                }
                times_transpose((int)m, (int)n, dc, J, pc); /* p = model.p + dq @ jac.T */
                for (Py_ssize_t q = 0; q < m; q++)
                    ec[q] = PR[i * m + q] - (P0[q] + pc[q]);
                if (force_task)
                    pc[2] = P0[2] + pc[2];
                if (force_task) {
                    double f = k * np_maximum(S[i] - pc[2], 0.0);
                    force[c] = f;
                    double x = integral[c] + (target - f) * h;
                    integral[c] = np_minimum(np_maximum(x, -limit), limit); /* np.clip */
                    ec[2] = 0.0;
                    double d = target - f;
                    cost[c] = cost[c] + (d * d + c_err * sum_squares((int)m, ec));
                } else {
                    cost[c] = cost[c] + sum_squares((int)m, ec);
                }
            }
        }
    }
    result = Py_NewRef(Py_None);
done:
    PyMem_Free(work);
    PyMem_Free(joint);
    Buf *all[] = {&jac, &jinv, &p0, &vel0, &run0, &acc, &vmax, &cn, &vals, &pref, &pd, &dpd, &surf, &out};
    for (size_t q = 0; q < sizeof(all) / sizeof(all[0]); q++)
        if (all[q]->held)
            PyBuffer_Release(&all[q]->b);
    return result;
}

static PyMethodDef methods[] = {
    {"rollout", lookahead_rollout, METH_VARARGS,
     "rollout(jac, jinv, p, velocity, running, accel, max_velocity, col_norm, joints, values, p_ref, pd, dpd, "
     "surface, params, out): the candidates' costs into out"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_clookahead", NULL, -1, methods};

PyMODINIT_FUNC PyInit__clookahead(void) { return PyModule_Create(&module_def); }
