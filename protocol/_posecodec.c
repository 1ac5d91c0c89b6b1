/* The Pose frame in C: the message the bus carries at the highest rate.
 *
 * `pose_frame` writes the message or bus frame of a Pose, byte for byte what the codec's
 * reference path writes; `read_pose` reads one back from any contiguous buffer. Both only
 * accelerate: anything not in the common form (another dtype, a non-contiguous array, a
 * non-ASCII string on reading, a wider msgpack array header, trailing bytes, ...) returns
 * None and the caller takes the checked Python path, which converts or names the error.
 * So `read_pose` accepts a frame only if `protocol.codec.decode_reference` accepts it too,
 * with the same result; the unit and fuzz tests hold it to that.
 *
 * The frame (see protocol/schema.py): [topic?, "Pose", version, seq, stamp_ns, source,
 *   [skeleton, clip, frame, time_ns, ["<f8", [3], bin 24], ["<f8", [J, 4], bin J*32]]]
 * LAYOUT states the fields this file is written for; protocol.codec refuses to use it
 * unless protocol/messages.py declares the same.
 *
 * Decoded arrays own their memory and are read-only, like the Python path's views.
 * Strings that repeat from one message to the next (topic, source, skeleton, clip) are
 * reused from a one-entry cache per field instead of allocated again.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>

#include <stdint.h>
#include <string.h>

enum { SKELETON, CLIP, FRAME, TIME_NS, ROOT, ROTATIONS, FIELDS };

static PyTypeObject *pose_type;
static PyTypeObject *header_type;
static PyObject *type_name;          /* "Pose" */
static PyObject *fields[FIELDS];     /* Pose's slot descriptors, in wire order */
static PyArray_Descr *float64;       /* the codec's np.dtype("<f8") */
static long long pose_version;
static Py_ssize_t zero_copy_bytes;

#define CACHED_BYTES 64

typedef struct {
    PyObject *text;                  /* NULL until a string was decoded */
    Py_ssize_t size;
    char bytes[CACHED_BYTES];
} str_cache;

enum { TOPIC_CACHE, SOURCE_CACHE, SKELETON_CACHE, CLIP_CACHE, CACHES };
static str_cache caches[CACHES];

static int ready(void) {
    if (pose_type == NULL)
        PyErr_SetString(PyExc_RuntimeError, "protocol._posecodec: setup() was not called");
    return pose_type != NULL;
}

/* ------------------------------------------------------------------------- writing */

static Py_ssize_t int_size(long long v) {
    if (v >= 0)
        return v < 128 ? 1 : v <= 0xff ? 2 : v <= 0xffff ? 3 : v <= 0xffffffffLL ? 5 : 9;
    return v >= -32 ? 1 : v >= -128 ? 2 : v >= -32768 ? 3 : v >= INT32_MIN ? 5 : 9;
}

static char *put_big_endian(char *out, uint64_t v, int bytes) {
    for (int i = bytes - 1; i >= 0; i--) {
        out[i] = (char)(v & 0xff);
        v >>= 8;
    }
    return out + bytes;
}

static char *put_int(char *out, long long v) {
    uint64_t bits = (uint64_t)v;
    if (v >= 0) {
        if (v < 128) {
            *out++ = (char)v;
            return out;
        }
        Py_ssize_t size = int_size(v);
        *out++ = (char)(size == 2 ? 0xcc : size == 3 ? 0xcd : size == 5 ? 0xce : 0xcf);
        return put_big_endian(out, bits, (int)size - 1);
    }
    if (v >= -32) {
        *out++ = (char)(bits & 0xff);
        return out;
    }
    Py_ssize_t size = int_size(v);
    *out++ = (char)(size == 2 ? 0xd0 : size == 3 ? 0xd1 : size == 5 ? 0xd2 : 0xd3);
    return put_big_endian(out, bits, (int)size - 1);
}

/* msgpack str and bin: a fixstr below 32 bytes (str only), else an 8, 16 or 32-bit size. */
typedef struct {
    int fix, size8, size16, size32;
} bytes_kind;

static const bytes_kind STR = {0xa0, 0xd9, 0xda, 0xdb}, BIN = {-1, 0xc4, 0xc5, 0xc6};

