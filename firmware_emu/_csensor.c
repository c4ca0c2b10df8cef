/* The F/T sensor's sample (firmware_emu.sensor.SensorNode.measure and SensorCodec.force), compiled:
 * the sensor's whole steady state is one force frame per millisecond, and in a simulated run that
 * was about a seventh of the time.
 *
 * Sampler(terms, chain, q, surface, noise, normal, layout, fallback, count, slots, clamps, counter_slot)
 *   terms: the plant's compiled Terms (hil/core/_cplant.c); chain: the arm's compiled Chain
 *   (hil/arm/_cchain.c); q: a float64 array of the joints' count (scratch); surface: (height, step,
 *   omega, stiffness, profile, bump_start, bump_end), profile 0 steps, 1 bump; noise: N (standard
 *   deviation); normal: the sensor's rng.standard_normal (called only if noise > 0); layout: the
 *   force message's compiled Layout (hil/core/_ccodec.c) with `count` signals, and fallback its
 *   FastMessage's encode_values (called with the values where the layout leaves them to cantools); slots: the signal
 *   index of Fx, Fy, Fz; clamps: their (min, max); counter_slot: the counter's signal index.
 * sample(t, counter) -> the frame's data bytes, or None before every joint has published its motion
 *   or where the surface's sine is asked for a non-finite angle (the Python path answers then, or
 *   raises as it does; nothing was drawn from the noise generator).
 * force(t) -> the force sample's value alone (what SensorNode.measure gives), or None.
 *
 * Each step is the Python expression's, in its order: the tool height from the chain, the surface
 * height z0 + step * round-half-away(sin(omega t)) (or the bump), stiffness * penetration if it is
 * positive, plus noise * normal(); each force clamped as min(max(v, lo), hi) is.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

#include "../hil/_ccapi.h"
#include "../hil/_cmessage.h"
#include "../hil/_cnode.h"

static CodecCAPI *codec_api; /* the compiled layout's encode (hil/_ccapi.h) */
static PlantCAPI *plant_api; /* the positions and the tool position called in C (hil/_ccapi.h) */
static ChainCAPI *chain_api;

#define MAX_SIGNALS 64
#define MAX_JOINTS 32 /* hil/arm/_cchain.c's */

static PyObject *s_positions, *s_tool_position, *s_encode_values;
static PyObject *s_next_sample, *s_next_heartbeat, *s_counter, *s_t_first, *s_stats, *s_tx;

typedef struct {
    PyObject_HEAD
    PyObject *terms, *chain, *q, *normal, *layout, *fallback;
    PyObject *frame_id, *channel, *message_type; /* bind(): the force frame's; NULL before */
    double rate;
    double height, step, omega, stiffness, bump_start, bump_end, noise;
    int profile, count, counter_slot, slots[3];
    double lo[3], hi[3];
    MessageLayout message; /* how message_type's frames are made */
} Sampler;

static int Sampler_traverse(Sampler *self, visitproc visit, void *arg)
{
    Py_VISIT(self->terms);
    Py_VISIT(self->chain);
    Py_VISIT(self->q);
    Py_VISIT(self->normal);
    Py_VISIT(self->layout);
    Py_VISIT(self->fallback);
    Py_VISIT(self->message_type);
    return 0;
}

static int Sampler_clear(Sampler *self)
{
    Py_CLEAR(self->terms);
    Py_CLEAR(self->chain);
    Py_CLEAR(self->q);
    Py_CLEAR(self->normal);
    Py_CLEAR(self->layout);
    Py_CLEAR(self->fallback);
    Py_CLEAR(self->frame_id);
    Py_CLEAR(self->channel);
    Py_CLEAR(self->message_type);
    return 0;
}

