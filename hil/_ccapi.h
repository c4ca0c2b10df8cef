/* The C functions that one compiled module offers another, each behind a capsule (the CPython way:
 * PyCapsule_Import at the user's module init). The simulator's loop calls the medium's steps
 * (hil/core/_cmedium.c) through one; the master's compiled slot (master/_cmaster.c) calls
 * the joints' positions (hil/core/_cplant.c), the task Jacobian and the tool position
 * (hil/arm/_cchain.c) and the control law and scheme E's choice (master/_claw.c) through them, on
 * C arrays, without a Python call or a numpy array in between; the bus process's loop adds its
 * timing errors to the compiled histogram (hil/results/_chist.c). Each function is the one the
 * module's Python method runs, so both give the same numbers. */
#ifndef HIL_CCAPI_H
#define HIL_CCAPI_H

#include <Python.h>
#include <string.h>

/* hil.core._cmedium.CAPI: the medium's steps as the simulator's loop (hil/sim/_cengine.c) takes
 * them, for a medium whose methods neither its class nor the object replaces (`plain`) */
typedef struct {
    PyTypeObject *medium_type;
    int (*plain)(PyObject *medium); /* 1, 0 (call its Python methods), -1 with an exception */
    double (*next_event)(PyObject *medium); /* next_event() */
    int (*drained)(PyObject *medium);       /* idle and queued == 0 */
    /* finish(now): 1 with the frame and its sender (new references), 0 (none), -1 with an exception */
    int (*finish)(PyObject *medium, double now, PyObject **frame, PyObject **sender);
    int (*try_start)(PyObject *medium, double now); /* try_start(now): 1 started, 0, -1 */
    int (*submit)(PyObject *medium, double now, PyObject *frame, PyObject *sender); /* 0, -1 */
} MediumCAPI;
#define HIL_MEDIUM_CAPI "hil.core._cmedium.CAPI"

/* hil.core._ccodec.CAPI: a Layout's decode into C arrays, the values Layout.decode puts in its dict */
typedef struct {
    PyTypeObject *layout_type;
    int (*length)(PyObject *layout); /* data bytes */
    /* the index of the signal `name` whose value decode's dict holds (the last of that name), or -1 */
    int (*index_of)(PyObject *layout, PyObject *name);
    /* each signal k of data (length bytes): is_int[k] 1 with raw[k] (decode's int), or 0 with
     * value[k] (its float); value[k] is also the int as a double (PyLong_AsDouble's rounding) */
    void (*decode)(PyObject *layout, const unsigned char *data, long long *raw, double *value, int *is_int);
    /* Layout.encode({names[j]: values[j] for j < n}, strict) without the dict (of a name given twice,
     * the last): the data (bytes), or Py_None where the layout leaves the values to cantools; NULL
     * with an exception */
    PyObject *(*encode)(PyObject *layout, PyObject *const *names, PyObject *const *values, int n, int strict);
    PyObject *(*encode_values)(PyObject *layout, PyObject *const *values, Py_ssize_t n); /* encode_values(values[:n]) */
} CodecCAPI;
#define HIL_CODEC_CAPI "hil.core._ccodec.CAPI"

/* layout.encode({names[j]: values[j] for j < n}, strict) as the nodes' compiled paths call it: the
 * compiled layout's C function where layout is one, else its `encode` method (`encode_name`, an
 * interned "encode") with the dict. The data (bytes), Py_None where it is not bytes (the layout
 * leaves the values to cantools: the Python path), NULL with an exception. */
