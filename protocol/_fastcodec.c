/* Compiled fast path of protocol.codec for message layouts it has already checked.
 *
 * protocol/codec.py checks an array table (names, dtypes, shapes, offsets) once and remembers it. For a
 * remembered table this module does the per-message work that numpy would otherwise do in several passes:
 * copying the arrays into a frame and the value checks of protocol.schemas.value_plan (finite floats,
 * ranges, per-byte bounds), in one pass each. It only ever answers "yes, here it is" or "no" (None /
 * False): every "no" sends the message through the pure-Python checks, which give the exact reason. So
 * this module decides nothing that the Python code would decide differently; without it (no compiler at
 * install time, or NAVISTAR_PURE_PYTHON_CODEC=1) the codec is the same, only slower.
 *
 * It reads network data through the buffer protocol only, with every offset checked against the buffer's
 * length; it never writes to a buffer it did not allocate.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

enum { T_F4, T_F8, T_I1, T_U1, T_I4, T_I8, T_COUNT };
static const Py_ssize_t ITEMSIZE[T_COUNT] = {4, 8, 1, 1, 4, 8};

typedef struct {
    int type;
    Py_ssize_t offset, count;  /* in the data section; values */
    int finite;
    int has_low, has_high;     /* integer types: bounds as whole numbers; always_fails: a bound no value meets */
    double low, high;
    long long ilow, ihigh;
    int always_fails;
    unsigned char *mask;       /* T_U1 only: a bound per byte, count bytes (or NULL) */
} Check;

typedef struct {
    PyObject *name;
    PyArray_Descr *descr;
    int ndim;
    npy_intp shape[8];
    Py_ssize_t offset, nbytes, pad;
} Slot;

/* One meta field of the message type (protocol.schemas.Field): what Field.validate accepts, exactly. */
enum { K_INT, K_FLOAT, K_STR, K_DICT, K_BOOL };
enum { C_NONE, C_ID, C_CALL };

typedef struct {
    PyObject *name;
    int kind, required, check;
    PyObject *min, *max, *callable;  /* min, max: None or a number, compared as Python compares */
} MetaField;

typedef struct {
    PyObject_HEAD
    MetaField *fields;
    Py_ssize_t nfields;
    PyObject *field_names;  /* a dict: name -> None */
    Check *checks;
    Py_ssize_t nchecks;
    Slot *slots;
    Py_ssize_t nslots;
    Py_ssize_t end;         /* decoding: the data section holds at least this many bytes (the arrays' ends) */
    Py_ssize_t data_len;    /* encoding: the data section's bytes (the arrays and the padding after each) */
    Py_ssize_t max_bytes;   /* decoding: the message type's size limit */
    int packed;             /* the arrays follow each other, each padded to 8 bytes: a layout to encode */
    PyObject *head, *tail;  /* the header before and after the meta JSON (bytes) */
    unsigned int version;
} Layout;

/* ------------------------------------------------------------------------------------------ value checks */

#define LOAD(T, p, i) ({ T v_; memcpy(&v_, (p) + (i) * sizeof(T), sizeof(T)); v_; })

/* Wider vector units where the CPU has them (one copy of the loop per target, picked at load time). */
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define VECTORISED __attribute__((target_clones("avx2", "default")))
#else
#define VECTORISED
#endif

VECTORISED static int all_finite4(const unsigned char *p, Py_ssize_t count) {
    int32_t top = 0;  /* the largest magnitude's bits: a float is finite iff they are below the exponent's */
    for (Py_ssize_t i = 0; i < count; i++) {
        int32_t bits = (int32_t)(LOAD(uint32_t, p, i) & 0x7fffffffu);
        top = bits > top ? bits : top;
    }
    return top < 0x7f800000;
}

static int check_floats4(const unsigned char *p, const Check *c) {
    uint32_t bad = 0;
    if (c->finite && !all_finite4(p, c->count)) return 0;
    if (c->has_low)
        for (Py_ssize_t i = 0; i < c->count; i++) bad |= LOAD(float, p, i) < c->low;
    if (c->has_high)
        for (Py_ssize_t i = 0; i < c->count; i++) bad |= LOAD(float, p, i) > c->high;
    return !bad;
}

static int check_floats8(const unsigned char *p, const Check *c) {
    uint64_t bad = 0;
    if (c->finite)
        for (Py_ssize_t i = 0; i < c->count; i++)
            bad |= (LOAD(uint64_t, p, i) & 0x7ff0000000000000ull) == 0x7ff0000000000000ull;
    if (c->has_low)
        for (Py_ssize_t i = 0; i < c->count; i++) bad |= LOAD(double, p, i) < c->low;
    if (c->has_high)
        for (Py_ssize_t i = 0; i < c->count; i++) bad |= LOAD(double, p, i) > c->high;
    return !bad;
}