static void Sampler_dealloc(Sampler *self)
{
    PyObject_GC_UnTrack(self);
    Sampler_clear(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int Sampler_init(Sampler *self, PyObject *args, PyObject *kwds)
{
    static char *kwlist[] = {"terms", "chain", "q", "surface", "noise", "normal", "layout", "fallback", "count", "slots",
                             "clamps", "counter_slot", NULL};
    PyObject *terms, *chain, *q, *normal, *layout, *fallback;
    int profile, count, counter_slot, slots[3];
    double height, step, omega, stiffness, bump_start, bump_end, noise, lo[3], hi[3];
    Sampler_clear(self);
    self->count = 0;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "OOO(ddddidd)dOOOi(iii)((dd)(dd)(dd))i", kwlist, &terms,
                                     &chain, &q, &height, &step, &omega, &stiffness, &profile, &bump_start,
                                     &bump_end, &noise, &normal, &layout, &fallback, &count, &slots[0], &slots[1], &slots[2], &lo[0],
                                     &hi[0], &lo[1], &hi[1], &lo[2], &hi[2], &counter_slot))
        return -1;
    if (profile != 0 && profile != 1) {
        PyErr_SetString(PyExc_ValueError, "surface profile: 0 (steps) or 1 (bump)");
        return -1;
    }
    if (count < 1 || count > MAX_SIGNALS || counter_slot < 0 || counter_slot >= count) {
        PyErr_Format(PyExc_ValueError, "count: 1 to %d signals, counter_slot among them", MAX_SIGNALS);
        return -1;
    }
    for (int k = 0; k < 3; k++) {
        if (slots[k] < 0 || slots[k] >= count || slots[k] == counter_slot) {
            PyErr_SetString(PyExc_ValueError, "slots: three signal indices, none the counter's");
            return -1;
        }
        self->slots[k] = slots[k];
        self->lo[k] = lo[k];
        self->hi[k] = hi[k];
    }
    if (!PyCallable_Check(normal) || !PyCallable_Check(fallback)) {
        PyErr_SetString(PyExc_TypeError, "normal, fallback: callables");
        return -1;
    }
    self->terms = Py_NewRef(terms);
    self->chain = Py_NewRef(chain);
    self->q = Py_NewRef(q);
    self->normal = Py_NewRef(normal);
    self->layout = Py_NewRef(layout);
    self->fallback = Py_NewRef(fallback);
    self->height = height;
    self->step = step;
    self->omega = omega;
    self->stiffness = stiffness;
    self->profile = profile;
    self->bump_start = bump_start;
    self->bump_end = bump_end;
    self->noise = noise;
    self->counter_slot = counter_slot;
    self->count = count;
    return 0;
}

/* world.Surface.z */
static double surface_z(const Sampler *s, double t)
{
    if (s->step == 0.0)
        return s->height;
    if (s->profile == 1)
        return s->height + ((s->bump_start <= t && t < s->bump_end) ? s->step : 0.0);
    double x = sin(s->omega * t);
    double r = x >= 0 ? floor(x + 0.5) : -floor(-x + 0.5); /* round_half_away */
    return s->height + s->step * r;
}

/* SensorNode.measure at t into *force: 1, or 0 before every joint has published its motion (nothing
 * drawn), or -1 with an exception */
