/* The arm's task coordinates p(q) and their Jacobian J(q) in one compiled call (hil.arm.kinematics).
 *
 * The master computes them at every bus slot; in Python each call spent most of its ~40 us in the
 * glue around Pinocchio (four frame Jacobians, the Euler-rate map, the elbow angle's chain rule),
 * not in Pinocchio. This is that whole computation for a serial chain of axis-aligned revolute and
 * prismatic joints (every URDF joint whose axis is x, y or z of its frame: the shipped arm, the Panda,
 * the UR arms); ArmModel keeps the Pinocchio path for other chains and as the reference the tests
 * compare this with.
 *
 * The operations are Pinocchio's, in its order (forward kinematics: SE3 products as Pinocchio 3's
 * joint transforms compute them, pinocchio/src/multibody/joint/joint-revolute.hxx and
 * -prismatic.hxx; joint Jacobian columns p x R.col(axis); LOCAL_WORLD_ALIGNED frame Jacobians
 * v - p_f x w, pinocchio/src/algorithm/jacobian.hxx), then hil.arm.kinematics' own float
 * arithmetic in its order. Compiled without contraction (setup.py: -ffp-contract=off), so every
 * product and sum is rounded as in the reference. Where the reference hands a small product to
 * numpy, numpy hands it to OpenBLAS, whose kernels round as fused multiply-adds; MM3 and VM3 are
 * those roundings as measured on an AVX-512 machine (numpy 2.4's OpenBLAS 0.3.31: matrix @ matrix
 * fuses in index order, vector @ matrix fuses the first two terms), with C's exact fma(). So on
 * such a machine the two paths agree to the bit; elsewhere numpy's BLAS may round otherwise, and
 * they agree to a few ulp (the tests allow 1e-12). This path rounds the same on every machine.
 */
#define PY_SSIZE_T_CLEAN
#define _GNU_SOURCE
#include <Python.h>
#include "../_cargs.h"
#include "../_ccapi.h"
#include <math.h>
#include <string.h>

#define MAX_JOINTS 32
#define MAX_FRAMES 4

/* sum of a_k b_k, k = 0..2, as numpy's matrix @ matrix and vector @ matrix round it (see above) */
#define MM3(a0, b0, a1, b1, a2, b2) fma((a2), (b2), fma((a1), (b1), (a0) * (b0)))
#define VM3(a0, b0, a1, b1, a2, b2) (fma((a0), (b0), (a1) * (b1)) + (a2) * (b2))

enum { RX = 0, RY = 1, RZ = 2, PX = 3, PY = 4, PZ = 5 };

typedef struct { double r[9]; double p[3]; } SE3; /* rotation row-major, translation */

typedef struct {
    PyObject_HEAD
    int n;                      /* actuated joints = columns of J */
    int m;                      /* task coordinates: 3 (position), 6 (pose), 7 (pose+elbow) */
    int nframes;                /* 1 (tool) or 4 (tool, shoulder, elbow, wrist) */
    int kind[MAX_JOINTS + 1];   /* joint 1..n */
    int parent[MAX_JOINTS + 1];
    int iq[MAX_JOINTS + 1];     /* index in q; column index is j - 1 */
    SE3 place[MAX_JOINTS + 1];
    int fparent[MAX_FRAMES];
    SE3 fplace[MAX_FRAMES];
    double rref_t[9];           /* R_ref^T */
    double eref[3];             /* elbow reference direction */
} Chain;

/* a0 b0 + a1 b1 + a2 b2 as Eigen sums a row of a 3 x 3 product: rows 0 and 1 are one SSE2 packet,
 * summed in index order; row 2, the scalar rest, is Eigen's unrolled reduction, a0 b0 + (a1 b1 + a2 b2) */
static inline double eigen_dot3(int row, double a0, double b0, double a1, double b1, double a2, double b2)
{
    return row < 2 ? a0 * b0 + a1 * b1 + a2 * b2 : a0 * b0 + (a1 * b1 + a2 * b2);
}

