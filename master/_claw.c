/* The control law's per-slot arithmetic in one compiled call (master.control.ControlLaw, square J).
 *
 * Given the task coordinates p and the Jacobian J (hil.arm.kinematics), this computes what
 * ControlLaw.__call__ computes in Python: the reference p_d(t), dp_d/dt (master.tasks.Task.reference),
 * v_d of eq. 12 (eq. 15 in z for the force task), u = J^-1 v_d by LU with partial pivoting, and the
 * scaling of u into the joints' velocity limits. The master runs it at every bus slot; in Python
 * the arithmetic on a few numbers cost ~40 us, most of it per-call overhead.
 *
 * Every operation is the reference's, in its order: Python float arithmetic as Python rounds it
 * (float % as Python's float_rem; math.sin/cos are the C library's), Eigen's PartialPivLU as Eigen
 * 3 computes it for a dynamic matrix of size <= 16 (unblocked: pivot on the first largest |a|,
 * divide the column below, rank-1 update; then the unit-lower and upper column-wise solves), and
 * numpy's `e @ e` as its OpenBLAS ddot rounds it on this machine kind (a fused multiply-add chain,
 * see hil/arm/_cchain.c). Compiled without contraction (setup.py: -ffp-contract=off).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include "../hil/_cargs.h"
#include "../hil/_ccapi.h"
#include <math.h>
#include <string.h>

#define MAX_N 16  /* Eigen's LU is blocked above 16 x 16 */
#define MAX_LU MAX_N

typedef struct {
    PyObject_HEAD
    int n;
    double start[MAX_N];
    int line_axes[MAX_N];
    int n_line_axes;
    double line_length, line_time, osc_amplitude, osc_omega;
    int osc_axis;
    int is_force;
    double force_target;
    int angles_lo, angles_hi;   /* the coordinates that are angles: [lo, hi) */
    double a, kp, ki;           /* gains */
    double max_velocity[MAX_N];
} Law;

static int Law_init(Law *self, PyObject *args, PyObject *kwds)
{
    static char *kwlist[] = {"start", "line_axes", "line_length", "line_time", "osc_amplitude", "osc_omega",
                             "osc_axis", "is_force", "force_target", "angles", "gains", "max_velocity", NULL};
    PyObject *start, *axes, *maxv;
    int lo, hi;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "OOddddipd(ii)(ddd)O", kwlist, &start, &axes, &self->line_length,
                                     &self->line_time, &self->osc_amplitude, &self->osc_omega, &self->osc_axis,
                                     &self->is_force, &self->force_target, &lo, &hi, &self->a, &self->kp, &self->ki,
                                     &maxv)) {
        self->n = 0;
        return -1;
    }
    self->n = 0; /* not usable until every field is read and checked (set last): a failed __init__ leaves it so */
    Py_ssize_t n = PySequence_Length(start);
    if (n < 0)
        return -1;
    if (n < 1 || n > MAX_LU) {
        PyErr_Format(PyExc_ValueError, "start: 1 to %d coordinates, not %zd", MAX_LU, n);
        return -1;
    }
    if (read_doubles(start, self->start, n, "start") < 0 || read_doubles(maxv, self->max_velocity, n, "max_velocity") < 0)
        return -1;
    PyObject *fast = PySequence_Fast(axes, "line_axes");
    if (fast == NULL)
        return -1;
    Py_ssize_t na = PySequence_Fast_GET_SIZE(fast);
    if (na > n) {
        Py_DECREF(fast);
        PyErr_SetString(PyExc_ValueError, "line_axes: at most one per coordinate");
        return -1;
    }
    self->n_line_axes = (int)na;
    for (Py_ssize_t k = 0; k < na; k++) {
        long v = PyLong_AsLong(PySequence_Fast_GET_ITEM(fast, k));
        if (v == -1 && PyErr_Occurred()) {
            Py_DECREF(fast);
            return -1;
        }
        if (v < 0 || v >= n) {
            Py_DECREF(fast);
            PyErr_Format(PyExc_ValueError, "line_axes: coordinate %ld of %zd", v, n);
            return -1;
        }
        self->line_axes[k] = (int)v;
    }
    Py_DECREF(fast);
    if ((self->osc_amplitude != 0.0 && (self->osc_axis < 0 || self->osc_axis >= n)) || (self->is_force && n < 3)
        || lo < 0 || hi > n || lo > hi) {
        PyErr_SetString(PyExc_ValueError, "osc_axis, the force task's z or the angle coordinates out of range");
        return -1;
    }
    self->angles_lo = lo;
    self->angles_hi = hi;
    self->n = (int)n;
    return 0;
}