#define CHECK_INTS(NAME, T)                                                                          \
    static int NAME(const unsigned char *p, const Check *c) {                                         \
        unsigned bad = 0;                                                                             \
        if (c->has_low) {                                                                             \
            long long low = c->ilow;                                                                  \
            for (Py_ssize_t i = 0; i < c->count; i++) bad |= (long long)LOAD(T, p, i) < low;          \
        }                                                                                             \
        if (c->has_high) {                                                                            \
            long long high = c->ihigh;                                                                \
            for (Py_ssize_t i = 0; i < c->count; i++) bad |= (long long)LOAD(T, p, i) > high;         \
        }                                                                                             \
        return !bad;                                                                                  \
    }
CHECK_INTS(check_i1, int8_t)
CHECK_INTS(check_u1, uint8_t)
CHECK_INTS(check_i4, int32_t)
CHECK_INTS(check_i8, int64_t)

VECTORISED static int check_mask(const unsigned char *p, const Check *c) {
    unsigned bad = 0;
    for (Py_ssize_t i = 0; i < c->count; i++) bad |= p[i] > c->mask[i];
    return !bad;
}

/* Every check passes on the data section that starts at data[base]; False also if one would read past len. */
static int checks_pass(const Layout *self, const unsigned char *data, Py_ssize_t len, Py_ssize_t base) {
    for (Py_ssize_t k = 0; k < self->nchecks; k++) {
        const Check *c = &self->checks[k];
        if (base < 0 || c->offset > len - base || c->count * ITEMSIZE[c->type] > len - base - c->offset)
            return 0;
        if (c->always_fails) return 0;
        const unsigned char *p = data + base + c->offset;
        int ok;
        if (c->mask) ok = check_mask(p, c);
        else switch (c->type) {
            case T_F4: ok = check_floats4(p, c); break;
            case T_F8: ok = check_floats8(p, c); break;
            case T_I1: ok = check_i1(p, c); break;
            case T_U1: ok = check_u1(p, c); break;
            case T_I4: ok = check_i4(p, c); break;
            default: ok = check_i8(p, c); break;
        }
        if (!ok) return 0;
    }
    return 1;
}

/* ----------------------------------------------------------------------------------------- meta checks */

static int is_id(PyObject *s) {  /* protocol.schemas.ID_PATTERN: 1-64 characters of A-Z a-z 0-9 _ . - */
    Py_ssize_t n = PyUnicode_GET_LENGTH(s);
    if (n < 1 || n > 64) return 0;
    int kind = PyUnicode_KIND(s);
    const void *data = PyUnicode_DATA(s);
    for (Py_ssize_t i = 0; i < n; i++) {
        Py_UCS4 c = PyUnicode_READ(kind, data, i);
        if (!((c >= 'A' && c <= 'Z') || (c >= 'a' && c <= 'z') || (c >= '0' && c <= '9') || c == '_' || c == '.'
              || c == '-'))
            return 0;
    }
    return 1;
}

/* 1: Python's comparison says true; 0: false, or it raised (then the Python checks decide) */
static int compare(PyObject *a, PyObject *b, int op) {
    int result = PyObject_RichCompareBool(a, b, op);
    if (result < 0) {
        PyErr_Clear();
        return 1;
    }
    return result;
}

static int field_ok(const MetaField *f, PyObject *v) {
    switch (f->kind) {
        case K_INT:
            if (!PyLong_Check(v) || PyBool_Check(v)) return 0;
            break;
        case K_FLOAT:
            if (PyFloat_Check(v)) {
                if (!isfinite(PyFloat_AS_DOUBLE(v))) return 0;
            } else if (PyLong_CheckExact(v)) {  /* (an int subclass may define its own __float__: Python decides) */
                double x = PyLong_AsDouble(v);
                if (x == -1.0 && PyErr_Occurred()) {  /* beyond a float64: not finite */
                    PyErr_Clear();
                    return 0;
                }
            } else {
                return 0;
            }
            break;
        case K_STR:
            if (!PyUnicode_Check(v) || PyUnicode_GET_LENGTH(v) > 4096) return 0;
            break;
        case K_DICT:
            if (!PyDict_Check(v)) return 0;
            break;
        default:
            if (!PyBool_Check(v)) return 0;
    }
    if ((f->kind == K_INT || f->kind == K_FLOAT)
        && ((f->min != Py_None && compare(v, f->min, Py_LT)) || (f->max != Py_None && compare(v, f->max, Py_GT))))
        return 0;
    if (f->check == C_ID) return is_id(v);
    if (f->check == C_CALL) {
        PyObject *result = PyObject_CallOneArg(f->callable, v);
        int ok = result ? PyObject_IsTrue(result) : 0;
        Py_XDECREF(result);
        if (ok < 0 || PyErr_Occurred()) {
            PyErr_Clear();
            return 0;
        }
        return ok;
    }
    return 1;
}