/* Pinocchio's SE3 product a * b: R = Ra Rb, p = pa + Ra pb */
static void se3_mul(const SE3 *a, const SE3 *b, SE3 *out)
{
    SE3 t;
    for (int i = 0; i < 3; i++) {
        const double *ra = a->r + 3 * i;
        for (int j = 0; j < 3; j++)
            t.r[3 * i + j] = eigen_dot3(i, ra[0], b->r[j], ra[1], b->r[3 + j], ra[2], b->r[6 + j]);
        t.p[i] = a->p[i] + eigen_dot3(i, ra[0], b->p[0], ra[1], b->p[1], ra[2], b->p[2]);
    }
    *out = t;
}

static void cross(const double a[3], const double b[3], double out[3])
{
    double o0 = a[1] * b[2] - a[2] * b[1];
    double o1 = a[2] * b[0] - a[0] * b[2];
    double o2 = a[0] * b[1] - a[1] * b[0];
    out[0] = o0; out[1] = o1; out[2] = o2;
}

#define COL(s, k, i) ((s)->r[3 * (i) + (k)]) /* element i of column k */

/* placement * (joint motion of `kind` at q), as Pinocchio's TransformRevolute/TransformPrismatic
 * se3Action computes it */
static void joint_transform(int kind, double q, const SE3 *pl, SE3 *out)
{
    *out = *pl;
    if (kind >= PX) {
        int axis = kind - PX;
        for (int i = 0; i < 3; i++)
            out->p[i] = pl->p[i] + COL(pl, axis, i) * q;
        return;
    }
    double s, c;
    sincos(q, &s, &c);
    double a[3], b[3], x[3];
    /* the column that stays, the one that turns (c * first + s * second), the third by a cross */
    int keep = kind, turn, from1, from2;
    if (kind == RX) { turn = 1; from1 = 1; from2 = 2; }
    else if (kind == RY) { turn = 2; from1 = 2; from2 = 0; }
    else { turn = 0; from1 = 0; from2 = 1; }
    for (int i = 0; i < 3; i++) {
        a[i] = COL(pl, keep, i);
        b[i] = c * COL(pl, from1, i) + s * COL(pl, from2, i);
    }
    int third;
    if (kind == RX) { cross(a, b, x); third = 2; }       /* col2 = col0 x col1 */
    else if (kind == RY) { cross(a, b, x); third = 0; }  /* col0 = col1 x col2 */
    else { cross(a, b, x); third = 1; }                  /* col1 = col2 x col0 */
    for (int i = 0; i < 3; i++) {
        COL(out, keep, i) = a[i];
        COL(out, turn, i) = b[i];
        COL(out, third, i) = x[i];
    }
}

/* Python's math.hypot, which rounds differently from C's hypot (its own algorithm since 3.8) */
static PyObject *math_hypot = NULL;

static double py_hypot(double a, double b)
{
    PyObject *r = PyObject_CallFunction(math_hypot, "dd", a, b);
    if (r == NULL)
        return -1.0;
    double v = PyFloat_AsDouble(r);
    Py_DECREF(r);
    return v;
}

/* (rotation 9, translation 3) -> SE3 */
static int read_se3(PyObject *rot, PyObject *trans, SE3 *out)
{
    if (read_doubles(rot, out->r, 9, "rotation (9 numbers, row by row)") < 0)
        return -1;
    return read_doubles(trans, out->p, 3, "translation (3 numbers)");
}

