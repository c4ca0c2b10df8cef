/* The simulator's event loop (hil.sim.engine.Simulation.run), compiled: the same steps in the same
 * order as the Python loop it is beside (Simulation._loop_reference), with the nodes and the
 * acceptance filters still Python objects called through their methods, and the media too unless
 * they are plain compiled ones (their steps then called in C, hil/_ccapi.h). A node's steady state
 * (node.steady, hil.core.node.Node) is called first: its frame, timer and wakeup stand for on_frame,
 * on_timer and next_wakeup wherever they answer, without the node's Python method in between (the
 * Python loop calls the methods, which call it themselves), through the C functions its type offers
 * (SteadyCAPI, hil/_ccapi.h) where it offers them, else by the methods' names. An exact acceptance
 * filter (hil.sim.engine._Filter.exact) is read once into a bitmap of the 2048 standard identifiers
 * and kept while the route entry holds that filter object. What goes is the interpreter's
 * cost of the loop itself: at every event, the earliest of the media's frame ends and the nodes'
 * wake-ups, the delivery of a finished frame to each subscriber its filters pass, the due timers and
 * the hand-over of the frames the nodes send to their media. About a fifth of a run's time was that.
 *
 * loop(sim, media, routes, nodes, wake, filtered, t_stop, done, hook, done_by): sim.events counts the steps
 *   media: the Medium objects, in order; routes: per medium, its subscribers' entries
 *   [node index, node, filter or None, bus name] (read afresh at every frame: sim._refilter replaces
 *   a filter); wake: the nodes' next_wakeup() values; filtered: per node, whether it has filters
 *   (sim._refilter(i) is called after each frame handed to it, unless the node's steady state
 *   answered it); done_by: the index of a node whose next wake-up is inf whenever done() holds
 *   (done is asked only then, and the media drained), or -1 (asked whenever the media are drained).
 *   A medium of hil.core._cmedium whose steps are its own has them called in C (hil/_ccapi.h).
 *   sim.now and sim.events are set at every event, as the Python loop sets them (in sim._clock,
 *   a Clock, where it is one); sim.media maps a frame's channel to its medium. The
 *   caller hands copies of its node and route lists (a callback may change the originals); the
 *   nodes' and media's methods are looked up once a call. Times are floats (a node's int wake-up
 *   time is handed back as a float).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>
#include <math.h>

#include "../_ccapi.h"
#include "../_cmessage.h"

static MediumCAPI *medium_api; /* a plain medium's steps called in C (hil/core/_cmedium.c) */

static PyObject *s_steady, *s_steady_capi, *s_frame, *s_timer, *s_wakeup, *s_entries, *s_acceptance_filters, *s_given;
static PyObject *s_on_frame, *s_on_timer, *s_next_wakeup, *s_next_event, *s_finish, *s_try_start, *s_submit,
    *s_channel, *s_channels, *s_now, *s_media, *s_refilter, *s_exact, *s_passes, *s_is_extended_id,
    *s_arbitration_id, *s_idle, *s_queued, *s_events, *s_clock;

/* Clock: a simulation's now and events (Simulation.now and .events read and write it), which the
 * loop sets at every step without an attribute store on the Simulation */
typedef struct {
    PyObject_HEAD
    double now;
    long long events;
} Clock;

static PyMemberDef Clock_members[] = {
    {"now", T_DOUBLE, offsetof(Clock, now), 0, "the simulation's time"},
    {"events", T_LONGLONG, offsetof(Clock, events), 0, "the steps taken"},
    {NULL, 0, 0, 0, NULL},
};

static PyTypeObject ClockType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "hil.sim._cengine.Clock",
    .tp_basicsize = sizeof(Clock),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Clock(): a simulation's now and events, as the compiled loop keeps them.",
    .tp_new = PyType_GenericNew,
    .tp_members = Clock_members,
};

/* a route entry's filter as the loop last saw it: an exact filter's 11-bit identifiers as a bitmap */
typedef struct {
    PyObject *accept; /* the filter object (held: its address cannot be reused while cached), or NULL */
    int exact;        /* 1: bits holds accept.exact; 0: ask the filter */
    unsigned char bits[256];
} FilterCache;