/* Python's min(a, b) and max(a, b) of two floats: the first unless the second is strictly smaller/larger */
static inline double py_min(double a, double b) { return b < a ? b : a; }
static inline double py_max(double a, double b) { return b > a ? b : a; }

/* Python's float % (Objects/floatobject.c, float_rem) */
static double py_mod(double vx, double wx)
{
    double mod = fmod(vx, wx);
    if (mod) {
        if ((wx < 0) != (mod < 0))
            mod += wx;
    } else {
        mod = copysign(0.0, wx);
    }
    return mod;
}

/* x = J^-1 b as eigenpy's PartialPivLU(J).solve(b) computes it (Eigen 3, a dynamic matrix of size
 * <= 16): the unblocked LU of a column-major copy (pivot on the first largest |a| of the column,
 * divide the column below by the pivot, rank-1 update), b permuted, then the triangular solves as
 * Eigen's triangular_solve_matrix does them for a one-column right-hand side: panels of SOLVE_PANEL
 * columns, inside a panel x_r -= x_i l_ri one by one, below it x_r -= (the panel's sum, in column
 * order); the upper solve multiplies by 1 / u_ii. Checked to the bit against eigenpy for n = 1..16
 * (tests/test_compiled_kernels.py). */
#define SOLVE_PANEL 4

static void lu_solve(int n, const double *J, const double *b, double *x)
{
    double lu[MAX_LU * MAX_LU]; /* column-major: lu[c * n + r] */
    for (int r = 0; r < n; r++)
        for (int c = 0; c < n; c++)
            lu[c * n + r] = J[r * n + c];
    int perm[MAX_LU];
    for (int k = 0; k < n; k++) {
        int best = k;
        double biggest = fabs(lu[k * n + k]);
        for (int r = k + 1; r < n; r++) {
            double v = fabs(lu[k * n + r]);
            if (v > biggest) {
                biggest = v;
                best = r;
            }
        }
        perm[k] = best;
        if (biggest != 0.0) {
            if (best != k)
                for (int c = 0; c < n; c++) {
                    double t = lu[c * n + k];
                    lu[c * n + k] = lu[c * n + best];
                    lu[c * n + best] = t;
                }
            double pivot = lu[k * n + k];
            for (int r = k + 1; r < n; r++)
                lu[k * n + r] /= pivot;
        }
        for (int c = k + 1; c < n; c++)
            for (int r = k + 1; r < n; r++)
                lu[c * n + r] -= lu[k * n + r] * lu[c * n + k];
    }
    memmove(x, b, sizeof(double) * n);
    for (int k = 0; k < n; k++)
        if (perm[k] != k) {
            double t = x[k];
            x[k] = x[perm[k]];
            x[perm[k]] = t;
        }
    for (int p0 = 0; p0 < n; p0 += SOLVE_PANEL) {  /* unit lower, panels from the top */
        int p1 = p0 + SOLVE_PANEL < n ? p0 + SOLVE_PANEL : n;
        for (int i = p0; i < p1; i++)
            for (int r = i + 1; r < p1; r++)
                x[r] -= x[i] * lu[i * n + r];
        for (int r = p1; r < n; r++) {
            double sum = 0.0;
            for (int k = p0; k < p1; k++)
                sum += lu[k * n + r] * x[k];
            x[r] -= sum;
        }
    }
    for (int p1 = n; p1 > 0; ) {                   /* upper, panels from the bottom */
        int p0 = p1 - SOLVE_PANEL > 0 ? p1 - SOLVE_PANEL : 0;
        for (int i = p1 - 1; i >= p0; i--) {
            x[i] *= 1.0 / lu[i * n + i];
            for (int r = p0; r < i; r++)
                x[r] -= x[i] * lu[i * n + r];
        }
        for (int r = 0; r < p0; r++) {
            double sum = 0.0;
            for (int k = p0; k < p1; k++)
                sum += lu[k * n + r] * x[k];
            x[r] -= sum;
        }
        p1 = p0;
    }
}

static PyObject *claw_solve(PyObject *module, PyObject *args)
{
    (void)module;
    PyObject *jo, *bo, *xo;
    if (!PyArg_ParseTuple(args, "OOO", &jo, &bo, &xo))
        return NULL;
    Py_buffer bb, jb, xb;
    Py_ssize_t n = PyObject_Length(bo);
    if (n < 0)
        return NULL;
    if (n < 1 || n > MAX_LU) {
        PyErr_Format(PyExc_ValueError, "solve: 1 to %d unknowns, not %zd", MAX_LU, n);
        return NULL;
    }
    if (get_buffer(bo, &bb, n, 0, "b") < 0)
        return NULL;
    if (get_buffer(jo, &jb, n * n, 0, "J") < 0) {
        PyBuffer_Release(&bb);
        return NULL;
    }
    if (get_buffer(xo, &xb, n, 1, "x") < 0) {
        PyBuffer_Release(&bb);
        PyBuffer_Release(&jb);
        return NULL;
    }
    lu_solve((int)n, jb.buf, bb.buf, xb.buf);
    PyBuffer_Release(&bb);
    PyBuffer_Release(&jb);
    PyBuffer_Release(&xb);
    Py_RETURN_NONE;
}