static int Chain_init(Chain *self, PyObject *args, PyObject *kwds)
{
    static char *kwlist[] = {"joints", "frames", "m", "r_ref_t", "elbow_ref", NULL};
    PyObject *joints, *frames, *rref, *eref;
    int m;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "OOiOO", kwlist, &joints, &frames, &m, &rref, &eref))
        return -1;
    self->n = 0; /* not usable until every field is read (set last): a failed __init__ leaves it so */
    if (m != 3 && m != 6 && m != 7) {
        PyErr_SetString(PyExc_ValueError, "m: 3, 6 or 7 task coordinates");
        return -1;
    }
    Py_ssize_t n = PySequence_Length(joints), nf = PySequence_Length(frames);
    if (n < 0 || nf < 0)
        return -1;
    if (n < 1 || n > MAX_JOINTS) {
        PyErr_Format(PyExc_ValueError, "joints: 1 to %d, not %zd", MAX_JOINTS, n);
        return -1;
    }
    if (nf != (m == 7 ? 4 : 1)) {
        PyErr_SetString(PyExc_ValueError, "frames: the tool's (and for m = 7 the shoulder's, elbow's and wrist's)");
        return -1;
    }
    for (Py_ssize_t j = 0; j < n; j++) {
        PyObject *item = PySequence_GetItem(joints, j), *rot, *trans;
        int kind, parent, iq;
        if (item == NULL)
            return -1;
        int ok = PyArg_ParseTuple(item, "iiiOO", &kind, &parent, &iq, &rot, &trans);
        if (ok && (kind < RX || kind > PZ || parent < 0 || parent > j || iq < 0 || iq >= n)) {
            PyErr_Format(PyExc_ValueError, "joint %zd: kind 0-5, parent 0..%zd, q index 0..%zd", j + 1, j, n - 1);
            ok = 0;
        }
        if (ok && read_se3(rot, trans, &self->place[j + 1]) < 0)
            ok = 0;
        Py_DECREF(item);
        if (!ok)
            return -1;
        self->kind[j + 1] = kind;
        self->parent[j + 1] = parent;
        self->iq[j + 1] = iq;
    }
    for (Py_ssize_t f = 0; f < nf; f++) {
        PyObject *item = PySequence_GetItem(frames, f), *rot, *trans;
        int parent;
        if (item == NULL)
            return -1;
        int ok = PyArg_ParseTuple(item, "iOO", &parent, &rot, &trans);
        if (ok && (parent < 0 || parent > n)) {
            PyErr_Format(PyExc_ValueError, "frame %zd: parent joint 0..%zd", f, n);
            ok = 0;
        }
        if (ok && read_se3(rot, trans, &self->fplace[f]) < 0)
            ok = 0;
        Py_DECREF(item);
        if (!ok)
            return -1;
        self->fparent[f] = parent;
    }
    if (read_doubles(rref, self->rref_t, 9, "r_ref_t (9 numbers, row by row)") < 0
        || read_doubles(eref, self->eref, 3, "elbow_ref (3 numbers)") < 0)
        return -1;
    self->m = m;
    self->nframes = (int)nf;
    self->n = (int)n;
    return 0;
}

static int check_ready(const Chain *self)
{
    if (self->n == 0) {
        PyErr_SetString(PyExc_RuntimeError, "Chain is not initialised");
        return -1;
    }
    return 0;
}

/* the LOCAL_WORLD_ALIGNED Jacobian rows of frame f: lin (3 x n) and, if ang, ang (3 x n) */
static void frame_jacobian(const Chain *self, const double *jv, const double *jw, const SE3 *of, int parent,
                           double *lin, double *ang)
{
    int n = self->n;
    memset(lin, 0, sizeof(double) * 3 * n);
    if (ang)
        memset(ang, 0, sizeof(double) * 3 * n);
    for (int j = parent; j > 0; j = self->parent[j]) {
        int c = j - 1;
        double w[3] = {jw[c], jw[n + c], jw[2 * n + c]}, x[3];
        cross(of->p, w, x);
        for (int i = 0; i < 3; i++) {
            lin[i * n + c] = jv[i * n + c] - x[i];
            if (ang)
                ang[i * n + c] = w[i];
        }
    }
}

/* the joint placements o[1..n] at q */
static void joint_placements(const Chain *self, const double *q, SE3 *o)
{
    for (int j = 1; j <= self->n; j++) {
        SE3 li;
        joint_transform(self->kind[j], q[self->iq[j]], &self->place[j], &li);
        if (self->parent[j] > 0)
            se3_mul(&o[self->parent[j]], &li, &o[j]);
        else
            o[j] = li;
    }
}