static inline PyObject *layout_encode(const CodecCAPI *api, PyObject *layout, PyObject *encode_name,
                                      PyObject *const *names, PyObject *const *values, int n, int strict)
{
    PyObject *data = NULL;
    if (Py_IS_TYPE(layout, api->layout_type)) {
        data = api->encode(layout, names, values, n, strict);
    } else {
        PyObject *dict = PyDict_New();
        for (int j = 0; dict != NULL && j < n; j++)
            if (PyDict_SetItem(dict, names[j], values[j]) < 0)
                Py_CLEAR(dict);
        if (dict == NULL)
            return NULL;
        PyObject *call[] = {layout, dict, strict ? Py_True : Py_False};
        data = PyObject_VectorcallMethod(encode_name, call, 3 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        Py_DECREF(dict);
    }
    if (data != NULL && !PyBytes_Check(data)) {
        Py_DECREF(data);
        Py_RETURN_NONE;
    }
    return data;
}

/* hil.core._cplant.CAPI */
typedef struct {
    PyTypeObject *terms_type;
    /* the n joints' positions at t into out: 1, 0 (a joint has published nothing: nothing written) */
    int (*positions)(PyObject *terms, double t, double *out);
    int (*count)(PyObject *terms); /* n, 0 if not initialised */
} PlantCAPI;
#define HIL_PLANT_CAPI "hil.core._cplant.CAPI"

/* hil.arm._cchain.CAPI */
typedef struct {
    PyTypeObject *chain_type;
    void (*size)(PyObject *chain, int *n, int *m); /* 0, 0 if not initialised */
    /* p(q) (m) and J(q) (m x n, row-major) from q (n): 0, or -1 with an exception */
    int (*jacobian)(PyObject *chain, const double *q, double *p, double *jac);
    void (*tool_position)(PyObject *chain, const double *q, double *out); /* the tool's origin (3) */
} ChainCAPI;
#define HIL_CHAIN_CAPI "hil.arm._cchain.CAPI"

/* master._claw.CAPI */
typedef struct {
    PyTypeObject *law_type;
    int (*size)(PyObject *law); /* n, 0 if not initialised */
    /* the command u (n) from p and J (n x n) at t: 0 with |p_d - p| in *last_error, or -1 with an exception */
    int (*command)(PyObject *law, double t, const double *p, const double *jac, double force, double integral,
                   double *u, double *last_error);
    /* scheme E's joint: argmax_k |u_k - u_old_k| |column k of W J| (w NULL: W = I) */
    Py_ssize_t (*choose)(Py_ssize_t n, Py_ssize_t m, const double *u, const double *jac, const double *u_old,
                         const double *w);
} LawCAPI;
#define HIL_LAW_CAPI "master._claw.CAPI"

/* hil.results._chist.CAPI: the histogram of durations (hil.results.percentiles.Histogram) */
typedef struct {
    PyTypeObject *histogram_type;
    int (*plain)(PyObject *histogram); /* 1: its add is the compiled one; 0 (call add), -1 with an exception */
    void (*add)(PyObject *histogram, double seconds);
} HistogramCAPI;
#define HIL_HISTOGRAM_CAPI "hil.results._chist.CAPI"

/* A steady state's frame path on a frame's fields (a record of the emulated bus, hil.live.wire)
 * instead of a can.Message: what a runtime that reads records calls (hil/live/_cintake.c), without
 * making a message per frame. A steady state's type offers it as its `_record_capi` attribute, a
 * capsule named HIL_STEADY_RECORD_CAPI; `frame` answers as steady.frame(node, now, message) would
 * for the message the fields make with `channel` (a list of the frames to send, or Py_None having
 * changed nothing: the runtime hands the node the message), NULL with an exception. */
typedef struct {
    unsigned long ident;
    int extended, remote, error;
    int dlc; /* 0..8, data's first dlc bytes */
    const unsigned char *data;
} RecordFrame;

typedef struct {
    PyObject *(*frame)(PyObject *steady, PyObject *node, PyObject *now, PyObject *channel, const RecordFrame *record);
} SteadyRecordCAPI;
#define HIL_STEADY_RECORD_CAPI "hil.steady_record"

/* A steady state's three calls (hil.core.node.Node.steady) as C functions: what the simulator's loop
 * (hil/sim/_cengine.c) calls instead of looking `frame`, `timer` and `wakeup` up by name on the object
 * at every event. A steady state's type offers it as its `_steady_capi` attribute, a capsule named
 * HIL_STEADY_CAPI, for objects of exactly `type` (the steady types are not subclassable, and their
 * objects have no attributes of their own: the methods cannot be replaced). Each function is the
 * type's method itself (METH_FASTCALL and METH_O), so both calls give the same answer. */
typedef struct {
    PyTypeObject *type;
    PyObject *(*frame)(PyObject *steady, PyObject *const *args, Py_ssize_t nargs); /* (node, now, frame) */
    PyObject *(*timer)(PyObject *steady, PyObject *const *args, Py_ssize_t nargs); /* (node, now) */
    PyObject *(*wakeup)(PyObject *steady, PyObject *node);                          /* a float, or None */
} SteadyCAPI;
#define HIL_STEADY_CAPI "hil.steady"

/* type.<attribute> = a capsule of api named `name` (at the module's init, after PyType_Ready); 0, or -1 */
static inline int hil_type_capi_attach(PyTypeObject *type, const char *attribute, const char *name, void *api)
{
    PyObject *capsule = PyCapsule_New(api, name, NULL);
    if (capsule == NULL)
        return -1;
    int rc = PyDict_SetItemString(type->tp_dict, attribute, capsule);
    Py_DECREF(capsule);
    if (rc == 0)
        PyType_Modified(type);
    return rc;
}

/* type._record_capi = a capsule of api (at the module's init, after PyType_Ready); 0, or -1 */
static inline int steady_record_capi_attach(PyTypeObject *type, SteadyRecordCAPI *api)
{
    return hil_type_capi_attach(type, "_record_capi", HIL_STEADY_RECORD_CAPI, api);
}

/* type._steady_capi = a capsule of api (api->type: type); 0, or -1 */
static inline int steady_capi_attach(PyTypeObject *type, SteadyCAPI *api)
{
    api->type = type;
    return hil_type_capi_attach(type, "_steady_capi", HIL_STEADY_CAPI, api);
}

/* the capsule's API (name: "package.module.CAPI"), or NULL with an exception. The module is
 * imported by its dotted name: PyCapsule_Import imports only the first component and looks the rest
 * up as attributes, which fails for a submodule not imported yet (CPython gh-76595). */
static inline void *hil_capi_import(const char *name)
{
    const char *dot = strrchr(name, '.');
    if (dot == NULL) {
        PyErr_Format(PyExc_ImportError, "%s: not a module's capsule", name);
        return NULL;
    }
    PyObject *module_name = PyUnicode_FromStringAndSize(name, dot - name);
    PyObject *module = module_name == NULL ? NULL : PyImport_Import(module_name);
    Py_XDECREF(module_name);
    PyObject *capsule = module == NULL ? NULL : PyObject_GetAttrString(module, dot + 1);
    Py_XDECREF(module);
    void *api = capsule == NULL ? NULL : PyCapsule_GetPointer(capsule, name);
    Py_XDECREF(capsule);
    return api;
}

/* mod.CAPI = a capsule of api; 0, or -1 with an exception */
static inline int hil_capi_export(PyObject *mod, const char *name, void *api)
{
    PyObject *capsule = PyCapsule_New(api, name, NULL);
    if (capsule == NULL)
        return -1;
    int rc = PyModule_AddObjectRef(mod, "CAPI", capsule);
    Py_DECREF(capsule);
    return rc;
}

#endif