static Py_ssize_t bytes_size(bytes_kind kind, Py_ssize_t n) {
    return (kind.fix >= 0 && n < 32 ? 1 : n < 256 ? 2 : n < 65536 ? 3 : 5) + n;
}

static char *put_bytes(char *out, bytes_kind kind, const void *data, Py_ssize_t n) {
    if (kind.fix >= 0 && n < 32) {
        *out++ = (char)(kind.fix | n);
    } else {
        int width = n < 256 ? 1 : n < 65536 ? 2 : 4;
        *out++ = (char)(width == 1 ? kind.size8 : width == 2 ? kind.size16 : kind.size32);
        out = put_big_endian(out, (uint64_t)n, width);
    }
    memcpy(out, data, (size_t)n);
    return out + n;
}

/* A str field's UTF-8 bytes if it is an exact str of at most `longest` characters. */
static int text_of(PyObject *value, Py_ssize_t longest, const char **s, Py_ssize_t *n) {
    if (!PyUnicode_CheckExact(value) || PyUnicode_GET_LENGTH(value) > longest)
        return 0;
    *s = PyUnicode_AsUTF8AndSize(value, n);
    if (*s == NULL) {                /* a lone surrogate: the Python path names it */
        PyErr_Clear();
        return 0;
    }
    return 1;
}

/* An exact int within int64. */
static int int64_of(PyObject *value, long long *v) {
    int overflow;
    if (!PyLong_CheckExact(value))
        return 0;
    *v = PyLong_AsLongLongAndOverflow(value, &overflow);
    return !overflow && !(*v == -1 && PyErr_Occurred());
}

/* An exact C-contiguous np.ndarray of the codec's float64 dtype. */
static int float64_array(PyObject *value) {
    return PyArray_CheckExact(value) && PyArray_DESCR((PyArrayObject *)value) == float64 &&
           PyArray_IS_C_CONTIGUOUS((PyArrayObject *)value);
}

static const char F8[] = "<f8";