/* the joint placements o[1..n] and the task frames' of[] at q */
static void placements(const Chain *self, const double *q, SE3 *o, SE3 *of)
{
    joint_placements(self, q, o);
    for (int f = 0; f < self->nframes; f++) {
        if (self->fparent[f] > 0)
            se3_mul(&o[self->fparent[f]], &self->fplace[f], &of[f]);
        else
            of[f] = self->fplace[f];
    }
}

/* forward kinematics: joint placements o[1..n], the task frames' of[], and the joint Jacobian
 * columns (world frame, at the joints: linear jv, angular jw, 3 x n each) */
static void forward(const Chain *self, const double *q, SE3 *o, SE3 *of, double *jv, double *jw)
{
    int n = self->n;
    placements(self, q, o, of);
    for (int j = 1; j <= n; j++) {
        int c = j - 1;
        if (self->kind[j] >= PX) {
            int axis = self->kind[j] - PX;
            for (int i = 0; i < 3; i++) {
                jv[i * n + c] = COL(&o[j], axis, i);
                jw[i * n + c] = 0.0;
            }
        } else {
            double w[3] = {COL(&o[j], self->kind[j], 0), COL(&o[j], self->kind[j], 1), COL(&o[j], self->kind[j], 2)};
            double v[3];
            cross(o[j].p, w, v);
            for (int i = 0; i < 3; i++) {
                jv[i * n + c] = v[i];
                jw[i * n + c] = w[i];
            }
        }
    }
}

/* what the elbow angle phi = atan2(y, x) and its gradient need, from the shoulder, elbow and wrist
 * placements of[1..3] (ArmModel._elbow_terms: n = d / |d|, d = w - s, ev = e - s, c = r x ev; a
 * shoulder on the wrist gives nd 0 and the divisions' infinities or NaN, for the caller to judge) */
typedef struct { double nd, n[3], ev[3], cc[3], rn, en, x, y; } Elbow;

static void elbow_terms(const Chain *self, const SE3 *of, Elbow *e)
{
    const double *sh = of[1].p, *el = of[2].p, *wr = of[3].p;
    double dx = wr[0] - sh[0], dy = wr[1] - sh[1], dz = wr[2] - sh[2];
    e->nd = sqrt(dx * dx + dy * dy + dz * dz);
    double n0 = e->n[0] = dx / e->nd, n1 = e->n[1] = dy / e->nd, n2 = e->n[2] = dz / e->nd;
    double *ev = e->ev, *cc = e->cc;
    ev[0] = el[0] - sh[0];
    ev[1] = el[1] - sh[1];
    ev[2] = el[2] - sh[2];
    double rx = self->eref[0], ry = self->eref[1], rz = self->eref[2];
    cc[0] = ry * ev[2] - rz * ev[1];
    cc[1] = rz * ev[0] - rx * ev[2];
    cc[2] = rx * ev[1] - ry * ev[0];
    e->rn = rx * n0 + ry * n1 + rz * n2;
    e->en = ev[0] * n0 + ev[1] * n1 + ev[2] * n2;
    e->x = rx * ev[0] + ry * ev[1] + rz * ev[2] - e->rn * e->en;
    e->y = n0 * cc[0] + n1 * cc[1] + n2 * cc[2];
}