static int measure(Sampler *self, PyObject *t_obj, double t, double *force)
{
    if (self->step != 0.0 && self->profile == 0 && !isfinite(self->omega * t))
        return 0; /* math.sin refuses it (ValueError): the Python path raises that, nothing drawn */
    double tool_z;
    int n = 0, nc = 0, m = 0;
    if (Py_IS_TYPE(self->terms, plant_api->terms_type) && Py_IS_TYPE(self->chain, chain_api->chain_type)) {
        n = plant_api->count(self->terms);
        chain_api->size(self->chain, &nc, &m);
    }
    if (n > 0 && n == nc && n <= MAX_JOINTS) { /* the compiled plant and chain, called in C */
        double q[MAX_JOINTS], p[3];
        if (!plant_api->positions(self->terms, t, q))
            return 0;
        chain_api->tool_position(self->chain, q, p);
        tool_z = p[2];
    } else { /* through their Python methods (which raise where these do not fit) */
        PyObject *pargs[3] = {self->terms, t_obj, self->q};
        PyObject *known = PyObject_VectorcallMethod(s_positions, pargs, 3 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        if (known == NULL)
            return -1;
        int ok = PyObject_IsTrue(known);
        Py_DECREF(known);
        if (ok <= 0)
            return ok;
        PyObject *cargs[2] = {self->chain, self->q};
        PyObject *p = PyObject_VectorcallMethod(s_tool_position, cargs, 2 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        if (p == NULL)
            return -1;
        PyObject *z_obj = PySequence_GetItem(p, 2);
        Py_DECREF(p);
        if (z_obj == NULL)
            return -1;
        tool_z = PyFloat_AsDouble(z_obj);
        Py_DECREF(z_obj);
        if (tool_z == -1.0 && PyErr_Occurred())
            return -1;
    }
    double penetration = surface_z(self, t) - tool_z;
    double f = penetration > 0 ? self->stiffness * penetration : 0.0;
    if (self->noise > 0) {
        PyObject *r = PyObject_CallNoArgs(self->normal);
        if (r == NULL)
            return -1;
        double g = PyFloat_AsDouble(r);
        Py_DECREF(r);
        if (g == -1.0 && PyErr_Occurred())
            return -1;
        f += self->noise * g;
    }
    *force = f;
    return 1;
}

static int ready(Sampler *self, PyObject *t_obj, double *t)
{
    if (self->count == 0) {
        PyErr_SetString(PyExc_RuntimeError, "Sampler is not initialised");
        return -1;
    }
    *t = PyFloat_AsDouble(t_obj);
    return *t == -1.0 && PyErr_Occurred() ? -1 : 0;
}

/* force(t) -> what SensorNode.measure(t) gives, or None (as sample) */
static PyObject *Sampler_force(Sampler *self, PyObject *t_obj)
{
    double t, force;
    if (ready(self, t_obj, &t) < 0)
        return NULL;
    int ok = measure(self, t_obj, t, &force);
    return ok < 0 ? NULL : ok == 0 ? Py_NewRef(Py_None) : PyFloat_FromDouble(force);
}

static PyObject *Sampler_sample(Sampler *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "sample(t, counter)");
        return NULL;
    }
    double t, force;
    if (ready(self, args[0], &t) < 0)
        return NULL;
    long counter = PyLong_AsLong(args[1]);
    if (counter == -1 && PyErr_Occurred())
        return NULL;
    int ok = measure(self, args[0], t, &force);
    if (ok <= 0)
        return ok < 0 ? NULL : Py_NewRef(Py_None);
    double values[3] = {0.0, 0.0, force};
    PyObject *ordered = PyList_New(self->count);
    if (ordered == NULL)
        return NULL;
    for (int k = 0; k < self->count; k++) {
        PyObject *zero = PyLong_FromLong(0);
        if (zero == NULL) {
            Py_DECREF(ordered);
            return NULL;
        }
        PyList_SET_ITEM(ordered, k, zero);
    }
    for (int k = 0; k < 3; k++) {
        double v = values[k];
        v = self->lo[k] > v ? self->lo[k] : v; /* max(v, lo) */
        v = self->hi[k] < v ? self->hi[k] : v; /* min(., hi) */
        PyObject *f = PyFloat_FromDouble(v);
        if (f == NULL) {
            Py_DECREF(ordered);
            return NULL;
        }
        Py_SETREF(PyList_GET_ITEM(ordered, self->slots[k]), f);
    }
    PyObject *c = PyLong_FromLong(counter & 0xFF);
    if (c == NULL) {
        Py_DECREF(ordered);
        return NULL;
    }
    Py_SETREF(PyList_GET_ITEM(ordered, self->counter_slot), c);
    PyObject *eargs[2] = {self->layout, ordered};
    PyObject *data = Py_IS_TYPE(self->layout, codec_api->layout_type) /* (the compiled layout's, without the call) */
        ? codec_api->encode_values(self->layout, &PyList_GET_ITEM(ordered, 0), PyList_GET_SIZE(ordered))
        : PyObject_VectorcallMethod(s_encode_values, eargs, 2 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
    if (data == Py_None) { /* a value the layout leaves to cantools */
        Py_DECREF(data);
        data = PyObject_CallOneArg(self->fallback, ordered);
    }
    Py_DECREF(ordered);
    return data;
}


static PyObject *Sampler_bind(Sampler *self, PyObject *args)
{
    PyObject *frame_id, *channel, *message_type;
    double rate;
    if (!PyArg_ParseTuple(args, "O!OOd", &PyLong_Type, &frame_id, &channel, &message_type, &rate))
        return NULL;
    Py_INCREF(frame_id);
    Py_INCREF(channel);
    Py_INCREF(message_type);
    Py_XSETREF(self->frame_id, frame_id);
    Py_XSETREF(self->channel, channel);
    Py_XSETREF(self->message_type, message_type);
    self->rate = rate;
    if (message_layout(message_type, &self->message) < 0)
        return NULL;
    Py_RETURN_NONE;
}

/* SensorNode.on_timer when a sample is due and the heartbeat is not: the force frame, the counter
 * and the next sample time (t_first + counter / rate); None (nothing changed, nothing drawn) for
 * anything else, or where `sample` leaves the frame to Python */
static PyObject *Sampler_step(Sampler *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "step(node, now)");
        return NULL;
    }
    PyObject *node = args[0], *now = args[1];
    if (self->message_type == NULL || !PyFloat_CheckExact(now))
        Py_RETURN_NONE;
    PyObject *d = PyObject_GenericGetDict(node, NULL);
    if (d == NULL)
        return NULL;
    PyObject *out = NULL;
    double next_sample = 0.0, next_heartbeat = 0.0;
    int a = dict_number(d, s_next_sample, &next_sample), b = dict_number(d, s_next_heartbeat, &next_heartbeat);
    PyObject *counter = PyDict_GetItemWithError(d, s_counter), *t_first = PyDict_GetItemWithError(d, s_t_first);
    PyObject *stats = PyDict_GetItemWithError(d, s_stats);
    if (a < 0 || b < 0 || PyErr_Occurred())
        goto end;
    double t = PyFloat_AS_DOUBLE(now);
    if (!a || !b || counter == NULL || t_first == NULL || stats == NULL || !PyLong_CheckExact(counter)
        || !PyFloat_CheckExact(t_first) || !(t >= next_sample) || t >= next_heartbeat) {
        out = Py_NewRef(Py_None);
        goto end;
    }
    long k = PyLong_AsLong(counter);
    if (k == -1 && PyErr_Occurred()) {
        PyErr_Clear();
        out = Py_NewRef(Py_None);
        goto end;
    }
    Py_INCREF(counter);
    PyObject *sargs[2] = {now, counter};
    PyObject *data = Sampler_sample(self, sargs, 2);
    Py_DECREF(counter);
    if (data == NULL)
        goto end;
    if (data == Py_None) {
        out = data;
        goto end;
    }
    PyObject *frame = new_message(&self->message, self->message_type, self->frame_id, data, Py_False, self->channel);
    Py_DECREF(data);
    if (frame == NULL)
        goto end;
    out = PyList_New(1);
    if (out == NULL) {
        Py_DECREF(frame);
        goto end;
    }
    PyList_SET_ITEM(out, 0, frame);
    /* self.counter += 1; self.next_sample = self.t_first + self.counter / self.config.rate */
    PyObject *next = PyLong_FromLong(k + 1);
    PyObject *when = PyFloat_FromDouble(PyFloat_AS_DOUBLE(t_first) + (double)(k + 1) / self->rate);
    int bad = next == NULL || when == NULL || PyDict_SetItem(d, s_counter, next) < 0
              || PyDict_SetItem(d, s_next_sample, when) < 0 || attr_add(stats, s_tx, 1) < 0;
    Py_XDECREF(next);
    Py_XDECREF(when);
    if (bad)
        Py_CLEAR(out);