/* meta passes the message type's meta checks (protocol.schemas.meta_ok): no unknown field, every required one */
static int meta_ok(const Layout *self, PyObject *meta) {
    Py_ssize_t pos = 0;
    PyObject *key, *value;
    while (PyDict_Next(meta, &pos, &key, &value)) {
        int known = PyDict_Contains(self->field_names, key);
        if (known != 1) {
            if (known < 0) PyErr_Clear();
            return 0;
        }
    }
    for (Py_ssize_t k = 0; k < self->nfields; k++) {
        const MetaField *f = &self->fields[k];
        value = PyDict_GetItemWithError(meta, f->name);
        if (!value) {
            if (PyErr_Occurred()) {
                PyErr_Clear();
                return 0;
            }
            if (f->required) return 0;
            continue;
        }
        if (!field_ok(f, value)) return 0;
    }
    return 1;
}

static int parse_field(PyObject *item, MetaField *f) {
    PyObject *name, *callable;
    if (!PyArg_ParseTuple(item, "UiiOOiO", &name, &f->kind, &f->required, &f->min, &f->max, &f->check, &callable))
        return -1;
    if (f->kind < K_INT || f->kind > K_BOOL || f->check < C_NONE || f->check > C_CALL
        || (f->check == C_CALL && !PyCallable_Check(callable)) || (f->check == C_ID && f->kind != K_STR)) {
        PyErr_SetString(PyExc_ValueError, "field: bad kind or check");
        return -1;
    }
    Py_INCREF(name);
    f->name = name;
    Py_INCREF(f->min);
    Py_INCREF(f->max);
    Py_INCREF(callable);
    f->callable = callable;
    return 0;
}

/* --------------------------------------------------------------------------------------- construction */

/* A bound of an integer check as a whole number: low -> ceil(low), high -> floor(high), within int64.
 * numpy compares the int64 values with the float bound exactly; so do these, for every bound. */
static void integer_bound(double bound, int is_low, int *has, long long *value, int *always_fails) {
    const double two63 = 9223372036854775808.0;
    double whole = is_low ? ceil(bound) : floor(bound);
    if (isnan(bound) || (is_low ? whole <= -two63 : whole >= two63)) {
        *has = 0;  /* every int64 meets it (a NaN bound: numpy's comparison is false, so nothing fails) */
    } else if (is_low ? whole >= two63 : whole < -two63) {
        *always_fails = 1;  /* no int64 meets it */
    } else {
        *value = (long long)whole;  /* in [-2**63, 2**63): exact */
    }
}

static int parse_check(PyObject *item, Check *c) {
    PyObject *low, *high;
    int type, finite;
    if (!PyArg_ParseTuple(item, "innpOO", &type, &c->offset, &c->count, &finite, &low, &high)) return -1;
    if (type < 0 || type >= T_COUNT || c->offset < 0 || c->count < 0 || c->offset > PY_SSIZE_T_MAX / 4
        || c->count > PY_SSIZE_T_MAX / 32) {
        PyErr_SetString(PyExc_ValueError, "check: bad type, offset or count");
        return -1;
    }
    c->type = type;
    c->finite = finite && (type == T_F4 || type == T_F8);
    if (low != Py_None) {
        double v = PyFloat_AsDouble(low);
        if (v == -1.0 && PyErr_Occurred()) return -1;
        c->has_low = 1;
        c->low = v;
        if (type != T_F4 && type != T_F8) integer_bound(v, 1, &c->has_low, &c->ilow, &c->always_fails);
    }
    if (PyBytes_Check(high)) {  /* a bound per byte */
        if (type != T_U1 || PyBytes_GET_SIZE(high) != c->count || c->has_low) {
            PyErr_SetString(PyExc_ValueError, "check: a per-byte bound needs uint8 values, one byte each");
            return -1;
        }
        c->mask = PyMem_Malloc(c->count ? c->count : 1);
        if (!c->mask) { PyErr_NoMemory(); return -1; }
        memcpy(c->mask, PyBytes_AS_STRING(high), c->count);
    } else if (high != Py_None) {
        double v = PyFloat_AsDouble(high);
        if (v == -1.0 && PyErr_Occurred()) return -1;
        c->has_high = 1;
        c->high = v;
        if (type != T_F4 && type != T_F8) integer_bound(v, 0, &c->has_high, &c->ihigh, &c->always_fails);
    }
    return 0;
}

static int parse_slot(PyObject *item, Slot *s) {
    PyObject *name, *dtype, *shape;
    if (!PyArg_ParseTuple(item, "UOO!n", &name, &dtype, &PyTuple_Type, &shape, &s->offset)) return -1;
    Py_ssize_t ndim = PyTuple_GET_SIZE(shape);
    if (ndim > 8 || s->offset < 0) {
        PyErr_SetString(PyExc_ValueError, "slot: more than 8 dimensions, or a negative offset");
        return -1;
    }
    if (!PyArray_DescrConverter(dtype, &s->descr)) return -1;
    s->ndim = (int)ndim;
    s->nbytes = PyDataType_ELSIZE(s->descr);
    for (Py_ssize_t d = 0; d < ndim; d++) {
        s->shape[d] = PyLong_AsSsize_t(PyTuple_GET_ITEM(shape, d));
        if (s->shape[d] < 0) {
            if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "slot: negative dimension");
            return -1;
        }
        if (s->shape[d] && s->nbytes > PY_SSIZE_T_MAX / 4 / s->shape[d]) {
            PyErr_SetString(PyExc_OverflowError, "slot: array too large");
            return -1;
        }
        s->nbytes *= s->shape[d];
    }
    if (s->offset > PY_SSIZE_T_MAX / 4 - s->nbytes) {
        PyErr_SetString(PyExc_OverflowError, "slot: offset too large");
        return -1;
    }
    s->pad = (-s->nbytes) & 7;
    Py_INCREF(name);
    s->name = name;
    return 0;
}