/* p(q) and J(q) into p (m) and J (m x n): 0, or -1 with an exception (a singular elbow geometry) */
static int jacobian_into(const Chain *self, const double *q, double *p, double *J)
{
    int n = self->n, m = self->m;
    SE3 o[MAX_JOINTS + 1], of[MAX_FRAMES];
    double jv[3 * MAX_JOINTS], jw[3 * MAX_JOINTS];
    forward(self, q, o, of, jv, jw);
    double tool_w[3 * MAX_JOINTS];
    frame_jacobian(self, jv, jw, &of[0], self->fparent[0], J, m > 3 ? tool_w : NULL); /* rows 0-2 of J */
    p[0] = of[0].p[0]; p[1] = of[0].p[1]; p[2] = of[0].p[2];
    if (m == 3)
        return 0;

    /* ZYX Euler angles of R_ref^T R */
    const double *rt = self->rref_t, *rt_tool = of[0].r;
    double r[9];
    for (int i = 0; i < 3; i++)
        for (int k = 0; k < 3; k++)
            r[3 * i + k] = MM3(rt[3 * i], rt_tool[k], rt[3 * i + 1], rt_tool[3 + k], rt[3 * i + 2], rt_tool[6 + k]);
    double alpha = atan2(r[7], r[8]);
    double h = py_hypot(r[7], r[8]);
    if (h == -1.0 && PyErr_Occurred())
        return -1;
    double beta = atan2(-r[6], h);
    double gamma = atan2(r[3], r[0]);
    p[3] = alpha; p[4] = beta; p[5] = gamma;
    /* rows 3-5: (E^-1 R_ref^T) omega */
    double cb = cos(beta), sb = sin(beta), cg = cos(gamma), sg = sin(gamma);
    double e[9] = {cg / cb, sg / cb, 0.0, -sg, cg, 0.0, cg * sb / cb, sg * sb / cb, 1.0}, a[9];
    for (int i = 0; i < 3; i++)
        for (int k = 0; k < 3; k++)
            a[3 * i + k] = MM3(e[3 * i], rt[k], e[3 * i + 1], rt[3 + k], e[3 * i + 2], rt[6 + k]);
    for (int i = 0; i < 3; i++)
        for (int c = 0; c < n; c++)
            J[(3 + i) * n + c] = MM3(a[3 * i], tool_w[c], a[3 * i + 1], tool_w[n + c], a[3 * i + 2], tool_w[2 * n + c]);
    if (m == 6)
        return 0;

    /* the elbow angle phi and its gradient: hil.arm.kinematics.ArmModel._elbow_terms/_elbow_jacobian */
    Elbow eb;
    elbow_terms(self, of, &eb);
    if (eb.nd == 0.0) { /* shoulder and wrist at one point: the reference divides by zero too */
        PyErr_SetString(PyExc_ZeroDivisionError, "float division by zero");
        return -1;
    }
    double nd = eb.nd, n0 = eb.n[0], n1 = eb.n[1], n2 = eb.n[2], rn = eb.rn, en = eb.en, x = eb.x, y = eb.y;
    const double *ev = eb.ev, *cc = eb.cc;
    double rx = self->eref[0], ry = self->eref[1], rz = self->eref[2];
    p[6] = atan2(y, x);
    if (x * x + y * y == 0.0) { /* the elbow on the shoulder-wrist axis: no angle, as in the reference */
        PyErr_SetString(PyExc_ZeroDivisionError, "float division by zero");
        return -1;
    }
    double k = 1.0 / (x * x + y * y);
    double ge[3] = {(x * (n1 * rz - n2 * ry) - y * (rx - rn * n0)) * k,
                    (x * (n2 * rx - n0 * rz) - y * (ry - rn * n1)) * k,
                    (x * (n0 * ry - n1 * rx) - y * (rz - rn * n2)) * k};
    double rr[3] = {rx, ry, rz}, nn[3] = {n0, n1, n2}, gn[3], gd[3], gs[3];
    for (int i = 0; i < 3; i++)
        gn[i] = (x * cc[i] + y * (en * rr[i] + rn * ev[i])) * k;
    double gnn = gn[0] * n0 + gn[1] * n1 + gn[2] * n2;
    for (int i = 0; i < 3; i++) {
        gd[i] = (gn[i] - gnn * nn[i]) / nd;
        gs[i] = -ge[i] - gd[i];
    }
    double js[3 * MAX_JOINTS], je[3 * MAX_JOINTS], jwr[3 * MAX_JOINTS];
    frame_jacobian(self, jv, jw, &of[1], self->fparent[1], js, NULL);
    frame_jacobian(self, jv, jw, &of[2], self->fparent[2], je, NULL);
    frame_jacobian(self, jv, jw, &of[3], self->fparent[3], jwr, NULL);
    for (int c = 0; c < n; c++) {
        double de = VM3(ge[0], je[c], ge[1], je[n + c], ge[2], je[2 * n + c]);
        double dw = VM3(gd[0], jwr[c], gd[1], jwr[n + c], gd[2], jwr[2 * n + c]);
        double ds = VM3(gs[0], js[c], gs[1], js[n + c], gs[2], js[2 * n + c]);
        J[6 * n + c] = de + dw + ds;
    }
    return 0;
}