/* pose_frame(topic, seq, stamp_ns, source, pose, longest, most) -> bytes | None */
static PyObject *pose_frame(PyObject *module, PyObject *const *args, Py_ssize_t nargs) {
    (void)module;
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "pose_frame takes 7 arguments");
        return NULL;
    }
    if (!ready())
        return NULL;
    PyObject *topic = args[0], *pose = args[4];
    Py_ssize_t longest = PyLong_AsSsize_t(args[5]), most = PyLong_AsSsize_t(args[6]);
    if ((longest == -1 || most == -1) && PyErr_Occurred())
        return NULL;
    if (Py_TYPE(pose) != pose_type || most < 3)      /* the root's 3 elements */
        Py_RETURN_NONE;
    PyObject *value[FIELDS] = {NULL};
    PyObject *result = NULL;
    for (int i = 0; i < FIELDS; i++) {
        value[i] = Py_TYPE(fields[i])->tp_descr_get(fields[i], pose, (PyObject *)pose_type);
        if (value[i] == NULL)
            goto done;
    }
    const char *topic_s = NULL, *source_s, *skeleton_s, *clip_s;
    Py_ssize_t topic_n = 0, source_n, skeleton_n, clip_n;
    long long seq, stamp_ns, frame, time_ns;
    if ((topic != Py_None && !text_of(topic, longest, &topic_s, &topic_n)) ||
        !int64_of(args[1], &seq) || seq < 0 || !int64_of(args[2], &stamp_ns) ||
        !text_of(args[3], longest, &source_s, &source_n) ||
        !text_of(value[SKELETON], longest, &skeleton_s, &skeleton_n) ||
        !text_of(value[CLIP], longest, &clip_s, &clip_n) ||
        !int64_of(value[FRAME], &frame) || !int64_of(value[TIME_NS], &time_ns) ||
        !float64_array(value[ROOT]) || !float64_array(value[ROTATIONS]))
        goto decline;
    PyArrayObject *root = (PyArrayObject *)value[ROOT];
    PyArrayObject *rotations = (PyArrayObject *)value[ROTATIONS];
    if (PyArray_NDIM(root) != 1 || PyArray_DIM(root, 0) != 3 || PyArray_NDIM(rotations) != 2 ||
        PyArray_DIM(rotations, 1) != 4)
        goto decline;
    npy_intp joints = PyArray_DIM(rotations, 0);
    Py_ssize_t rotation_bytes = (Py_ssize_t)joints * 32;
    if (joints * 4 > most || rotation_bytes >= zero_copy_bytes)
        goto decline;

    Py_ssize_t array_part = 1 + 4 + 1 + 1 + bytes_size(BIN, 24) +              /* root */
                            1 + 4 + 1 + int_size(joints) + 1 + bytes_size(BIN, rotation_bytes);
    Py_ssize_t size = 1 + (topic_s ? bytes_size(STR, topic_n) : 0) + 5 + int_size(pose_version) +
                      int_size(seq) + int_size(stamp_ns) + bytes_size(STR, source_n) + 1 +
                      bytes_size(STR, skeleton_n) + bytes_size(STR, clip_n) + int_size(frame) +
                      int_size(time_ns) + array_part;
    result = PyBytes_FromStringAndSize(NULL, size);
    if (result == NULL)
        goto done;
    char *out = PyBytes_AS_STRING(result);
    *out++ = (char)(topic_s ? 0x97 : 0x96);
    if (topic_s)
        out = put_bytes(out, STR, topic_s, topic_n);
    out = put_bytes(out, STR, "Pose", 4);
    out = put_int(out, pose_version);
    out = put_int(out, seq);
    out = put_int(out, stamp_ns);
    out = put_bytes(out, STR, source_s, source_n);
    *out++ = (char)0x96;
    out = put_bytes(out, STR, skeleton_s, skeleton_n);
    out = put_bytes(out, STR, clip_s, clip_n);
    out = put_int(out, frame);
    out = put_int(out, time_ns);
    *out++ = (char)0x93;
    out = put_bytes(out, STR, F8, 3);
    *out++ = (char)0x91;
    *out++ = 3;
    out = put_bytes(out, BIN, PyArray_DATA(root), 24);
    *out++ = (char)0x93;
    out = put_bytes(out, STR, F8, 3);
    *out++ = (char)0x92;
    out = put_int(out, joints);
    *out++ = 4;
    out = put_bytes(out, BIN, PyArray_DATA(rotations), rotation_bytes);
    if (out != PyBytes_AS_STRING(result) + size) {   /* the size sums above are wrong */
        Py_CLEAR(result);
        PyErr_SetString(PyExc_SystemError, "pose_frame: frame size miscounted");
    }
    goto done;
decline:
    result = Py_NewRef(Py_None);
done:
    for (int i = 0; i < FIELDS; i++)
        Py_XDECREF(value[i]);
    return result;
}

/* ------------------------------------------------------------------------- reading */

typedef struct {
    const unsigned char *at, *end;
} reader;

static int array_of(reader *r, int n) {
    if (r->at >= r->end || *r->at != 0x90 + n)
        return 0;
    r->at++;
    return 1;
}

static int big_endian_at(reader *r, int bytes, uint64_t *v) {
    if (r->end - r->at < bytes)
        return 0;
    *v = 0;
    for (int i = 0; i < bytes; i++)
        *v = *v << 8 | r->at[i];
    r->at += bytes;
    return 1;
}

static int length_of(reader *r, int bytes, Py_ssize_t *n) {
    uint64_t v;
    if (!big_endian_at(r, bytes, &v) || v > (uint64_t)PY_SSIZE_T_MAX)
        return 0;
    *n = (Py_ssize_t)v;
    return 1;
}

/* Any msgpack int within int64. */
static int int_at(reader *r, long long *out) {
    if (r->at >= r->end)
        return 0;
    unsigned char lead = *r->at++;
    if (lead <= 0x7f || lead >= 0xe0) {               /* positive or negative fixint */
        *out = lead <= 0x7f ? (long long)lead : (long long)lead - 256;
        return 1;
    }
    int bytes, is_signed = lead >= 0xd0;
    switch (lead) {
    case 0xcc: case 0xd0: bytes = 1; break;
    case 0xcd: case 0xd1: bytes = 2; break;
    case 0xce: case 0xd2: bytes = 4; break;
    case 0xcf: case 0xd3: bytes = 8; break;
    default: return 0;
    }
    uint64_t v;
    if (!big_endian_at(r, bytes, &v))
        return 0;
    if (!is_signed) {
        if (v > (uint64_t)INT64_MAX)
            return 0;
        *out = (long long)v;
    } else if (bytes == 8) {
        *out = (long long)v;
    } else {
        uint64_t sign = (uint64_t)1 << (8 * bytes - 1);
        *out = (long long)((v ^ sign) - sign);      /* sign-extend */
    }
    return 1;
}