/* Law.command's arithmetic: u (n) from p and J at t; 0 with |p_d - p| in *last_error, or -1 */
static int command_into(const Law *self, double t, const double *p, const double *J, double force, double integral,
                        double *u, double *last_error_out)
{
    int n = self->n;
    /* master.tasks.Task.reference(t) */
    double pd[MAX_N], dpd[MAX_N];
    memcpy(pd, self->start, sizeof(double) * n);
    memset(dpd, 0, sizeof(double) * n);
    double tau = py_min(py_max(t, 0.0), self->line_time);  /* min(max(t, 0.0), T), NaN kept as Python does */
    double w = M_PI / self->line_time;
    double shift = 0.5 * self->line_length * (1.0 - cos(w * tau));
    int moving = 0.0 < t && t < self->line_time;
    double speed = moving ? 0.5 * self->line_length * w * sin(w * t) : 0.0;
    for (int k = 0; k < self->n_line_axes; k++) {
        int ax = self->line_axes[k];
        pd[ax] += shift;
        if (moving)
            dpd[ax] = speed;
    }
    if (self->osc_amplitude != 0.0) {
        int k = self->osc_axis;
        pd[k] += self->osc_amplitude * sin(self->osc_omega * t);
        dpd[k] = self->osc_amplitude * self->osc_omega * cos(self->osc_omega * t);
    }
    /* ControlLaw.desired_task_velocity */
    double err[MAX_N], vd[MAX_N];
    for (int k = 0; k < n; k++)
        err[k] = pd[k] - p[k];
    for (int k = self->angles_lo; k < self->angles_hi; k++)
        err[k] = py_mod(err[k] + M_PI, 2 * M_PI) - M_PI;
    for (int k = 0; k < n; k++)
        vd[k] = self->a * err[k] + dpd[k];
    if (self->is_force)
        err[2] = 0.0;
    double sq = 0.0;
    for (int k = 0; k < n; k++)
        sq = fma(err[k], err[k], sq);
    double last_error = sqrt(sq);
    if (self->is_force) {
        double f_err = self->force_target - force;
        vd[2] = -(self->kp * f_err + self->ki * integral);
    }
    double x[MAX_N];
    lu_solve(n, J, vd, x);
    /* scale into the velocity limits: max of |u_k| / limit_k (NaN if any is), divide if above 1 */
    double ratio = -INFINITY;
    int nan = 0;
    for (int k = 0; k < n; k++) {
        if (self->max_velocity[k] == 0.0) { /* the reference's abs(u) / 0.0 */
            PyErr_SetString(PyExc_ZeroDivisionError, "float division by zero");
            return -1;
        }
        double v = fabs(x[k]) / self->max_velocity[k];
        if (v != v)
            nan = 1;
        else if (v > ratio)
            ratio = v;
    }
    if (!nan && ratio > 1.0)
        for (int k = 0; k < n; k++)
            x[k] = x[k] / ratio;
    memcpy(u, x, sizeof(double) * n);
    *last_error_out = last_error;
    return 0;
}

static PyObject *Law_command(Law *self, PyObject *args)
{
    double t, force, integral;
    PyObject *po, *jo, *uo;
    if (!PyArg_ParseTuple(args, "dOOddO", &t, &po, &jo, &force, &integral, &uo))
        return NULL;
    int n = self->n;
    if (n == 0) {
        PyErr_SetString(PyExc_RuntimeError, "Law is not initialised");
        return NULL;
    }
    Py_buffer pb, jb, ub;
    if (get_buffer(po, &pb, n, 0, "p") < 0)
        return NULL;
    if (get_buffer(jo, &jb, (Py_ssize_t)n * n, 0, "J") < 0) {
        PyBuffer_Release(&pb);
        return NULL;
    }
    if (get_buffer(uo, &ub, n, 1, "u") < 0) {
        PyBuffer_Release(&pb);
        PyBuffer_Release(&jb);
        return NULL;
    }
    const double *p = pb.buf, *J = jb.buf;
    double last_error;
    int rc = command_into(self, t, p, J, force, integral, ub.buf, &last_error);
    PyBuffer_Release(&pb);
    PyBuffer_Release(&jb);
    PyBuffer_Release(&ub);
    return rc < 0 ? NULL : PyFloat_FromDouble(last_error);
}