static PyObject *Chain_jacobian(Chain *self, PyObject *args)
{
    PyObject *qo, *po, *jo;
    if (!PyArg_ParseTuple(args, "OOO", &qo, &po, &jo) || check_ready(self) < 0)
        return NULL;
    int n = self->n, m = self->m;
    Py_buffer qb, pb, jb;
    if (PyObject_GetBuffer(qo, &qb, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        return NULL;
    if (PyObject_GetBuffer(po, &pb, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0) {
        PyBuffer_Release(&qb);
        return NULL;
    }
    if (PyObject_GetBuffer(jo, &jb, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0) {
        PyBuffer_Release(&qb);
        PyBuffer_Release(&pb);
        return NULL;
    }
    PyObject *result = NULL;
    const char *fq = qb.format ? qb.format : "B", *fp = pb.format ? pb.format : "B", *fj = jb.format ? jb.format : "B";
    if (strcmp(fq, "d") || strcmp(fp, "d") || strcmp(fj, "d") || qb.len != (Py_ssize_t)(sizeof(double) * n)
        || pb.len != (Py_ssize_t)(sizeof(double) * m) || jb.len != (Py_ssize_t)(sizeof(double) * m * n)) {
        PyErr_Format(PyExc_ValueError, "jacobian(q, p, J): float64 arrays of %d, %d and %d x %d", n, m, m, n);
        goto done;
    }
    if ((char *)pb.buf < (char *)jb.buf + jb.len && (char *)jb.buf < (char *)pb.buf + pb.len) {
        PyErr_SetString(PyExc_ValueError, "jacobian(q, p, J): p and J overlap");
        goto done;
    }
    const double *q = qb.buf;
    double *p = pb.buf, *J = jb.buf;
    if (jacobian_into(self, q, p, J) < 0)
        goto done;
    result = Py_NewRef(Py_None);
done:
    PyBuffer_Release(&qb);
    PyBuffer_Release(&pb);
    PyBuffer_Release(&jb);
    return result;
}

static PyObject *se3_tuple(const SE3 *x)
{
    return Py_BuildValue("(ddddddddd)(ddd)", x->r[0], x->r[1], x->r[2], x->r[3], x->r[4], x->r[5], x->r[6], x->r[7],
                         x->r[8], x->p[0], x->p[1], x->p[2]);
}

/* q (n numbers) from a float64 buffer or any sequence of numbers */
static int read_q(const Chain *self, PyObject *arg, double *q)
{
    if (PyObject_CheckBuffer(arg)) {
        Py_buffer b;
        if (PyObject_GetBuffer(arg, &b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) == 0) {
            int ok = b.format && !strcmp(b.format, "d") && b.len == (Py_ssize_t)sizeof(double) * self->n;
            if (ok)
                memcpy(q, b.buf, sizeof(double) * self->n);
            PyBuffer_Release(&b);
            if (ok)
                return 0;
        } else {
            PyErr_Clear();
        }
    }
    return read_doubles(arg, q, self->n, "q");
}

/* the task frames' placements of[] at the q given as `arg`; -1 with an exception */
static int frames_at(Chain *self, PyObject *arg, SE3 *of)
{
    double q[MAX_JOINTS];
    if (check_ready(self) < 0 || read_q(self, arg, q) < 0)
        return -1;
    SE3 o[MAX_JOINTS + 1];
    placements(self, q, o, of);
    return 0;
}

static PyObject *Chain_tool_position(Chain *self, PyObject *arg)
{
    SE3 of[MAX_FRAMES];
    if (frames_at(self, arg, of) < 0)
        return NULL;
    return Py_BuildValue("(ddd)", of[0].p[0], of[0].p[1], of[0].p[2]);
}

static PyObject *Chain_frames(Chain *self, PyObject *arg)
{
    SE3 of[MAX_FRAMES];
    if (frames_at(self, arg, of) < 0)
        return NULL;
    PyObject *out = PyList_New(self->nframes);
    for (int f = 0; out != NULL && f < self->nframes; f++) {
        PyObject *item = se3_tuple(&of[f]);
        if (item == NULL)
            Py_CLEAR(out);
        else
            PyList_SET_ITEM(out, f, item);
    }
    return out;
}

/* p(q) into p (m), for the truth after a run: the placements as `jacobian` computes them, then
 * ArmModel.task_many's arithmetic on them (C's hypot, which is numpy's; the elbow angle as
 * _elbow_terms computes it; a degenerate elbow geometry gives NaN or an infinity, as numpy does) */
static void task_at(const Chain *self, const double *q, double *p)
{
    SE3 o[MAX_JOINTS + 1], of[MAX_FRAMES];
    placements(self, q, o, of);
    p[0] = of[0].p[0]; p[1] = of[0].p[1]; p[2] = of[0].p[2];
    if (self->m == 3)
        return;
    const double *rt = self->rref_t, *rt_tool = of[0].r;
    double r[9];
    for (int i = 0; i < 3; i++)
        for (int k = 0; k < 3; k++)
            r[3 * i + k] = MM3(rt[3 * i], rt_tool[k], rt[3 * i + 1], rt_tool[3 + k], rt[3 * i + 2], rt_tool[6 + k]);
    p[3] = atan2(r[7], r[8]);
    p[4] = atan2(-r[6], hypot(r[7], r[8]));
    p[5] = atan2(r[3], r[0]);
    if (self->m == 6)
        return;
    Elbow eb;
    elbow_terms(self, of, &eb);
    p[6] = atan2(eb.y, eb.x);
}

/* task_many(qs, out): p(q) of every row of qs (N x n) into out (N x m), float64 C-contiguous */
static PyObject *Chain_task_many(Chain *self, PyObject *args)
{
    PyObject *qo, *po;
    if (!PyArg_ParseTuple(args, "OO", &qo, &po) || check_ready(self) < 0)
        return NULL;
    Py_buffer qb, pb;
    if (PyObject_GetBuffer(qo, &qb, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        return NULL;
    if (PyObject_GetBuffer(po, &pb, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0) {
        PyBuffer_Release(&qb);
        return NULL;
    }
    int n = self->n, m = self->m;
    Py_ssize_t rows = qb.len / (Py_ssize_t)(sizeof(double) * n);
    const char *fq = qb.format ? qb.format : "B", *fp = pb.format ? pb.format : "B";
    PyObject *result = NULL;
    if (strcmp(fq, "d") || strcmp(fp, "d") || qb.len != rows * (Py_ssize_t)(sizeof(double) * n)
        || pb.len != rows * (Py_ssize_t)(sizeof(double) * m)) {
        PyErr_Format(PyExc_ValueError, "task_many(qs, out): float64 arrays of N x %d and N x %d", n, m);
    } else if ((char *)pb.buf < (char *)qb.buf + qb.len && (char *)qb.buf < (char *)pb.buf + pb.len) {
        PyErr_SetString(PyExc_ValueError, "task_many(qs, out): qs and out overlap");
    } else {
        const double *q = qb.buf;
        double *p = pb.buf;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t k = 0; k < rows; k++)
            task_at(self, q + k * n, p + k * m);
        Py_END_ALLOW_THREADS
        result = Py_NewRef(Py_None);
    }
    PyBuffer_Release(&qb);
    PyBuffer_Release(&pb);
    return result;
}

/* the C API (hil/_ccapi.h) */
static void capi_size(PyObject *o, int *n, int *m)
{
    const Chain *self = (const Chain *)o;
    *n = self->n;
    *m = self->n ? self->m : 0;
}

static int capi_jacobian(PyObject *o, const double *q, double *p, double *jac)
{
    return jacobian_into((const Chain *)o, q, p, jac);
}

/* the tool frame's origin as forward() places it, without the Jacobian columns and the other task
 * frames (the same products, so the same numbers: the sensor's sample at every millisecond) */
static void capi_tool_position(PyObject *o, const double *q, double *out)
{
    const Chain *self = (const Chain *)o;
    SE3 x[MAX_JOINTS + 1];
    joint_placements(self, q, x);
    if (self->fparent[0] > 0) {
        SE3 tool;
        se3_mul(&x[self->fparent[0]], &self->fplace[0], &tool);
        memcpy(out, tool.p, sizeof(double) * 3);
    } else {
        memcpy(out, self->fplace[0].p, sizeof(double) * 3);
    }
}

static PyMethodDef Chain_methods[] = {
    {"tool_position", (PyCFunction)Chain_tool_position, METH_O,
     "tool_position(q) -> (x, y, z): the tool frame's origin at q, as Pinocchio's forward kinematics gives it."},
    {"frames", (PyCFunction)Chain_frames, METH_O,
     "frames(q): the task frames' world placements [(rotation row by row, translation), ...] at q."},
    {"task_many", (PyCFunction)Chain_task_many, METH_VARARGS,
     "task_many(qs, out): write p(q) of every row of qs (N x n) into out (N x m), float64 arrays."},
    {"jacobian", (PyCFunction)Chain_jacobian, METH_VARARGS,
     "jacobian(q, p, J): write p(q) (m) and J(q) (m x n) into the float64 arrays p and J."},
    {NULL, NULL, 0, NULL},
};

static PyObject *Chain_get_n(Chain *self, void *closure) { (void)closure; return PyLong_FromLong(self->n); }
static PyObject *Chain_get_m(Chain *self, void *closure) { (void)closure; return PyLong_FromLong(self->m); }

static PyGetSetDef Chain_getset[] = {
    {"n", (getter)Chain_get_n, NULL, "actuated joints", NULL},
    {"m", (getter)Chain_get_m, NULL, "task coordinates", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyTypeObject ChainType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "hil.arm._cchain.Chain",
    .tp_doc = "Chain(joints, frames, m, r_ref_t, elbow_ref): a serial arm's p(q) and J(q), compiled.\n\n"
              "joints: per joint (kind 0-5 = RX RY RZ PX PY PZ, parent joint 0..j-1, q index, placement rotation "
              "(9, row by row), placement translation (3)); frames: (parent joint, rotation, translation) of the "
              "tool, and for m = 7 the shoulder, elbow and wrist.",
    .tp_basicsize = sizeof(Chain),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Chain_init,
    .tp_methods = Chain_methods,
    .tp_getset = Chain_getset,
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "hil.arm._cchain",
    "A serial arm's task coordinates and Jacobian in one compiled call (see hil.arm.kinematics).", -1, NULL,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__cchain(void)
{
    if (PyType_Ready(&ChainType) < 0)
        return NULL;
    if (math_hypot == NULL) {
        PyObject *math = PyImport_ImportModule("math");
        if (math == NULL)
            return NULL;
        math_hypot = PyObject_GetAttrString(math, "hypot");
        Py_DECREF(math);
        if (math_hypot == NULL)
            return NULL;
    }
    PyObject *mod = PyModule_Create(&module);
    if (mod == NULL)
        return NULL;
    static ChainCAPI api = {&ChainType, capi_size, capi_jacobian, capi_tool_position};
    if (PyModule_AddObjectRef(mod, "Chain", (PyObject *)&ChainType) < 0 || hil_capi_export(mod, HIL_CHAIN_CAPI, &api) < 0) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