static void Layout_dealloc(Layout *self) {
    for (Py_ssize_t k = 0; k < self->nfields; k++) {
        Py_XDECREF(self->fields[k].name);
        Py_XDECREF(self->fields[k].min);
        Py_XDECREF(self->fields[k].max);
        Py_XDECREF(self->fields[k].callable);
    }
    PyMem_Free(self->fields);
    Py_XDECREF(self->field_names);
    for (Py_ssize_t k = 0; k < self->nchecks; k++) PyMem_Free(self->checks[k].mask);
    PyMem_Free(self->checks);
    for (Py_ssize_t k = 0; k < self->nslots; k++) {
        Py_XDECREF(self->slots[k].name);
        Py_XDECREF(self->slots[k].descr);
    }
    PyMem_Free(self->slots);
    Py_XDECREF(self->head);
    Py_XDECREF(self->tail);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int Layout_init(Layout *self, PyObject *args, PyObject *kwds) {
    static char *keywords[] = {"fields", "checks", "slots", "head", "tail", "max_bytes", "version", NULL};
    PyObject *fields, *checks, *slots, *head, *tail;
    unsigned int version;
    if (self->fields || self->checks || self->slots) {
        PyErr_SetString(PyExc_TypeError, "a Layout is initialised once");
        return -1;
    }
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "O!O!O!SSnI", keywords, &PyTuple_Type, &fields, &PyTuple_Type,
                                     &checks, &PyTuple_Type, &slots, &head, &tail, &self->max_bytes, &version))
        return -1;
    Py_ssize_t nfields = PyTuple_GET_SIZE(fields);
    self->fields = PyMem_Calloc(nfields ? nfields : 1, sizeof(MetaField));
    self->field_names = PyDict_New();
    if (!self->fields || !self->field_names) {
        PyErr_NoMemory();
        return -1;
    }
    for (; self->nfields < nfields; self->nfields++) {
        if (parse_field(PyTuple_GET_ITEM(fields, self->nfields), &self->fields[self->nfields]) < 0) return -1;
        if (PyDict_SetItem(self->field_names, self->fields[self->nfields].name, Py_None) < 0) {
            self->nfields++;
            return -1;
        }
    }
    if (version > 0xFFFF) {
        PyErr_SetString(PyExc_ValueError, "version must fit in 16 bits");
        return -1;
    }
    Py_ssize_t nchecks = PyTuple_GET_SIZE(checks), nslots = PyTuple_GET_SIZE(slots);
    self->checks = PyMem_Calloc(nchecks ? nchecks : 1, sizeof(Check));
    self->slots = PyMem_Calloc(nslots ? nslots : 1, sizeof(Slot));
    if (!self->checks || !self->slots) {
        PyErr_NoMemory();
        return -1;
    }
    for (; self->nchecks < nchecks; self->nchecks++)
        if (parse_check(PyTuple_GET_ITEM(checks, self->nchecks), &self->checks[self->nchecks]) < 0) {
            self->nchecks++;  /* so that its mask is freed */
            return -1;
        }
    self->packed = 1;
    for (; self->nslots < nslots; self->nslots++) {
        Slot *s = &self->slots[self->nslots];
        if (parse_slot(PyTuple_GET_ITEM(slots, self->nslots), s) < 0) {
            self->nslots++;  /* so that its references are dropped */
            return -1;
        }
        if (s->offset != (self->nslots ? self->slots[self->nslots - 1].offset + self->slots[self->nslots - 1].nbytes
                                              + self->slots[self->nslots - 1].pad : 0))
            self->packed = 0;
        if (s->offset + s->nbytes > self->end) self->end = s->offset + s->nbytes;
        if (s->offset + s->nbytes + s->pad > self->data_len) self->data_len = s->offset + s->nbytes + s->pad;
    }
    Py_INCREF(head);
    self->head = head;
    Py_INCREF(tail);
    self->tail = tail;
    self->version = version;
    return 0;
}

/* meta as JSON, byte for byte what json.dumps(meta, separators=(",", ":"), allow_nan=False) writes, for the
 * subset read_object below reads (exact dicts of str keys; values exact str, int, finite float, bool, None,
 * or such a dict, nested at most twice; strings of printable ASCII without '"' or '\'); None otherwise. */