static PyMethodDef Law_methods[] = {
    {"command", (PyCFunction)Law_command, METH_VARARGS,
     "command(t, p, J, force, integral, u) -> |p_d - p|: write the joint velocity command into u."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject LawType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "master._claw.Law",
    .tp_doc = "Law(start, line_axes, line_length, line_time, osc_amplitude, osc_omega, osc_axis, is_force, "
              "force_target, angles=(lo, hi), gains=(a, kp, ki), max_velocity): the square control law, compiled.",
    .tp_basicsize = sizeof(Law),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Law_init,
    .tp_methods = Law_methods,
};

/* scheme E's joint (see claw_choose) */
static Py_ssize_t choose_joint(Py_ssize_t n, Py_ssize_t m, const double *u, const double *J, const double *uold,
                               const double *w)
{
    Py_ssize_t best = 0;
    double top = 0.0;
    for (Py_ssize_t k = 0; k < n; k++) {
        double sum = 0.0;
        for (Py_ssize_t i = 0; i < m; i++) {
            double x = w ? w[i] * J[i * n + k] : J[i * n + k];
            sum += x * x;
        }
        double score = fabs(u[k] - uold[k]) * sqrt(sum);
        if (score != score) {  /* numpy's argmax stops at the first NaN */
            best = k;
            break;
        }
        if (k == 0 || score > top) {
            top = score;
            best = k;
        }
    }
    return best;
}

/* argmax_k |u_k - u_old_k| sqrt(sum_i (w_i J_ik)^2): scheme E's choice (master.schedulers,
 * OptimizedOrdering.scores then numpy's argmax: the column sums in row order as numpy's einsum
 * adds them for these shapes, the first largest score, the first NaN if any is NaN) */
static PyObject *claw_choose(PyObject *module, PyObject *args)
{
    (void)module;
    PyObject *uo, *jo, *oo, *wo;
    if (!PyArg_ParseTuple(args, "OOOO", &uo, &jo, &oo, &wo))
        return NULL;
    Py_ssize_t n = PyObject_Length(uo);
    if (n < 0)
        return NULL;
    if (n < 1 || PyObject_Length(jo) < 1) {
        PyErr_SetString(PyExc_ValueError, "choose: u and J must not be empty");
        return NULL;
    }
    Py_buffer ub, jb, ob, wb;
    Py_ssize_t m = PyObject_Length(jo);
    if (m < 0)
        return NULL;
    int weighted = wo != Py_None;
    if (get_buffer(uo, &ub, n, 0, "u") < 0)
        return NULL;
    if (get_buffer(jo, &jb, m * n, 0, "J") < 0) {
        PyBuffer_Release(&ub);
        return NULL;
    }
    if (get_buffer(oo, &ob, n, 0, "u_old") < 0) {
        PyBuffer_Release(&ub);
        PyBuffer_Release(&jb);
        return NULL;
    }
    if (weighted && get_buffer(wo, &wb, m, 0, "weights") < 0) {
        PyBuffer_Release(&ub);
        PyBuffer_Release(&jb);
        PyBuffer_Release(&ob);
        return NULL;
    }
    Py_ssize_t best = choose_joint(n, m, ub.buf, jb.buf, ob.buf, weighted ? wb.buf : NULL);
    PyBuffer_Release(&ub);
    PyBuffer_Release(&jb);
    PyBuffer_Release(&ob);
    if (weighted)
        PyBuffer_Release(&wb);
    return PyLong_FromSsize_t(best);
}

/* the C API (hil/_ccapi.h) */
static int capi_size(PyObject *o) { return ((Law *)o)->n; }

static int capi_command(PyObject *o, double t, const double *p, const double *jac, double force, double integral,
                        double *u, double *last_error)
{
    return command_into((const Law *)o, t, p, jac, force, integral, u, last_error);
}

static PyMethodDef module_methods[] = {
    {"choose", claw_choose, METH_VARARGS,
     "choose(u, J, u_old, weights or None) -> k: scheme E's joint, argmax of |u - u_old| times the column norms "
     "of W J."},
    {"solve", claw_solve, METH_VARARGS,
     "solve(J, b, x): write J^-1 b into x as eigenpy.PartialPivLU(J).solve(b) computes it (n <= 16)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "master._claw", "The control law's per-slot arithmetic, compiled (see master.control).",
    -1, module_methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__claw(void)
{
    if (PyType_Ready(&LawType) < 0)
        return NULL;
    PyObject *mod = PyModule_Create(&module);
    if (mod == NULL)
        return NULL;
    static LawCAPI api = {&LawType, capi_size, capi_command, choose_joint};
    if (PyModule_AddObjectRef(mod, "Law", (PyObject *)&LawType) < 0 || hil_capi_export(mod, HIL_LAW_CAPI, &api) < 0) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