/* A msgpack str of at most `longest` ASCII characters, as a view of the frame. */
static int ascii_at(reader *r, Py_ssize_t longest, const char **s, Py_ssize_t *n) {
    if (r->at >= r->end)
        return 0;
    unsigned char lead = *r->at++;
    if ((lead & 0xe0) == 0xa0)
        *n = lead & 0x1f;
    else if (!(lead == 0xd9 ? length_of(r, 1, n) : lead == 0xda ? length_of(r, 2, n)
                            : lead == 0xdb ? length_of(r, 4, n) : 0))
        return 0;
    if (*n > longest || r->end - r->at < *n)
        return 0;
    for (Py_ssize_t i = 0; i < *n; i++)
        if (r->at[i] & 0x80)
            return 0;
    *s = (const char *)r->at;
    r->at += *n;
    return 1;
}

static int bin_at(reader *r, Py_ssize_t expected, const unsigned char **data) {
    Py_ssize_t n;
    if (r->at >= r->end)
        return 0;
    unsigned char lead = *r->at++;
    if (!(lead == 0xc4 ? length_of(r, 1, &n) : lead == 0xc5 ? length_of(r, 2, &n)
                       : lead == 0xc6 ? length_of(r, 4, &n) : 0))
        return 0;
    if (n != expected || r->end - r->at < n)
        return 0;
    *data = r->at;
    r->at += n;
    return 1;
}

static int f8_at(reader *r) {
    const char *s;
    Py_ssize_t n;
    return ascii_at(r, 3, &s, &n) && n == 3 && memcmp(s, F8, 3) == 0;
}

/* A str of ASCII bytes, the cached one if the bytes are the same as last time. */
static PyObject *text_from(str_cache *cache, const char *s, Py_ssize_t n) {
    if (cache->text != NULL && cache->size == n && memcmp(cache->bytes, s, (size_t)n) == 0)
        return Py_NewRef(cache->text);
    PyObject *text = PyUnicode_DecodeASCII(s, n, "strict");
    if (text != NULL && n <= CACHED_BYTES) {
        Py_XSETREF(cache->text, Py_NewRef(text));
        cache->size = n;
        memcpy(cache->bytes, s, (size_t)n);
    }
    return text;
}

static PyObject *read_only_float64(int ndim, npy_intp *dims, const unsigned char *data,
                                   Py_ssize_t bytes) {
    Py_INCREF(float64);
    PyObject *array = PyArray_NewFromDescr(&PyArray_Type, float64, ndim, dims, NULL, NULL, 0,
                                           NULL);
    if (array != NULL) {
        memcpy(PyArray_DATA((PyArrayObject *)array), data, (size_t)bytes);
        PyArray_CLEARFLAGS((PyArrayObject *)array, NPY_ARRAY_WRITEABLE);
    }
    return array;
}