typedef struct {
    char *data, small[512];
    Py_ssize_t len, size;
} Out;

static int put(Out *o, const char *text, Py_ssize_t n) {
    if (o->len + n > o->size) {
        Py_ssize_t size = o->size;
        while (o->len + n > size) {
            if (size > PY_SSIZE_T_MAX / 2) return -1;
            size *= 2;
        }
        char *data = o->data == o->small ? PyMem_Malloc(size) : PyMem_Realloc(o->data, size);
        if (!data) return -1;
        if (o->data == o->small) memcpy(data, o->small, o->len);
        o->data = data;
        o->size = size;
    }
    memcpy(o->data + o->len, text, n);
    o->len += n;
    return 0;
}

/* 1: written; 0: not in the subset; -1: an exception is set */
static int put_plain_string(Out *o, PyObject *s) {
    if (!PyUnicode_CheckExact(s) || !PyUnicode_IS_ASCII(s)) return 0;
    const char *text = (const char *)PyUnicode_1BYTE_DATA(s);
    Py_ssize_t n = PyUnicode_GET_LENGTH(s);
    for (Py_ssize_t i = 0; i < n; i++)
        if (text[i] < 0x20 || text[i] > 0x7E || text[i] == '"' || text[i] == '\\') return 0;
    if (put(o, "\"", 1) < 0 || put(o, text, n) < 0 || put(o, "\"", 1) < 0) goto memory;
    return 1;
memory:
    PyErr_NoMemory();
    return -1;
}

static int put_object(Out *o, PyObject *object, int depth);

static int put_value(Out *o, PyObject *v, int depth) {
    if (v == Py_True) return put(o, "true", 4) < 0 ? (PyErr_NoMemory(), -1) : 1;
    if (v == Py_False) return put(o, "false", 5) < 0 ? (PyErr_NoMemory(), -1) : 1;
    if (v == Py_None) return put(o, "null", 4) < 0 ? (PyErr_NoMemory(), -1) : 1;
    if (PyUnicode_CheckExact(v)) return put_plain_string(o, v);
    if (PyDict_CheckExact(v)) return put_object(o, v, depth + 1);
    PyObject *text;
    if (PyLong_CheckExact(v)) {
        text = PyObject_Repr(v);  /* json: int.__repr__ */
        if (!text) {  /* e.g. more digits than int -> str converts: the Python path raises what json raises */
            PyErr_Clear();
            return 0;
        }
    } else if (PyFloat_CheckExact(v)) {
        double x = PyFloat_AS_DOUBLE(v);
        if (!isfinite(x)) return 0;  /* json raises: the Python path says so */
        char *repr = PyOS_double_to_string(x, 'r', 0, Py_DTSF_ADD_DOT_0, NULL);  /* json: float.__repr__ */
        if (!repr) return -1;
        int done = put(o, repr, strlen(repr));
        PyMem_Free(repr);
        return done < 0 ? (PyErr_NoMemory(), -1) : 1;
    } else {
        return 0;
    }
    Py_ssize_t n;
    const char *chars = PyUnicode_AsUTF8AndSize(text, &n);
    int done = chars ? (put(o, chars, n) < 0 ? (PyErr_NoMemory(), -1) : 1) : -1;
    Py_DECREF(text);
    return done;
}

static int put_object(Out *o, PyObject *object, int depth) {
    if (depth > 2) return 0;
    if (put(o, "{", 1) < 0) return PyErr_NoMemory(), -1;
    Py_ssize_t pos = 0, i = 0;
    PyObject *key, *value;
    while (PyDict_Next(object, &pos, &key, &value)) {
        int done;
        if (i++ && put(o, ",", 1) < 0) return PyErr_NoMemory(), -1;
        if ((done = put_plain_string(o, key)) != 1) return done;
        if (put(o, ":", 1) < 0) return PyErr_NoMemory(), -1;
        if ((done = put_value(o, value, depth)) != 1) return done;
    }
    if (put(o, "}", 1) < 0) return PyErr_NoMemory(), -1;
    return 1;
}

static PyObject *meta_json(PyObject *module, PyObject *meta) {
    (void)module;
    if (!PyDict_CheckExact(meta)) Py_RETURN_NONE;
    Out o = {.len = 0, .size = sizeof o.small};
    o.data = o.small;
    int done = put_object(&o, meta, 1);
    PyObject *result = done == 1 ? PyBytes_FromStringAndSize(o.data, o.len) : NULL;
    if (o.data != o.small) PyMem_Free(o.data);
    if (done == 0) Py_RETURN_NONE;
    return result;
}

/* --------------------------------------------------------------------------------------------- encoding */

static void release(PyArrayObject **held, Py_ssize_t count, PyArrayObject **stack) {
    for (Py_ssize_t k = 0; k < count; k++) Py_DECREF(held[k]);
    if (held != stack) PyMem_Free(held);
}

