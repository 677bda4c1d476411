// Array arguments of the compiled modules: C-contiguous CPU arrays taken through the buffer protocol.
//
// nanobind's nb::ndarray imports a NumPy array through its __dlpack__ method (a Python call with keyword
// arguments that builds a capsule): about 0.08 us more per argument than PyObject_GetBuffer, measured, and
// dynamics_pf_step takes 19 arrays.
// Array<const T, Ndim> is an input, Array<T, Ndim> an output (its buffer must be writable); Ndim = -1 takes any
// number of dimensions. An input that is not a C-contiguous array of T is converted as nb::ndarray would
// (numpy.ascontiguousarray; the copy lives as long as the Array); an output is never converted (its values would be
// lost): the call is refused with nanobind's TypeError, which lists the expected types.
#pragma once

#include <nanobind/nanobind.h>

#include <cstddef>
#include <cstdint>
#include <type_traits>
#include <utility>

namespace torquewatch {

template <typename T, int Ndim = -1>
class Array {
 public:
  using Scalar = std::remove_const_t<T>;
  static constexpr bool kWritable = !std::is_const_v<T>;
  static_assert(std::is_same_v<Scalar, double> || std::is_same_v<Scalar, int32_t> || std::is_same_v<Scalar, uint8_t>,
                "Array: float64, int32 or uint8");

  Array() = default;
  Array(const Array&) = delete;
  Array& operator=(const Array&) = delete;
  Array(Array&& other) noexcept { take(other); }
  Array& operator=(Array&& other) noexcept {
    if (this != &other) {
      release();
      take(other);
    }
    return *this;
  }
  ~Array() { release(); }

  // Takes src's buffer when it is a C-contiguous array of T with Ndim dimensions (writable for an output);
  // false otherwise, with no Python error set.
  bool acquire(PyObject* src) noexcept {
    release();
    const int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (kWritable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(src, &view_, flags) != 0) {
      PyErr_Clear();
      view_.obj = nullptr;
      return false;
    }
    if (view_.itemsize != static_cast<Py_ssize_t>(sizeof(Scalar)) || !format_matches(view_.format) ||
        (Ndim >= 0 && view_.ndim != Ndim) || view_.ndim > kMaxDims) {
      release();
      return false;
    }
    // the shape kept here: an exporter may point view.shape into the view itself (PyBuffer_FillInfo), which a
    // move would leave behind
    ndim_ = view_.ndim;
    for (int axis = 0; axis < ndim_; ++axis) shape_[axis] = static_cast<size_t>(view_.shape[axis]);
    return true;
  }

  T* data() const { return static_cast<T*>(view_.buf); }
  size_t ndim() const { return static_cast<size_t>(ndim_); }
  size_t shape(size_t axis) const { return shape_[axis]; }
  size_t size() const { return static_cast<size_t>(view_.len) / sizeof(Scalar); }
  // row-major element access: a(i), a(i, j), a(i, j, k)
  template <typename... Index>
  T& operator()(Index... index) const {
    static_assert(Ndim < 0 || sizeof...(Index) == static_cast<size_t>(Ndim), "Array: one index per dimension");
    size_t offset = 0, axis = 0;
    ((offset = offset * shape(axis++) + static_cast<size_t>(index)), ...);
    return data()[offset];
  }

 private:
  // struct-module format characters, optionally after a native byte-order mark ('@', '=', '<' on little-endian)
  static bool format_matches(const char* format) {
    if (format == nullptr) return std::is_same_v<Scalar, uint8_t>;  // NULL means unsigned bytes
    if (*format == '@' || *format == '=' || *format == '<') ++format;
    if (format[0] == '\0' || format[1] != '\0') return false;
    if constexpr (std::is_same_v<Scalar, double>) return format[0] == 'd';
    if constexpr (std::is_same_v<Scalar, int32_t>) return format[0] == 'i' || (sizeof(long) == 4 && format[0] == 'l');
    return format[0] == 'B';
  }
  void release() noexcept {
    if (view_.obj != nullptr) PyBuffer_Release(&view_);
    view_.obj = nullptr;
    ndim_ = 0;
  }
  void take(Array& other) noexcept {
    view_ = other.view_;
    ndim_ = other.ndim_;
    for (int axis = 0; axis < ndim_; ++axis) shape_[axis] = other.shape_[axis];
    other.view_.obj = nullptr;
    other.ndim_ = 0;
  }

  static constexpr int kMaxDims = 4;
  Py_buffer view_{};
  int ndim_ = 0;
  size_t shape_[kMaxDims] = {};
};

}  // namespace torquewatch

namespace nanobind::detail {

template <typename T, int Ndim>
struct type_caster<torquewatch::Array<T, Ndim>> {
  using ArrayType = torquewatch::Array<T, Ndim>;
  using Scalar = typename ArrayType::Scalar;
  static constexpr auto kSignature =
      const_name("numpy.ndarray[dtype=") +
      const_name<std::is_same_v<Scalar, double>>(const_name("float64"),
                                                   const_name<std::is_same_v<Scalar, int32_t>>("int32", "uint8")) +
      const_name<ArrayType::kWritable>(", writable=True, order='C']", ", order='C']");
  NB_TYPE_CASTER(ArrayType, kSignature)

  bool from_python(handle src, uint8_t flags, cleanup_list*) noexcept {
    if (value.acquire(src.ptr())) return true;
    if (ArrayType::kWritable || !(flags & static_cast<uint8_t>(cast_flags::convert))) return false;
    // an input of another type, layout or dtype: a C-contiguous copy, kept alive by the buffer's own reference
    PyObject* numpy = PyImport_ImportModule("numpy");
    if (numpy == nullptr) {
      PyErr_Clear();
      return false;
    }
    PyObject* converted = PyObject_CallMethod(numpy, "ascontiguousarray", "Os", src.ptr(),
                                              std::is_same_v<Scalar, double>    ? "float64"
                                              : std::is_same_v<Scalar, int32_t> ? "int32"
                                                                                : "uint8");
    Py_DECREF(numpy);
    if (converted == nullptr) {
      PyErr_Clear();
      return false;
    }
    const bool taken = value.acquire(converted);  // the view holds a reference to the copy until released
    Py_DECREF(converted);
    return taken;
  }

  static handle from_cpp(const ArrayType&, rv_policy, cleanup_list*) noexcept = delete;
};

}  // namespace nanobind::detail