typedef struct {
    Py_ssize_t n_nodes, n_media;
    FilterCache **filters; /* per medium: per entry of its route */
    Py_ssize_t *n_filters;
    PyObject **on_frame, **on_timer, **next_wakeup; /* bound methods, per node */
    PyObject **next_event, **finish, **try_start;    /* bound methods, per medium */
    PyObject **medium;                               /* per medium (borrowed from the caller's list) */
    char *plain;                                     /* per medium: its steps called in C (medium_api) */
    double *wake;
    char *filtered; /* per node: has acceptance filters */
    char *own;      /* per node: its three methods bound from its class (none replaced on the object) */
    PyTypeObject **steady_type; /* per node: its steady state's type last seen (held), and that type's */
    SteadyCAPI **steady_api;    /* C functions, or NULL (its methods called by name) */
    Py_ssize_t done_by; /* a node whose next wake-up is inf whenever done() holds, or -1 */
} Loop;

static void loop_free(Loop *L)
{
    for (Py_ssize_t i = 0; i < L->n_nodes; i++) {
        if (L->on_frame) Py_XDECREF(L->on_frame[i]);
        if (L->on_timer) Py_XDECREF(L->on_timer[i]);
        if (L->next_wakeup) Py_XDECREF(L->next_wakeup[i]);
        if (L->steady_type) Py_XDECREF(L->steady_type[i]);
    }
    for (Py_ssize_t k = 0; k < L->n_media; k++) {
        for (Py_ssize_t j = 0; L->filters && L->filters[k] && j < L->n_filters[k]; j++)
            Py_XDECREF(L->filters[k][j].accept);
        if (L->filters) PyMem_Free(L->filters[k]);
        if (L->next_event) Py_XDECREF(L->next_event[k]);
        if (L->finish) Py_XDECREF(L->finish[k]);
        if (L->try_start) Py_XDECREF(L->try_start[k]);
    }
    PyMem_Free(L->on_frame);
    PyMem_Free(L->on_timer);
    PyMem_Free(L->next_wakeup);
    PyMem_Free(L->next_event);
    PyMem_Free(L->finish);
    PyMem_Free(L->try_start);
    PyMem_Free(L->medium);
    PyMem_Free(L->plain);
    PyMem_Free(L->wake);
    PyMem_Free(L->filtered);
    PyMem_Free(L->own);
    PyMem_Free(L->filters);
    PyMem_Free(L->n_filters);
    PyMem_Free(L->steady_type);
    PyMem_Free(L->steady_api);
}

/* a float from a call's result (the result released); -1 with an exception */
static int as_double(PyObject *result, double *out)
{
    if (result == NULL)
        return -1;
    double v = PyFloat_AsDouble(result);
    Py_DECREF(result);
    if (v == -1.0 && PyErr_Occurred())
        return -1;
    *out = v;
    return 0;
}

/* node.steady, None for a node without one; NULL on error */
static PyObject *steady_of(PyObject *node)
{
    PyObject *steady = PyObject_GetAttr(node, s_steady);
    if (steady == NULL && PyErr_ExceptionMatches(PyExc_AttributeError)) {
        PyErr_Clear();
        steady = Py_NewRef(Py_None);
    }
    return steady;
}

/* the steady state's C functions (its type's _steady_capi, hil/_ccapi.h), or NULL where it has none
 * (then its methods are called by name); cached per node by the steady state's type (held: its
 * address cannot be reused by another while it is cached). -1 with an exception, else 0. */
static int steady_api_of(Loop *L, Py_ssize_t i, PyObject *steady, SteadyCAPI **api)
{
    PyTypeObject *type = Py_TYPE(steady);
    if (L->steady_type[i] == type) {
        *api = L->steady_api[i];
        return 0;
    }
    *api = NULL;
    PyObject *capsule = PyObject_GetAttr((PyObject *)type, s_steady_capi);
    if (capsule == NULL) {
        if (!PyErr_ExceptionMatches(PyExc_AttributeError))
            return -1;
        PyErr_Clear();
    } else {
        SteadyCAPI *found = PyCapsule_IsValid(capsule, HIL_STEADY_CAPI) ? PyCapsule_GetPointer(capsule, HIL_STEADY_CAPI)
                                                                       : NULL;
        Py_DECREF(capsule);
        if (found != NULL && found->type == type)
            *api = found;
    }
    Py_XSETREF(L->steady_type[i], (PyTypeObject *)Py_NewRef(type));
    L->steady_api[i] = *api;
    return 0;
}

/* node i's steady `frame` (args: now, frame) or `timer` (now), then the node's own method where that
 * answers None (node.steady: hil.core.node.Node); a new reference, NULL on error */