/* The frame of (meta, arrays), or None when meta fails a check or is outside the JSON subset above, an array
 * does not fit this layout exactly (a numpy array of the same dtype and shape, C-contiguous, not byte-swapped)
 * or a value check fails: protocol.codec then takes its full path, which says what was wrong. */
static PyObject *Layout_encode(Layout *self, PyObject *args) {
    PyObject *meta_dict, *arrays, *meta = NULL;
    if (!PyArg_ParseTuple(args, "O!O!", &PyDict_Type, &meta_dict, &PyDict_Type, &arrays)) return NULL;
    if (!self->packed || PyDict_GET_SIZE(arrays) != self->nslots || !meta_ok(self, meta_dict)) Py_RETURN_NONE;
    /* references to the arrays for as long as their memory is read (a key's __eq__ could change the dict) */
    PyArrayObject *given[64];
    PyArrayObject **held = self->nslots <= 64 ? given : PyMem_Malloc(self->nslots * sizeof(PyArrayObject *));
    if (!held) return PyErr_NoMemory();
    Py_ssize_t got = 0;
    PyObject *frame = NULL;
    for (; got < self->nslots; got++) {
        const Slot *s = &self->slots[got];
        PyObject *array = PyDict_GetItemWithError(arrays, s->name);
        if (!array) {
            if (PyErr_Occurred()) goto error;
            goto no;
        }
        if (!PyArray_CheckExact(array)) goto no;
        PyArrayObject *a = (PyArrayObject *)array;
        if (PyArray_NDIM(a) != s->ndim || !PyArray_IS_C_CONTIGUOUS(a) || PyArray_ISBYTESWAPPED(a)
            || !PyArray_EquivTypes(PyArray_DESCR(a), s->descr))
            goto no;
        for (int d = 0; d < s->ndim; d++)
            if (PyArray_DIMS(a)[d] != s->shape[d]) goto no;
        Py_INCREF(a);
        held[got] = a;
    }
    meta = meta_json(NULL, meta_dict);
    if (!meta) goto error;
    if (meta == Py_None) goto no;
    Py_ssize_t head_len = PyBytes_GET_SIZE(self->head), meta_len = PyBytes_GET_SIZE(meta);
    Py_ssize_t tail_len = PyBytes_GET_SIZE(self->tail);
    if (meta_len > 0xFFFFFFFFLL - head_len - tail_len) goto no;
    Py_ssize_t header_len = head_len + meta_len + tail_len;
    Py_ssize_t data_start = (12 + header_len + 7) & ~(Py_ssize_t)7;
    frame = PyBytes_FromStringAndSize(NULL, data_start + self->data_len);
    if (!frame) goto error;
    unsigned char *out = (unsigned char *)PyBytes_AS_STRING(frame);
    uint32_t length = (uint32_t)header_len;
    memcpy(out, "NVST", 4);  /* magic, version (u16 LE), reserved 0 (u16), header length (u32 LE) */
    out[4] = self->version & 0xFF;
    out[5] = self->version >> 8;
    out[6] = out[7] = 0;
    for (int i = 0; i < 4; i++) out[8 + i] = (length >> (8 * i)) & 0xFF;
    unsigned char *at = out + 12;
    memcpy(at, PyBytes_AS_STRING(self->head), head_len);
    at += head_len;
    memcpy(at, PyBytes_AS_STRING(meta), meta_len);
    at += meta_len;
    memcpy(at, PyBytes_AS_STRING(self->tail), tail_len);
    at += tail_len;
    memset(at, 0, out + data_start - at);
    at = out + data_start;
    for (Py_ssize_t k = 0; k < self->nslots; k++) {
        memcpy(at, PyArray_BYTES(held[k]), self->slots[k].nbytes);
        at += self->slots[k].nbytes;
        memset(at, 0, self->slots[k].pad);
        at += self->slots[k].pad;
    }
    if (!checks_pass(self, out, data_start + self->data_len, data_start)) {
        Py_CLEAR(frame);
        goto no;
    }
    release(held, got, given);
    Py_DECREF(meta);
    return frame;
no:
    release(held, got, given);
    Py_XDECREF(meta);
    Py_RETURN_NONE;
error:
    release(held, got, given);
    Py_XDECREF(meta);
    return NULL;
}

/* --------------------------------------------------------------------------------------------- decoding */

/* A strict subset of JSON, as navistar's own encoder writes meta: objects (nested at most twice), strings of
 * printable ASCII without escapes, numbers, true, false, null; no whitespace. Each function returns a new
 * reference, or NULL: with an exception set on a real error (memory), without one for "not in the subset"
 * (the caller then lets the Python decoder, json.loads, read the frame). Where both read a text, they give
 * equal objects: ints through int(), other numbers through float() (as json does), the last duplicate key. */
typedef struct {
    const char *at, *end;
} Text;

static PyObject *read_value(Text *t, int depth);

