// A command message (whleaper.wire.messages COMMAND) decoded and clamped to the joints' limits in
// one call, as the robot side's CommandIntake takes it: COMMAND.unpack, then
// whleaper.modes.motors.clamp_packed. Only a valid command is decoded here; anything else (a wrong
// size, version or kind, a value not finite, or one past 1e300 where numpy's pairwise sum could
// overflow) answers None, and the Python path, the reference, raises its typed error.
// tests/test_controller.py holds the two to the same floats, bit for bit.
#pragma once

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <cmath>
#include <cstdint>
#include <cstring>
#include <stdexcept>
#include <vector>

namespace wire {
namespace py = pybind11;

class CommandDecoder {
 public:
  using In = py::array_t<double, py::array::c_style | py::array::forcecast>;

  // lo, hi: the packed bounds (packed_bounds); version, kind: the header's; size: the payload's
  // bytes; int_offset: where its state_seq (uint32) is.
  CommandDecoder(In lo, In hi, int version, int kind, int size, int int_offset)
      : version_(version), kind_(kind), size_(size), int_offset_(int_offset) {
    if (lo.ndim() != 1 || hi.ndim() != 1 || lo.size() != hi.size()) throw std::invalid_argument("lo, hi: one bound a float");
    n_ = static_cast<int>(lo.size());
    if (kHeader + 8 * n_ > int_offset_ || int_offset_ + 4 > size_) throw std::invalid_argument("a layout that does not fit");
    lo_.assign(lo.data(), lo.data() + n_);
    hi_.assign(hi.data(), hi.data() + n_);
  }

  // (flags, state_seq, the clamped floats as a new array), or None: not a valid command.
  py::object decode(py::handle payload) const {
    if (!PyBytes_Check(payload.ptr())) return py::none();
    char* buf;
    py::ssize_t len;
    PYBIND11_BYTES_AS_STRING_AND_SIZE(payload.ptr(), &buf, &len);
    if (len != size_) return py::none();
    const auto* p = reinterpret_cast<const uint8_t*>(buf);
    if (p[0] != version_ || p[1] != kind_) return py::none();
    uint16_t flags;
    double t_s;
    uint32_t state_seq;
    std::memcpy(&flags, p + 2, 2), std::memcpy(&t_s, p + 8, 8), std::memcpy(&state_seq, p + int_offset_, 4);
    if (!std::isfinite(t_s)) return py::none();
    py::array_t<double> out(n_);
    double* c = out.mutable_data();
    std::memcpy(c, p + kHeader, 8 * static_cast<size_t>(n_));  // little-endian hosts, as the wire's "<f8"
    for (int i = 0; i < n_; ++i) {
      const double x = c[i];
      if (!(std::fabs(x) <= 1e300)) return py::none();  // NaN, infinite, or too large to sum safely
      const double m = x > lo_[i] ? x : lo_[i];  // np.maximum, then np.minimum: on a tie (±0) the bound,
      c[i] = m < hi_[i] ? m : hi_[i];            // as numpy gives its second operand
    }
    return py::make_tuple(flags, state_seq, out);
  }

 private:
  static constexpr int kHeader = 16;  // "<BBHId": version, kind, flags, seq, t_s
  int n_ = 0, version_ = 1, kind_ = 2, size_ = 0, int_offset_ = 0;
  std::vector<double> lo_, hi_;
};

inline void bind(py::module_& m) {
  py::class_<CommandDecoder>(m, "CommandDecoder", "A command decoded and clamped in one call (command_decoder.hpp)")
      .def(py::init<CommandDecoder::In, CommandDecoder::In, int, int, int, int>(), py::arg("lo"), py::arg("hi"),
           py::arg("version"), py::arg("kind"), py::arg("size"), py::arg("int_offset"))
      .def("decode", &CommandDecoder::decode, py::arg("payload"));
}

}  // namespace wire
