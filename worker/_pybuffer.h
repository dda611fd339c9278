// Arrays from Python for the C++ extensions (worker/splat/_composite.cpp,
// worker/localize/_nearest.cpp) through the buffer protocol: no numpy headers at build time.
// Each array is checked for C contiguity, writability, item size and kind, and length, and
// refused with a TypeError / ValueError that names it.

#pragma once

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <cstring>

namespace pybuffer {

struct Buf {
    Py_buffer view{};
    bool held = false;
    Buf() = default;
    Buf(const Buf&) = delete;
    Buf& operator=(const Buf&) = delete;
    ~Buf() {
        if (held) PyBuffer_Release(&view);
    }
    template <typename T>
    T* as() const {
        return static_cast<T*>(view.buf);
    }
    Py_ssize_t items() const { return view.len / view.itemsize; }
};

// kinds: the struct format codes accepted (e.g. "f", "lqLQ"); items: the length wanted, at
// least it when ``exact`` is false.
inline bool get(PyObject* obj, Buf& b, const char* name, Py_ssize_t itemsize, const char* kinds,
                bool writable, Py_ssize_t items, bool exact) {
    const int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, &b.view, flags) != 0) {
        PyErr_Format(PyExc_TypeError, "%s: needs a C-contiguous%s array", name,
                     writable ? " writable" : "");
        return false;
    }
    b.held = true;
    const char* fmt = b.view.format ? b.view.format : "B";
    const char code = fmt[std::strlen(fmt) - 1];
    if (b.view.itemsize != itemsize || std::strchr(kinds, code) == nullptr) {
        PyErr_Format(PyExc_TypeError, "%s: item type '%s' of %zd bytes, want %zd-byte [%s]", name,
                     fmt, b.view.itemsize, itemsize, kinds);
        return false;
    }
    const Py_ssize_t n = b.view.len / itemsize;
    if (exact ? n != items : n < items) {
        PyErr_Format(PyExc_ValueError, "%s: %zd items, want %s%zd", name, n,
                     exact ? "" : "at least ", items);
        return false;
    }
    return true;
}

}  // namespace pybuffer