/* The (topic | None, Header, Pose) of the frame in `r`, or None to decline. */
static PyObject *pose_from(reader r, int bus, Py_ssize_t longest, Py_ssize_t most) {
    const char *topic_s = NULL, *kind_s, *source_s, *skeleton_s, *clip_s;
    Py_ssize_t topic_n = 0, kind_n, source_n, skeleton_n, clip_n, joints_n;
    long long version, seq, stamp_ns, frame, time_ns, three, joints, four;
    const unsigned char *root_data, *rotation_data;
    if (!array_of(&r, bus ? 7 : 6) ||
        (bus && (!ascii_at(&r, longest, &topic_s, &topic_n) || topic_n < 1 ||
                 topic_s[0] != '/')) ||
        !ascii_at(&r, longest, &kind_s, &kind_n) || kind_n != 4 ||
        memcmp(kind_s, "Pose", 4) != 0 || !int_at(&r, &version) || version != pose_version ||
        !int_at(&r, &seq) || seq < 0 || !int_at(&r, &stamp_ns) ||
        !ascii_at(&r, longest, &source_s, &source_n) || !array_of(&r, 6) ||
        !ascii_at(&r, longest, &skeleton_s, &skeleton_n) ||
        !ascii_at(&r, longest, &clip_s, &clip_n) || !int_at(&r, &frame) ||
        !int_at(&r, &time_ns) ||
        !array_of(&r, 3) || !f8_at(&r) || !array_of(&r, 1) || !int_at(&r, &three) ||
        three != 3 || !bin_at(&r, 24, &root_data) ||
        !array_of(&r, 3) || !f8_at(&r) || !array_of(&r, 2) || !int_at(&r, &joints) ||
        joints < 0 || joints > most / 4 || !int_at(&r, &four) || four != 4)
        Py_RETURN_NONE;
    joints_n = (Py_ssize_t)joints;
    if (!bin_at(&r, joints_n * 32, &rotation_data) || r.at != r.end)
        Py_RETURN_NONE;

    PyObject *topic, *header = NULL, *pose = NULL, *result = NULL, *item;
    topic = bus ? text_from(&caches[TOPIC_CACHE], topic_s, topic_n) : Py_NewRef(Py_None);
    if (topic == NULL)
        return NULL;
    header = header_type->tp_alloc(header_type, 5);
    if (header == NULL)
        goto done;
    PyTuple_SET_ITEM(header, 0, Py_NewRef(type_name));
    PyObject *numbers[3] = {PyLong_FromLongLong(version), PyLong_FromLongLong(seq),
                            PyLong_FromLongLong(stamp_ns)};
    for (int i = 0; i < 3; i++)
        PyTuple_SET_ITEM(header, 1 + i, numbers[i]);
    item = text_from(&caches[SOURCE_CACHE], source_s, source_n);
    PyTuple_SET_ITEM(header, 4, item);
    if (!numbers[0] || !numbers[1] || !numbers[2] || !item)
        goto done;

    pose = pose_type->tp_alloc(pose_type, 0);
    if (pose == NULL)
        goto done;
    npy_intp root_dims[1] = {3}, rotation_dims[2] = {(npy_intp)joints, 4};
    PyObject *value[FIELDS] = {
        text_from(&caches[SKELETON_CACHE], skeleton_s, skeleton_n),
        text_from(&caches[CLIP_CACHE], clip_s, clip_n),
        PyLong_FromLongLong(frame),
        PyLong_FromLongLong(time_ns),
        read_only_float64(1, root_dims, root_data, 24),
        read_only_float64(2, rotation_dims, rotation_data, joints_n * 32),
    };
    int failed = 0;
    for (int i = 0; i < FIELDS; i++) {
        failed = failed || value[i] == NULL ||
                 Py_TYPE(fields[i])->tp_descr_set(fields[i], pose, value[i]) < 0;
        Py_XDECREF(value[i]);
    }
    if (!failed)
        result = PyTuple_Pack(3, topic, header, pose);
done:
    Py_DECREF(topic);
    Py_XDECREF(header);
    Py_XDECREF(pose);
    return result;
}

/* read_pose(frame, bus, longest, most) -> (topic | None, Header, Pose) | None; `frame`
 * is any object with a contiguous buffer (bytes, zmq.Frame, memoryview, bytearray). */
static PyObject *read_pose(PyObject *module, PyObject *const *args, Py_ssize_t nargs) {
    (void)module;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "read_pose takes (frame, bool, int, int)");
        return NULL;
    }
    if (!ready())
        return NULL;
    int bus = PyObject_IsTrue(args[1]);
    Py_ssize_t longest = PyLong_AsSsize_t(args[2]), most = PyLong_AsSsize_t(args[3]);
    if (bus < 0 || ((longest == -1 || most == -1) && PyErr_Occurred()))
        return NULL;
    if (most < 3)                                     /* the root's 3 elements */
        Py_RETURN_NONE;
    Py_buffer view;
    if (PyObject_GetBuffer(args[0], &view, PyBUF_SIMPLE) < 0) {
        PyErr_Clear();                                /* the Python path names it */
        Py_RETURN_NONE;
    }
    reader r = {(const unsigned char *)view.buf, (const unsigned char *)view.buf + view.len};
    PyObject *result = pose_from(r, bus, longest, most);
    PyBuffer_Release(&view);
    return result;
}