static PyObject *read_string(Text *t) {
    const char *start = ++t->at;
    while (t->at < t->end && *t->at != '"') {
        unsigned char c = (unsigned char)*t->at;
        if (c < 0x20 || c > 0x7E || c == '\\') return NULL;
        t->at++;
    }
    if (t->at >= t->end) return NULL;
    PyObject *s = PyUnicode_DecodeASCII(start, t->at - start, NULL);
    t->at++;
    return s;
}

static int is_digit(const Text *t) { return t->at < t->end && *t->at >= '0' && *t->at <= '9'; }

static PyObject *read_number(Text *t) {
    const char *start = t->at;
    int is_float = 0;
    if (*t->at == '-') t->at++;
    if (!is_digit(t)) return NULL;
    if (*t->at == '0') t->at++;
    else while (is_digit(t)) t->at++;
    if (t->at < t->end && *t->at == '.') {
        is_float = 1;
        t->at++;
        if (!is_digit(t)) return NULL;
        while (is_digit(t)) t->at++;
    }
    if (t->at < t->end && (*t->at == 'e' || *t->at == 'E')) {
        is_float = 1;
        t->at++;
        if (t->at < t->end && (*t->at == '+' || *t->at == '-')) t->at++;
        if (!is_digit(t)) return NULL;
        while (is_digit(t)) t->at++;
    }
    char text[40];
    Py_ssize_t n = t->at - start;
    if (n >= (Py_ssize_t)sizeof text || (!is_float && n > 18)) return NULL;  /* long ones: the Python decoder */
    memcpy(text, start, n);
    text[n] = 0;
    if (!is_float) return PyLong_FromString(text, NULL, 10);
    double value = PyOS_string_to_double(text, NULL, NULL);  /* what float() does: overflow gives +-inf */
    if (value == -1.0 && PyErr_Occurred()) return NULL;
    return PyFloat_FromDouble(value);
}

static int read_word(Text *t, const char *word, Py_ssize_t n) {
    if (t->end - t->at < n || memcmp(t->at, word, n) != 0) return 0;
    t->at += n;
    return 1;
}

static PyObject *read_object(Text *t, int depth) {
    if (depth > 2) return NULL;
    PyObject *object = PyDict_New();
    if (!object) return NULL;
    t->at++;
    if (t->at < t->end && *t->at == '}') {
        t->at++;
        return object;
    }
    for (;;) {
        if (t->at >= t->end || *t->at != '"') goto no;
        PyObject *key = read_string(t);
        if (!key) goto no;
        if (t->at >= t->end || *t->at != ':') {
            Py_DECREF(key);
            goto no;
        }
        t->at++;
        PyObject *value = read_value(t, depth + 1);
        if (!value) {
            Py_DECREF(key);
            goto no;
        }
        int failed = PyDict_SetItem(object, key, value);
        Py_DECREF(key);
        Py_DECREF(value);
        if (failed) goto no;
        if (t->at < t->end && *t->at == ',') {
            t->at++;
            continue;
        }
        if (t->at < t->end && *t->at == '}') {
            t->at++;
            return object;
        }
        goto no;
    }
no:
    Py_DECREF(object);
    return NULL;
}

static PyObject *read_value(Text *t, int depth) {
    if (t->at >= t->end) return NULL;
    switch (*t->at) {
        case '"': return read_string(t);
        case '{': return read_object(t, depth);
        case 't': if (read_word(t, "true", 4)) Py_RETURN_TRUE; return NULL;
        case 'f': if (read_word(t, "false", 5)) Py_RETURN_FALSE; return NULL;
        case 'n': if (read_word(t, "null", 4)) Py_RETURN_NONE; return NULL;
        default: return (*t->at == '-' || (*t->at >= '0' && *t->at <= '9')) ? read_number(t) : NULL;
    }
}

/* (meta, arrays) of a frame with this layout's header around its meta and every value check passing, the
 * arrays read-only views of ``payload``; None when anything differs (protocol.codec then reads it in Python). */
