/* The one-measurement call of the cascade kernel as a CPython function (METH_FASTCALL).

   Through ctypes a call converts and checks six arguments and returns through a buffer: about 3 of the 4 us a
   measurement cost were that, not the networks. Called directly it costs a tenth of that. The kernel itself is
   included, so this module needs no other library at run time. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include "native_kernel.c"

/* one(model_address, mixture, result_type, range_m, rss_dbm, fppl_dbm) -> result_type (a 7-tuple subclass) */
static PyObject *oluc_py_one(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    double out7[7];
    const oluc_model *m;
    double r, s, f;
    long mixture;
    PyTypeObject *type;
    PyObject *res;
    int k;
    (void)self;
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "one() takes 6 arguments");
        return NULL;
    }
    m = (const oluc_model *)PyLong_AsVoidPtr(args[0]);
    mixture = PyLong_AsLong(args[1]);
    r = PyFloat_AsDouble(args[3]);
    s = PyFloat_AsDouble(args[4]);
    f = PyFloat_AsDouble(args[5]);
    if (PyErr_Occurred())
        return NULL;
    if (m == NULL || !PyType_Check(args[2]) || !PyType_IsSubtype((PyTypeObject *)args[2], &PyTuple_Type)) {
        PyErr_SetString(PyExc_TypeError, "one() needs a model address and a tuple type");
        return NULL;
    }
    oluc_one(m, r, s, f, (int)mixture, out7);
    type = (PyTypeObject *)args[2];
    /* what tuple.__new__ does for a subclass such as a namedtuple (no instance dict) */
    res = type == &PyTuple_Type ? PyTuple_New(7) : type->tp_alloc(type, 7);
    if (res == NULL)
        return NULL;
    for (k = 0; k < 7; ++k) {
        PyObject *v = PyFloat_FromDouble(out7[k]);
        if (v == NULL) {
            Py_DECREF(res);
            return NULL;
        }
        PyTuple_SET_ITEM(res, k, v);
    }
    return res;
}

static PyMethodDef oluc_py_methods[] = {
    {"one", (PyCFunction)(void (*)(void))oluc_py_one, METH_FASTCALL, "one measurement through the cascade"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef oluc_py_module = {PyModuleDef_HEAD_INIT, "oluc_native_one", NULL, -1,
                                              oluc_py_methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit_oluc_native_one(void) { return PyModule_Create(&oluc_py_module); }