/* ------------------------------------------------------------------------- module */

/* setup(Pose, Header, field_descriptors, float64, zero_copy_bytes): the classes and
 * constants of protocol.codec, given once at its import. */
static PyObject *setup(PyObject *module, PyObject *args) {
    (void)module;
    PyObject *pose, *header, *descriptors, *dtype;
    Py_ssize_t zero_copy;
    if (!PyArg_ParseTuple(args, "O!O!O!O!n", &PyType_Type, &pose, &PyType_Type, &header,
                          &PyTuple_Type, &descriptors, &PyArrayDescr_Type, &dtype, &zero_copy))
        return NULL;
    if (PyTuple_GET_SIZE(descriptors) != FIELDS) {
        PyErr_Format(PyExc_ValueError, "setup: expected %d field descriptors", FIELDS);
        return NULL;
    }
    if (!PyType_IsSubtype((PyTypeObject *)header, &PyTuple_Type)) {
        PyErr_SetString(PyExc_TypeError, "setup: Header must be a tuple type");
        return NULL;
    }
    for (int i = 0; i < FIELDS; i++) {
        PyObject *d = PyTuple_GET_ITEM(descriptors, i);
        if (Py_TYPE(d)->tp_descr_get == NULL || Py_TYPE(d)->tp_descr_set == NULL) {
            PyErr_SetString(PyExc_TypeError, "setup: fields must be slot descriptors");
            return NULL;
        }
    }
    PyObject *version = PyObject_GetAttrString(pose, "VERSION");
    if (version == NULL)
        return NULL;
    long long v = PyLong_AsLongLong(version);
    Py_DECREF(version);
    if (v == -1 && PyErr_Occurred())
        return NULL;
    PyObject *name = PyUnicode_InternFromString("Pose");
    if (name == NULL)
        return NULL;
    Py_XSETREF(type_name, name);
    Py_XSETREF(pose_type, (PyTypeObject *)Py_NewRef(pose));
    Py_XSETREF(header_type, (PyTypeObject *)Py_NewRef(header));
    for (int i = 0; i < FIELDS; i++)
        Py_XSETREF(fields[i], Py_NewRef(PyTuple_GET_ITEM(descriptors, i)));
    Py_XSETREF(float64, (PyArray_Descr *)Py_NewRef(dtype));
    pose_version = v;
    zero_copy_bytes = zero_copy;
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"setup", setup, METH_VARARGS, "setup(Pose, Header, descriptors, float64, zero_copy)"},
    {"pose_frame", (PyCFunction)(void (*)(void))pose_frame, METH_FASTCALL,
     "pose_frame(topic, seq, stamp_ns, source, pose, longest, most) -> bytes | None"},
    {"read_pose", (PyCFunction)(void (*)(void))read_pose, METH_FASTCALL,
     "read_pose(frame, bus, longest, most) -> (topic, Header, Pose) | None"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module_def = {
    PyModuleDef_HEAD_INIT, "protocol._posecodec",
    "The Pose frame in C (see protocol.codec).", -1, methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__posecodec(void) {
    import_array();
    PyObject *module = PyModule_Create(&module_def);
    if (module == NULL)
        return NULL;
    /* The Pose fields in wire order, as protocol.schema.Field.layout spells them. */
    PyObject *layout = Py_BuildValue("((ss)(ss)(ss)(ss)(ss(i))(ss(si)))",
                                     "skeleton", "str", "clip", "str", "frame", "int",
                                     "time_ns", "int", "root_position", F8, 3,
                                     "rotations", F8, "J", 4);
    if (layout == NULL || PyModule_AddObject(module, "LAYOUT", layout) < 0) {
        Py_XDECREF(layout);
        Py_DECREF(module);
        return NULL;
    }
    return module;
}