static PyObject *Layout_decode(Layout *self, PyObject *args) {
    PyObject *payload;
    Py_ssize_t header_end;
    if (!PyArg_ParseTuple(args, "O!n", &PyBytes_Type, &payload, &header_end)) return NULL;
    if (!PyBytes_CheckExact(payload)) Py_RETURN_NONE;  /* views need an immutable buffer */
    const char *frame = PyBytes_AS_STRING(payload);
    Py_ssize_t size = PyBytes_GET_SIZE(payload);
    Py_ssize_t head_len = PyBytes_GET_SIZE(self->head), tail_len = PyBytes_GET_SIZE(self->tail);
    if (header_end > size || header_end - 12 < head_len + tail_len
        || memcmp(frame + 12, PyBytes_AS_STRING(self->head), head_len) != 0
        || memcmp(frame + header_end - tail_len, PyBytes_AS_STRING(self->tail), tail_len) != 0)
        Py_RETURN_NONE;
    Py_ssize_t data_start = (header_end + 7) & ~(Py_ssize_t)7;
    if (size > self->max_bytes || data_start > size || self->end > size - data_start
        || !checks_pass(self, (const unsigned char *)frame, size, data_start))
        Py_RETURN_NONE;
    Text text = {frame + 12 + head_len, frame + header_end - tail_len};
    if (text.at >= text.end || *text.at != '{') Py_RETURN_NONE;
    PyObject *meta = read_object(&text, 1);
    if (!meta) {
        if (PyErr_Occurred()) return NULL;
        Py_RETURN_NONE;
    }
    if (text.at != text.end || !meta_ok(self, meta)) {
        Py_DECREF(meta);
        Py_RETURN_NONE;
    }
    PyObject *arrays = PyDict_New();
    if (!arrays) goto error;
    for (Py_ssize_t k = 0; k < self->nslots; k++) {
        const Slot *s = &self->slots[k];
        Py_INCREF(s->descr);  /* PyArray_NewFromDescr steals it */
        PyObject *view = PyArray_NewFromDescr(&PyArray_Type, s->descr, s->ndim, (npy_intp *)s->shape, NULL,
                                              (void *)(frame + data_start + s->offset), 0, NULL);  /* read-only */
        if (!view) goto error;
        Py_INCREF(payload);
        if (PyArray_SetBaseObject((PyArrayObject *)view, payload) < 0 || PyDict_SetItem(arrays, s->name, view) < 0) {
            Py_DECREF(view);
            goto error;
        }
        Py_DECREF(view);
    }
    PyObject *result = PyTuple_Pack(2, meta, arrays);
    Py_DECREF(meta);
    Py_DECREF(arrays);
    return result;
error:
    Py_DECREF(meta);
    Py_XDECREF(arrays);
    return NULL;
}

static PyObject *Layout_values_ok(Layout *self, PyObject *args) {
    Py_buffer buf;
    Py_ssize_t base;
    if (!PyArg_ParseTuple(args, "y*n", &buf, &base)) return NULL;
    int ok = checks_pass(self, buf.buf, buf.len, base);
    PyBuffer_Release(&buf);
    return PyBool_FromLong(ok);
}

static PyMethodDef Layout_methods[] = {
    {"values_ok", (PyCFunction)Layout_values_ok, METH_VARARGS,
     "values_ok(buffer, base) -> bool: every value check passes on the data section at buffer[base:]."},
    {"encode", (PyCFunction)Layout_encode, METH_VARARGS,
     "encode(meta: dict, arrays: dict) -> bytes | None: the frame, or None (a check fails, or an array does not "
     "fit)."},
    {"decode", (PyCFunction)Layout_decode, METH_VARARGS,
     "decode(payload: bytes, header_end: int) -> (meta, arrays) | None: the frame read with this layout, or None "
     "(its header or values differ, or meta is not in the JSON subset this reads)."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject LayoutType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "protocol._fastcodec.Layout",
    .tp_basicsize = sizeof(Layout),
    .tp_dealloc = (destructor)Layout_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Layout(fields, checks, slots, head, tail, max_bytes, version): a layout protocol.codec checked.\n\n"
              "fields: (name, kind code, required, min|None, max|None, check code, callable|None) per meta field;\n"
              "checks: (type code, offset, count, finite, low|None, high|None|bytes of a bound per byte) per value\n"
              "check; slots: (name, dtype, shape, offset) per array in header order; head, tail: the header's\n"
              "bytes before and after its meta object; max_bytes: the message type's size limit.",
    .tp_methods = Layout_methods,
    .tp_init = (initproc)Layout_init,
    .tp_new = PyType_GenericNew,
};

static PyMethodDef module_functions[] = {
    {"meta_json", (PyCFunction)meta_json, METH_O,
     "meta_json(meta) -> bytes | None: meta as compact JSON (json.dumps' bytes), or None outside the subset."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_fastcodec", "Compiled fast path of protocol.codec (see protocol/_fastcodec.c).", -1,
    module_functions,
};

PyMODINIT_FUNC PyInit__fastcodec(void) {
    import_array();
    if (PyType_Ready(&LayoutType) < 0) return NULL;
    PyObject *m = PyModule_Create(&module);
    if (!m) return NULL;
    Py_INCREF(&LayoutType);
    if (PyModule_AddObject(m, "Layout", (PyObject *)&LayoutType) < 0) {
        Py_DECREF(&LayoutType);
        Py_DECREF(m);
        return NULL;
    }
    const char *names[] = {"float32", "float64", "int8", "uint8", "int32", "int64",
                           "INT", "FLOAT", "STR", "DICT", "BOOL", "NO_CHECK", "ID_CHECK", "CALL_CHECK"};
    const int codes[] = {T_F4, T_F8, T_I1, T_U1, T_I4, T_I8, K_INT, K_FLOAT, K_STR, K_DICT, K_BOOL,
                         C_NONE, C_ID, C_CALL};
    for (size_t i = 0; i < sizeof codes / sizeof codes[0]; i++)
        if (PyModule_AddIntConstant(m, names[i], codes[i]) < 0) {
            Py_DECREF(m);
            return NULL;
        }
    return m;
}