static PyObject *handle(Loop *L, Py_ssize_t i, PyObject *node, int timer, PyObject *method, PyObject *const *args,
                        Py_ssize_t nargs, int *by_steady, PyObject **answered)
{
    *by_steady = 0;
    *answered = NULL;
    PyObject *steady = L->own[i] ? steady_of(node) : Py_NewRef(Py_None);
    if (steady == NULL)
        return NULL;
    if (steady != Py_None) {
        SteadyCAPI *api;
        PyObject *out = NULL;
        if (steady_api_of(L, i, steady, &api) == 0) {
            PyObject *full[4] = {steady, node, args[0], nargs == 2 ? args[1] : NULL};
            if (api != NULL)
                out = (timer ? api->timer : api->frame)(steady, full + 1, nargs + 1);
            else
                out = PyObject_VectorcallMethod(timer ? s_timer : s_frame, full,
                                                (size_t)(nargs + 2) | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        }
        if (out != Py_None) {
            *by_steady = out != NULL;
            if (out != NULL)
                *answered = steady; /* (the reference handed over) */
            else
                Py_DECREF(steady);
            return out; /* the frames, or NULL on error */
        }
        Py_DECREF(steady);
        Py_DECREF(out);
    } else {
        Py_DECREF(steady);
    }
    return PyObject_Vectorcall(method, args, (size_t)nargs, NULL);
}

/* node i's next_wakeup() into *out, from node.steady's `wakeup` where it answers; `answered`: the
 * steady state that has just answered the node's frame or timer (a reference, taken), which is
 * node.steady still (hil.core.node.Node.steady), or NULL (node.steady read afresh) */
static int wakeup(Loop *L, Py_ssize_t i, PyObject *node, PyObject *method, double *out, PyObject *answered)
{
    PyObject *steady = answered != NULL ? answered : L->own[i] ? steady_of(node) : Py_NewRef(Py_None);
    if (steady == NULL)
        return -1;
    if (steady != Py_None) {
        SteadyCAPI *api;
        PyObject *w = NULL;
        if (steady_api_of(L, i, steady, &api) == 0) {
            PyObject *args[2] = {steady, node};
            w = api != NULL ? api->wakeup(steady, node)
                            : PyObject_VectorcallMethod(s_wakeup, args, 2 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        }
        Py_DECREF(steady);
        if (w == NULL)
            return -1;
        if (w != Py_None)
            return as_double(w, out);
        Py_DECREF(w);
    } else {
        Py_DECREF(steady);
    }
    return as_double(PyObject_CallNoArgs(method), out);
}

/* min as Python's min() takes it over floats: the first unless a later one is smaller */
static double min_of(const double *v, Py_ssize_t n)
{
    double m = v[0];
    for (Py_ssize_t k = 1; k < n; k++)
        if (v[k] < m)
            m = v[k];
    return m;
}

/* Simulation._submit: each frame to the medium of its channel (the sender's first bus if it names
 * none), stamped with that channel */
static int submit(Loop *L, PyObject *media_by_name, PyObject *node, PyObject *frames, PyObject *now)
{
    PyObject *it = PyObject_GetIter(frames);
    if (it == NULL)
        return -1;
    PyObject *frame;
    while ((frame = PyIter_Next(it)) != NULL) {
        PyObject *channel = frame_attr(frame, s_channel);
        int named = channel == NULL ? -1 : PyObject_IsTrue(channel);
        if (named == 0) {
            Py_DECREF(channel);
            PyObject *channels = PyObject_GetAttr(node, s_channels);
            channel = channels == NULL ? NULL : PySequence_GetItem(channels, 0);
            Py_XDECREF(channels);
        }
        PyObject *result = NULL;
        /* (a frame that names its channel keeps it: the Python loop's store of the same object) */
        if (named >= 0 && channel != NULL && (named == 1 || PyObject_SetAttr(frame, s_channel, channel) == 0)) {
            PyObject *medium = PyObject_GetItem(media_by_name, channel);
            int plain = 0;
            for (Py_ssize_t k = 0; medium != NULL && k < L->n_media; k++)
                if (L->medium[k] == medium)
                    plain = L->plain[k];
            if (plain) {
                result = medium_api->submit(medium, PyFloat_AS_DOUBLE(now), frame, node) < 0 ? NULL : Py_NewRef(Py_None);
                Py_DECREF(medium);
            } else if (medium != NULL) {
                PyObject *args[4] = {medium, now, frame, node};
                result = PyObject_VectorcallMethod(s_submit, args, 4 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
                Py_DECREF(medium);
            }
        }
        Py_XDECREF(channel);
        Py_DECREF(frame);
        if (result == NULL) {
            Py_DECREF(it);
            return -1;
        }
        Py_DECREF(result);
    }
    Py_DECREF(it);
    return PyErr_Occurred() ? -1 : 0;
}

/* `out` of a node's handler: submitted if it holds anything; -1 with an exception */
static int hand_over(Loop *L, PyObject *media_by_name, PyObject *node, PyObject *out, PyObject *now)
{
    if (out == NULL)
        return -1;
    int any = PyObject_IsTrue(out);
    int rc = any < 0 ? -1 : (any ? submit(L, media_by_name, node, out, now) : 0);
    Py_DECREF(out);
    return rc;
}

/* whether `accept` (an engine _Filter, or None) passes the frame whose exact-filter key is fid */
static int passes(PyObject *accept, PyObject *frame, PyObject *fid)
{
    if (accept == Py_None)
        return 1;
    PyObject *exact = PyObject_GetAttr(accept, s_exact);
    if (exact == NULL)
        return -1;
    int ok;
    if (exact != Py_None) {
        ok = PySet_Contains(exact, fid);
    } else {
        PyObject *args[2] = {accept, frame};
        PyObject *r = PyObject_VectorcallMethod(s_passes, args, 2 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        ok = r == NULL ? -1 : PyObject_IsTrue(r);
        Py_XDECREF(r);
    }
    Py_DECREF(exact);
    return ok;
}

/* passes(), with an exact filter's identifiers read once into a bitmap (the filter's `exact` is
 * fixed when it is made: hil.sim.engine._Filter) */
static int passes_cached(FilterCache *c, PyObject *accept, PyObject *frame, PyObject *fid, long id)
{
    if (accept == Py_None)
        return 1;
    if (c->accept != accept) {
        Py_XSETREF(c->accept, Py_NewRef(accept));
        c->exact = 0;
        PyObject *exact = PyObject_GetAttr(accept, s_exact);
        if (exact == NULL)
            return -1;
        if (PyFrozenSet_CheckExact(exact)) {
            memset(c->bits, 0, sizeof c->bits);
            int all = 1;
            PyObject *it = PyObject_GetIter(exact), *key;
            while (all && it != NULL && (key = PyIter_Next(it)) != NULL) {
                long v = PyLong_CheckExact(key) ? PyLong_AsLong(key) : -1;
                Py_DECREF(key);
                if (v == -1 && PyErr_Occurred())
                    PyErr_Clear();
                if (v < 0 || v > 0x7FF)
                    all = 0;
                else
                    c->bits[v >> 3] |= (unsigned char)(1u << (v & 7));
            }
            Py_XDECREF(it);
            if (PyErr_Occurred()) {
                Py_DECREF(exact);
                return -1;
            }
            c->exact = all;
        }
        Py_DECREF(exact);
    }
    if (c->exact) /* (an extended frame's key is -1: in no exact filter) */
        return id >= 0 && id <= 0x7FF && (c->bits[id >> 3] >> (id & 7)) & 1;
    return passes(accept, frame, fid);
}

/* _refilter's first question, asked here: whether node i gives, on each of its buses, the very list
 * its filter there was made from (then _refilter changes nothing); 1, 0 (ask _refilter), -1 */
static int same_filters(PyObject *sim, PyObject *node, Py_ssize_t i)
{
    PyObject *all = PyObject_GetAttr(sim, s_entries);
    if (all == NULL)
        return -1;
    int same = PyList_Check(all) && i < PyList_GET_SIZE(all) && PyList_Check(PyList_GET_ITEM(all, i));
    PyObject *entries = same ? Py_NewRef(PyList_GET_ITEM(all, i)) : NULL;
    Py_DECREF(all);
    for (Py_ssize_t k = 0; same == 1 && k < PyList_GET_SIZE(entries); k++) {
        PyObject *entry = PyList_GET_ITEM(entries, k);
        if (!PyList_Check(entry) || PyList_GET_SIZE(entry) < 4 || PyList_GET_ITEM(entry, 2) == Py_None) {
            same = 0;
            break;
        }
        PyObject *accept = Py_NewRef(PyList_GET_ITEM(entry, 2)), *bus = Py_NewRef(PyList_GET_ITEM(entry, 3));
        PyObject *args[2] = {node, bus};
        PyObject *filters = PyObject_VectorcallMethod(s_acceptance_filters, args, 2 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        PyObject *given = filters == NULL ? NULL : PyObject_GetAttr(accept, s_given);
        Py_DECREF(accept);
        Py_DECREF(bus);
        same = given == NULL ? -1 : filters == given;
        Py_XDECREF(filters);
        Py_XDECREF(given);
    }
    Py_XDECREF(entries);
    return same;
}

/* the medium's finished frame (if any) to every subscriber but its sender that its filters pass */
static int deliver(Loop *L, Py_ssize_t medium, PyObject *sim, PyObject *media_by_name, PyObject *route, PyObject *frame,
                   PyObject *sender, PyObject *hook, PyObject *tobj, int *changed)
{
    if (hook != Py_None) {
        PyObject *args[2] = {frame, sender};
        PyObject *r = PyObject_Vectorcall(hook, args, 2, NULL);
        if (r == NULL)
            return -1;
        Py_DECREF(r);
    }
    PyObject *ext = frame_attr(frame, s_is_extended_id);
    int is_ext = ext == NULL ? -1 : PyObject_IsTrue(ext);
    Py_XDECREF(ext);
    if (is_ext < 0)
        return -1;
    PyObject *fid = is_ext ? PyLong_FromLong(-1) : frame_attr(frame, s_arbitration_id);
    if (fid == NULL)
        return -1;
    long id = PyLong_Check(fid) ? PyLong_AsLong(fid) : -1;
    if (id == -1 && PyErr_Occurred())
        PyErr_Clear(); /* (out of a long's range: in no exact filter) */
    int rc = 0;
    Py_ssize_t n = PyList_GET_SIZE(route);
    for (Py_ssize_t k = 0; k < n && rc == 0; k++) {
        PyObject *entry = PyList_GET_ITEM(route, k);
        if (!PyList_Check(entry) || PyList_GET_SIZE(entry) < 3) {
            PyErr_SetString(PyExc_TypeError, "route entry: [index, node, filter, bus]");
            rc = -1;
            break;
        }
        Py_ssize_t i = PyLong_AsSsize_t(PyList_GET_ITEM(entry, 0));
        if (i == -1 && PyErr_Occurred()) {
            rc = -1;
            break;
        }
        if (i < 0 || i >= L->n_nodes) {
            PyErr_SetString(PyExc_IndexError, "route entry: node index");
            rc = -1;
            break;
        }
        PyObject *node = PyList_GET_ITEM(entry, 1);
        if (node == sender)
            continue;
        Py_INCREF(node);
        PyObject *accept = Py_NewRef(PyList_GET_ITEM(entry, 2));
        int ok = k < L->n_filters[medium] ? passes_cached(&L->filters[medium][k], accept, frame, fid, id)
                                           : passes(accept, frame, fid);
        Py_DECREF(accept);
        if (ok > 0) {
            PyObject *args[2] = {tobj, frame};
            int by_steady;
            PyObject *answered;
            rc = hand_over(L, media_by_name, node, handle(L, i, node, 0, L->on_frame[i], args, 2, &by_steady, &answered),
                           tobj);
            if (rc == 0)
                rc = wakeup(L, i, node, L->next_wakeup[i], &L->wake[i], answered);
            else
                Py_XDECREF(answered);
            *changed = 1;
            /* its filters may have changed: sim._refilter(i) (not after its steady state's frame, which
             * leaves them: hil.core.node.Node.steady) */
            if (rc == 0 && L->filtered[i] && !by_steady) {
                int same = same_filters(sim, node, i);
                PyObject *index = same ? NULL : PyLong_FromSsize_t(i);
                PyObject *args2[2] = {sim, index};
                PyObject *r = same ? NULL : index == NULL ? NULL
                    : PyObject_VectorcallMethod(s_refilter, args2, 2 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
                Py_XDECREF(index);
                if (same < 0 || (!same && r == NULL))
                    rc = -1;
                Py_XDECREF(r);
            }
        } else if (ok < 0) {
            rc = -1;
        }
        Py_DECREF(node);
    }
    Py_DECREF(fid);
    return rc;
}

/* every medium idle with nothing queued, and done(): asked only then (it is a predicate, and the
 * media are cheaper to ask: most steps have a frame on a bus) */
static int finished(Loop *L, PyObject *done, PyObject *media)
{
    if (done == Py_None)
        return 0;
    for (Py_ssize_t k = 0; k < L->n_media; k++) {
        PyObject *m = PyList_GET_ITEM(media, k);
        if (L->plain[k]) {
            if (!medium_api->drained(m))
                return 0;
            continue;
        }
        PyObject *idle = PyObject_GetAttr(m, s_idle);
        int ok = idle == NULL ? -1 : PyObject_IsTrue(idle);
        Py_XDECREF(idle);
        if (ok <= 0)
            return ok;
        PyObject *queued = PyObject_GetAttr(m, s_queued);
        if (queued == NULL)
            return -1;
        PyObject *zero = PyLong_FromLong(0);
        ok = zero == NULL ? -1 : PyObject_RichCompareBool(queued, zero, Py_EQ);
        Py_XDECREF(zero);
        Py_DECREF(queued);
        if (ok <= 0)
            return ok;
    }
    if (L->done_by >= 0 && L->wake[L->done_by] != INFINITY)
        return 0; /* (done_by's contract: done() holds only while its next wake-up is inf) */
    PyObject *r = PyObject_CallNoArgs(done);
    int d = r == NULL ? -1 : PyObject_IsTrue(r);
    Py_XDECREF(r);
    return d;
}

static PyObject *engine_loop(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    if (nargs != 10) {
        PyErr_SetString(PyExc_TypeError, "loop(sim, media, routes, nodes, wake, filtered, t_stop, done, hook, done_by)");
        return NULL;
    }
    PyObject *sim = args[0], *media = args[1], *routes = args[2], *nodes = args[3], *wake_in = args[4];
    PyObject *filtered = args[5], *done = args[7], *hook = args[8];
    double t_stop = PyFloat_AsDouble(args[6]);
    if (t_stop == -1.0 && PyErr_Occurred())
        return NULL;
    Py_ssize_t done_by = PyLong_AsSsize_t(args[9]);
    if (done_by == -1 && PyErr_Occurred())
        return NULL;
    if (!PyList_Check(media) || !PyList_Check(routes) || !PyList_Check(nodes) || !PyList_Check(wake_in)
        || !PyList_Check(filtered) || PyList_GET_SIZE(routes) != PyList_GET_SIZE(media)
        || PyList_GET_SIZE(wake_in) != PyList_GET_SIZE(nodes) || PyList_GET_SIZE(filtered) != PyList_GET_SIZE(nodes)) {
        PyErr_SetString(PyExc_TypeError,
                        "loop: media, routes (one per medium), nodes, wake and filtered (one per node) as lists");
        return NULL;
    }
    for (Py_ssize_t k = 0; k < PyList_GET_SIZE(routes); k++)
        if (!PyList_Check(PyList_GET_ITEM(routes, k))) {
            PyErr_SetString(PyExc_TypeError, "loop: each route a list");
            return NULL;
        }
    PyObject *media_by_name = PyObject_GetAttr(sim, s_media);
    if (media_by_name == NULL)
        return NULL;
    Loop L = {0};
    L.n_nodes = PyList_GET_SIZE(nodes);
    L.done_by = done_by >= 0 && done_by < L.n_nodes ? done_by : -1;
    L.n_media = PyList_GET_SIZE(media);
    size_t nn = (size_t)(L.n_nodes ? L.n_nodes : 1), nm = (size_t)(L.n_media ? L.n_media : 1);
    L.on_frame = PyMem_Calloc(nn, sizeof(PyObject *));
    L.on_timer = PyMem_Calloc(nn, sizeof(PyObject *));
    L.next_wakeup = PyMem_Calloc(nn, sizeof(PyObject *));
    L.next_event = PyMem_Calloc(nm, sizeof(PyObject *));
    L.finish = PyMem_Calloc(nm, sizeof(PyObject *));
    L.try_start = PyMem_Calloc(nm, sizeof(PyObject *));
    L.medium = PyMem_Calloc(nm, sizeof(PyObject *));
    L.plain = PyMem_Calloc(nm, 1);
    L.wake = PyMem_Calloc(nn, sizeof(double));
    L.filtered = PyMem_Calloc(nn, 1);
    L.own = PyMem_Calloc(nn, 1);
    L.steady_type = PyMem_Calloc(nn, sizeof(PyTypeObject *));
    L.steady_api = PyMem_Calloc(nn, sizeof(SteadyCAPI *));
    L.filters = PyMem_Calloc(nm, sizeof(FilterCache *));
    L.n_filters = PyMem_Calloc(nm, sizeof(Py_ssize_t));
    for (Py_ssize_t k = 0; L.filters && L.n_filters && k < L.n_media; k++) {
        Py_ssize_t n = PyList_GET_SIZE(PyList_GET_ITEM(routes, k));
        if ((L.filters[k] = PyMem_Calloc((size_t)(n ? n : 1), sizeof(FilterCache))) != NULL)
            L.n_filters[k] = n;
    }
    double *t_media = PyMem_Calloc(nm, sizeof(double));
    long long events = 0, events0 = 0;
    int rc = 0;
    /* sim._clock, where now and events are kept (else they are set as sim's attributes) */
    PyObject *clock_obj = PyObject_GetAttr(sim, s_clock);
    if (clock_obj == NULL && PyErr_ExceptionMatches(PyExc_AttributeError))
        PyErr_Clear();
    Clock *clock = clock_obj != NULL && Py_IS_TYPE(clock_obj, &ClockType) ? (Clock *)clock_obj : NULL;
    if (clock != NULL) {
        events0 = clock->events;
    } else {
        PyObject *before = PyObject_GetAttr(sim, s_events); /* the steps counted by earlier calls */
        events0 = before == NULL ? -1 : PyLong_AsLongLong(before);
        Py_XDECREF(before);
    }
    if (events0 == -1 && PyErr_Occurred())
        rc = -1;
    PyObject *tobj = NULL;
    if (rc == 0 && (!L.on_frame || !L.on_timer || !L.next_wakeup || !L.next_event || !L.finish || !L.try_start
                    || !L.medium || !L.plain || !L.wake || !L.filtered || !L.own || !L.steady_type || !L.steady_api
                    || !L.filters || !L.n_filters || !t_media)) {
        PyErr_NoMemory();
        rc = -1;
    }
    for (Py_ssize_t i = 0; rc == 0 && i < L.n_nodes; i++) {
        PyObject *node = PyList_GET_ITEM(nodes, i);
        if (!(L.on_frame[i] = PyObject_GetAttr(node, s_on_frame)) || !(L.on_timer[i] = PyObject_GetAttr(node, s_on_timer))
            || !(L.next_wakeup[i] = PyObject_GetAttr(node, s_next_wakeup))
            || as_double(Py_NewRef(PyList_GET_ITEM(wake_in, i)), &L.wake[i]) < 0)
            rc = -1;
        int f = rc ? 0 : PyObject_IsTrue(PyList_GET_ITEM(filtered, i));
        if (f < 0)
            rc = -1;
        L.filtered[i] = (char)(f > 0);
        /* a method replaced on the object is called, not the steady state (which stands for the class's) */
        PyObject *bound[3] = {L.on_frame[i], L.on_timer[i], L.next_wakeup[i]};
        L.own[i] = 1;
        for (int b = 0; rc == 0 && b < 3; b++)
            if (!PyMethod_Check(bound[b]) || PyMethod_GET_SELF(bound[b]) != node)
                L.own[i] = 0;
    }
    for (Py_ssize_t k = 0; rc == 0 && k < L.n_media; k++) {
        PyObject *m = PyList_GET_ITEM(media, k);
        L.medium[k] = m;
        if (!(L.next_event[k] = PyObject_GetAttr(m, s_next_event)) || !(L.finish[k] = PyObject_GetAttr(m, s_finish))
            || !(L.try_start[k] = PyObject_GetAttr(m, s_try_start)))
            rc = -1;
        int plain = rc ? 0 : medium_api->plain(m);
        if (plain < 0)
            rc = -1;
        L.plain[k] = (char)(plain > 0);
    }
    double t_node = L.n_nodes ? min_of(L.wake, L.n_nodes) : INFINITY;
    while (rc == 0) {
        for (Py_ssize_t k = 0; k < L.n_media && rc == 0; k++) {
            if (L.plain[k])
                t_media[k] = medium_api->next_event(L.medium[k]);
            else
                rc = as_double(PyObject_CallNoArgs(L.next_event[k]), &t_media[k]);
        }
        if (rc)
            break;
        double t_bus = L.n_media ? min_of(t_media, L.n_media) : INFINITY;
        double t = t_bus < t_node ? t_bus : t_node;
        if (t == INFINITY || t > t_stop) {
            if (t_stop != INFINITY && clock != NULL) {
                clock->now = t_stop;
            } else if (t_stop != INFINITY) {
                PyObject *stop = PyFloat_FromDouble(t_stop);
                rc = stop == NULL ? -1 : PyObject_SetAttr(sim, s_now, stop);
                Py_XDECREF(stop);
            }
            break;
        }
        int fin = finished(&L, done, media);
        if (fin != 0) {
            rc = fin < 0 ? -1 : 0;
            break;
        }
        Py_XDECREF(tobj);
        tobj = PyFloat_FromDouble(t);
        events++;
        if (clock != NULL && tobj != NULL) {
            clock->now = t;
            clock->events = events0 + events;
        } else {
            if (tobj == NULL || PyObject_SetAttr(sim, s_now, tobj) < 0) {
                rc = -1;
                break;
            }
            PyObject *count = PyLong_FromLongLong(events0 + events);
            if (count == NULL || PyObject_SetAttr(sim, s_events, count) < 0) {
                Py_XDECREF(count);
                rc = -1;
                break;
            }
            Py_DECREF(count);
        }
        if (tobj == NULL) {
            rc = -1;
            break;
        }
        int changed = 0;
        if (t_bus <= t) {
            for (Py_ssize_t k = 0; k < L.n_media && rc == 0; k++) {
                PyObject *frame = NULL, *sender = NULL;
                if (L.plain[k]) {
                    int got = medium_api->finish(L.medium[k], t, &frame, &sender);
                    if (got < 0)
                        rc = -1;
                } else {
                    PyObject *delivered = PyObject_CallOneArg(L.finish[k], tobj);
                    if (delivered == NULL) {
                        rc = -1;
                    } else if (delivered != Py_None) {
                        if (!PyTuple_Check(delivered) || PyTuple_GET_SIZE(delivered) != 2) {
                            PyErr_SetString(PyExc_TypeError, "Medium.finish: expected (frame, sender) or None");
                            rc = -1;
                        } else {
                            frame = Py_NewRef(PyTuple_GET_ITEM(delivered, 0));
                            sender = Py_NewRef(PyTuple_GET_ITEM(delivered, 1));
                        }
                    }
                    Py_XDECREF(delivered);
                }
                if (frame != NULL)
                    rc = deliver(&L, k, sim, media_by_name, PyList_GET_ITEM(routes, k), frame, sender, hook, tobj,
                                 &changed);
                Py_XDECREF(frame);
                Py_XDECREF(sender);
            }
        }
        if (rc == 0 && t_node <= t) {
            for (Py_ssize_t i = 0; i < L.n_nodes && rc == 0; i++) {
                if (L.wake[i] <= t) {
                    PyObject *node = PyList_GET_ITEM(nodes, i);
                    Py_INCREF(node);
                    int by_steady;
                    PyObject *answered;
                    rc = hand_over(&L, media_by_name, node,
                                   handle(&L, i, node, 1, L.on_timer[i], &tobj, 1, &by_steady, &answered), tobj);
                    if (rc == 0)
                        rc = wakeup(&L, i, node, L.next_wakeup[i], &L.wake[i], answered);
                    else
                        Py_XDECREF(answered);
                    Py_DECREF(node);
                }
            }
            changed = 1;
        }
        if (rc)
            break;
        if (changed)
            t_node = min_of(L.wake, L.n_nodes);
        for (Py_ssize_t k = 0; k < L.n_media && rc == 0; k++) {
            if (L.plain[k]) {
                rc = medium_api->try_start(L.medium[k], t) < 0 ? -1 : 0;
                continue;
            }
            PyObject *r = PyObject_CallOneArg(L.try_start[k], tobj);
            if (r == NULL)
                rc = -1;
            Py_XDECREF(r);
        }
    }
    Py_XDECREF(tobj);
    Py_XDECREF(clock_obj);
    PyMem_Free(t_media);
    loop_free(&L);
    Py_DECREF(media_by_name);
    if (rc)
        return NULL;
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"loop", (PyCFunction)(void (*)(void))engine_loop, METH_FASTCALL,
     "loop(sim, media, routes, nodes, wake, filtered, t_stop, done, hook, done_by): Simulation.run's loop"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_cengine", NULL, -1, methods};

PyMODINIT_FUNC PyInit__cengine(void)
{
    struct { PyObject **slot; const char *name; } names[] = {
        {&s_steady, "steady"}, {&s_steady_capi, "_steady_capi"}, {&s_frame, "frame"}, {&s_timer, "timer"}, {&s_wakeup, "wakeup"},
        {&s_entries, "_entries"}, {&s_acceptance_filters, "acceptance_filters"}, {&s_given, "given"},
        {&s_on_frame, "on_frame"}, {&s_on_timer, "on_timer"}, {&s_next_wakeup, "next_wakeup"},
        {&s_next_event, "next_event"}, {&s_finish, "finish"}, {&s_try_start, "try_start"}, {&s_submit, "submit"},
        {&s_channel, "channel"}, {&s_channels, "channels"}, {&s_now, "now"}, {&s_media, "media"},
        {&s_refilter, "_refilter"}, {&s_exact, "exact"}, {&s_passes, "passes"},
        {&s_is_extended_id, "is_extended_id"}, {&s_arbitration_id, "arbitration_id"}, {&s_idle, "idle"},
        {&s_queued, "queued"}, {&s_events, "events"}, {&s_clock, "_clock"},
    };
    for (size_t k = 0; k < sizeof(names) / sizeof(names[0]); k++)
        if ((*names[k].slot = PyUnicode_InternFromString(names[k].name)) == NULL)
            return NULL;
    if ((medium_api = hil_capi_import(HIL_MEDIUM_CAPI)) == NULL || PyType_Ready(&ClockType) < 0)
        return NULL;
    if (message_fields_init() < 0)
        return NULL;
    PyObject *m = PyModule_Create(&module_def);
    if (m != NULL && PyModule_AddObjectRef(m, "Clock", (PyObject *)&ClockType) < 0)
        Py_CLEAR(m);
    return m;
}