end:
    Py_DECREF(d);
    return out;
}

/* wakeup(node) -> SensorNode.next_wakeup(): min(next_sample, next_heartbeat), or None where one is
 * not a number */
static PyObject *Sampler_wakeup(Sampler *self, PyObject *node)
{
    (void)self;
    PyObject *d = PyObject_GenericGetDict(node, NULL);
    if (d == NULL)
        return NULL;
    PyObject *keys[] = {s_next_sample, s_next_heartbeat};
    PyObject *out = dict_min(d, keys, 2, NULL);
    if (out == NULL && !PyErr_Occurred())
        out = Py_NewRef(Py_None);
    Py_DECREF(d);
    return out;
}

/* frame(node, now, frame): None (on_frame counts it) */
static PyObject *Sampler_frame(Sampler *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    (void)args;
    (void)nargs;
    Py_RETURN_NONE;
}

static PyMethodDef Sampler_methods[] = {
    {"timer", (PyCFunction)(void (*)(void))Sampler_step, METH_FASTCALL,
     "timer(node, now): `step`, by the name a runtime calls (hil.core.node.Node.steady)"},
    {"wakeup", (PyCFunction)Sampler_wakeup, METH_O, "wakeup(node) -> node.next_wakeup(), or None"},
    {"frame", (PyCFunction)(void (*)(void))Sampler_frame, METH_FASTCALL, "frame(node, now, frame) -> None"},
    {"sample", (PyCFunction)(void (*)(void))Sampler_sample, METH_FASTCALL,
     "sample(t, counter) -> the force frame's data, or None for the Python path"},
    {"force", (PyCFunction)Sampler_force, METH_O, "force(t) -> the measured force (N), or None (as sample)"},
    {"bind", (PyCFunction)Sampler_bind, METH_VARARGS,
     "bind(frame_id, channel, message_type, rate): what step needs to make the force frame"},
    {"step", (PyCFunction)(void (*)(void))Sampler_step, METH_FASTCALL,
     "step(node, now) -> on_timer's frames when only a sample is due, or None for the Python path"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject SamplerType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "firmware_emu._csensor.Sampler",
    .tp_basicsize = sizeof(Sampler),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_doc = "The F/T sensor's force frame at a time (firmware_emu.sensor)",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Sampler_init,
    .tp_dealloc = (destructor)Sampler_dealloc,
    .tp_traverse = (traverseproc)Sampler_traverse,
    .tp_clear = (inquiry)Sampler_clear,
    .tp_methods = Sampler_methods,
};

static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_csensor", NULL, -1, NULL};

PyMODINIT_FUNC PyInit__csensor(void)
{
    if ((s_positions = PyUnicode_InternFromString("positions")) == NULL
        || (s_tool_position = PyUnicode_InternFromString("tool_position")) == NULL
        || (s_encode_values = PyUnicode_InternFromString("encode_values")) == NULL
        || (s_next_sample = PyUnicode_InternFromString("next_sample")) == NULL
        || (s_next_heartbeat = PyUnicode_InternFromString("next_heartbeat")) == NULL
        || (s_counter = PyUnicode_InternFromString("counter")) == NULL
        || (s_t_first = PyUnicode_InternFromString("t_first")) == NULL
        || (s_stats = PyUnicode_InternFromString("stats")) == NULL
        || (s_tx = PyUnicode_InternFromString("tx")) == NULL)
        return NULL;
    static SteadyCAPI steady_capi = {
        NULL, (PyObject * (*)(PyObject *, PyObject *const *, Py_ssize_t)) Sampler_frame,
        (PyObject * (*)(PyObject *, PyObject *const *, Py_ssize_t)) Sampler_step, (PyObject * (*)(PyObject *, PyObject *)) Sampler_wakeup};
    if (PyType_Ready(&SamplerType) < 0 || steady_capi_attach(&SamplerType, &steady_capi) < 0)
        return NULL;
    if ((plant_api = hil_capi_import(HIL_PLANT_CAPI)) == NULL || (chain_api = hil_capi_import(HIL_CHAIN_CAPI)) == NULL
        || (codec_api = hil_capi_import(HIL_CODEC_CAPI)) == NULL)
        return NULL;
    PyObject *m = PyModule_Create(&module_def);
    if (m == NULL)
        return NULL;
    if (PyModule_AddObjectRef(m, "Sampler", (PyObject *)&SamplerType) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
