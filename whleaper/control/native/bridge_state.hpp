// The hardware bridge's state message built here from the motor bus's arrays (services/bridge.py
// Bridge._state and _check_faults, in one or two calls a tick): the per-joint fault bits (the
// motor's own flags, over temperature, not replying) and the message's bytes, the replies turned
// from the motors' frame into the joints' (HardwareConfig.to_joint). The Python path stays the
// reference: tests/test_bridge_state.py holds this one to its bytes.
#pragma once

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <time.h>

#include <cmath>
#include <cstdint>
#include <cstring>
#include <stdexcept>
#include <string>
#include <vector>

namespace bridge {
namespace py = pybind11;

using In = py::array_t<double, py::array::c_style | py::array::forcecast>;
using Ints = py::array_t<int64_t, py::array::c_style | py::array::forcecast>;

class State {
 public:
  // direction, zero_offset: HardwareConfig's (a joint each); version, kind: the message header's
  // (whleaper.wire.messages: VERSION, MessageKind.STATE); hot, silent: the fault bits
  // (FAULT_HOT, FAULT_SILENT).
  State(In direction, In zero_offset, int version, int kind, int hot, int silent)
      : version_(version), kind_(kind), hot_(hot), silent_(silent) {
    if (direction.ndim() != 1 || zero_offset.ndim() != 1 || direction.size() != zero_offset.size())
      throw std::invalid_argument("direction, zero_offset: one value a joint");
    n_ = static_cast<int>(direction.size());
    direction_.assign(direction.data(), direction.data() + n_);
    offset_.assign(zero_offset.data(), zero_offset.data() + n_);
    bits_.assign(n_, 0);
  }

  int size() const { return kHeader + 8 * (10 + 4 * n_) + 2 * n_; }

  // The fault bits of each joint (the motor's flags; | hot at or above `over_temperature_c`;
  // | silent if it has not answered a command sent more than `reply_timeout_s` ago), kept for
  // encode. Returns how many joints have a bit set (0: nothing to look at).
  int fault_bits(Ints faults, In temperature, In unanswered_since, double over_temperature_c, double reply_timeout_s) {
    check(faults.size(), "faults"), check(temperature.size(), "temperature");
    check(unanswered_since.size(), "unanswered_since");
    const double now = monotonic();
    int flagged = 0;
    for (int i = 0; i < n_; ++i) {
      int64_t b = faults.data()[i];
      if (temperature.data()[i] >= over_temperature_c) b |= hot_;
      if (now - unanswered_since.data()[i] > reply_timeout_s) b |= silent_;
      bits_[i] = b;
      flagged += b != 0;
    }
    return flagged;
  }

  // Replaces the kept fault bits (a caller that added its own).
  void set_bits(Ints bits) {
    check(bits.size(), "bits");
    bits_.assign(bits.data(), bits.data() + n_);
  }

  py::array_t<int64_t> bits() const { return py::array_t<int64_t>(n_, bits_.data()); }

  // The state message (STATE.pack's bytes): the header, the IMU's quaternion, gyro and
  // accelerometer (None: identity, zeros), the replies in the joints' frame (a temperature not
  // known, NaN, sent as 0), the kept fault bits.
  py::bytes encode(int flags, int64_t seq, double t_s, py::object quat, py::object gyro, py::object accel, In position,
                   In velocity, In torque, In temperature) {
    check(position.size(), "position"), check(velocity.size(), "velocity"), check(torque.size(), "torque");
    check(temperature.size(), "temperature");
    std::string out(static_cast<size_t>(size()), '\0');
    auto* p = reinterpret_cast<uint8_t*>(&out[0]);
    p[0] = static_cast<uint8_t>(version_), p[1] = static_cast<uint8_t>(kind_);
    const uint16_t f16 = static_cast<uint16_t>(flags & 0xFFFF);
    const uint32_t s32 = static_cast<uint32_t>(seq & 0xFFFFFFFF);
    std::memcpy(p + 2, &f16, 2), std::memcpy(p + 4, &s32, 4), std::memcpy(p + 8, &t_s, 8);  // little-endian hosts
    floats_.resize(10 + 4 * n_);
    double* f = floats_.data();
    put(f, quat, 4, 1.0), put(f + 4, gyro, 3, 0.0), put(f + 7, accel, 3, 0.0);
    double* q = f + 10;
    double* dq = q + n_;
    double* tau = dq + n_;
    double* temp = tau + n_;
    for (int i = 0; i < n_; ++i) {
      const double d = direction_[i];
      q[i] = (position.data()[i] - offset_[i]) * d;
      dq[i] = velocity.data()[i] * d;
      tau[i] = torque.data()[i] * d;
      const double t = temperature.data()[i];
      temp[i] = std::isnan(t) ? 0.0 : t;
    }
    std::memcpy(p + kHeader, f, 8 * floats_.size());
    uint8_t* b = p + kHeader + 8 * (10 + 4 * n_);
    for (int i = 0; i < n_; ++i) {
      const uint16_t v = static_cast<uint16_t>(bits_[i]);
      std::memcpy(b + 2 * i, &v, 2);
    }
    return py::bytes(out);
  }

 private:
  static constexpr int kHeader = 16;  // "<BBHId": version, kind, flags, seq, t_s

  void check(py::ssize_t size, const char* name) const {
    if (size != n_) throw std::invalid_argument(std::string(name) + ": expected one value a joint");
  }

  // `count` floats of a sequence (None: the first `first` then zeros).
  static void put(double* at, const py::object& values, int count, double first) {
    if (values.is_none()) {
      at[0] = first;
      for (int i = 1; i < count; ++i) at[i] = 0.0;
      return;
    }
    auto seq = values.cast<py::sequence>();
    if (static_cast<int>(seq.size()) != count) throw std::invalid_argument("an IMU vector of the wrong length");
    for (int i = 0; i < count; ++i) at[i] = seq[i].cast<double>();
  }

  static double monotonic() {  // Python's time.monotonic()
    timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return static_cast<double>(ts.tv_sec) + 1e-9 * static_cast<double>(ts.tv_nsec);
  }

  int n_ = 0, version_ = 1, kind_ = 1, hot_ = 0, silent_ = 0;
  std::vector<double> direction_, offset_, floats_;
  std::vector<int64_t> bits_;
};

inline void bind(py::module_& m) {
  py::class_<State>(m, "BridgeState", "The bridge's fault bits and state message (bridge_state.hpp)")
      .def(py::init<In, In, int, int, int, int>(), py::arg("direction"), py::arg("zero_offset"), py::arg("version"),
           py::arg("kind"), py::arg("hot"), py::arg("silent"))
      .def_property_readonly("size", &State::size)
      .def("fault_bits", &State::fault_bits, py::arg("faults"), py::arg("temperature"), py::arg("unanswered_since"),
           py::arg("over_temperature_c"), py::arg("reply_timeout_s"))
      .def("set_bits", &State::set_bits, py::arg("bits"))
      .def("bits", &State::bits)
      .def("encode", &State::encode, py::arg("flags"), py::arg("seq"), py::arg("t_s"), py::arg("quat"), py::arg("gyro"),
           py::arg("accel"), py::arg("position"), py::arg("velocity"), py::arg("torque"), py::arg("temperature"));
}

}  // namespace bridge
