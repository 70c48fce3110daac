// The MIT motor frames (whleaper/devices/mit_can.py, the layout in its docstring) coded for several
// motors in one call, in the records that go on the wire: bare 8-byte frames, SocketCAN's can_frame
// (16 bytes) or canfd_frame (72 bytes). The same clamps and rounding (to nearest, ties to even) as
// the Python codec, which stays the reference (tests/test_mit_codec.py compares the two). Included
// by tick.cpp: one compiled module, one build.
#pragma once

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <cmath>
#include <cstdint>
#include <cstring>
#include <stdexcept>
#include <string>
#include <vector>

namespace mit {
namespace py = pybind11;

constexpr int kFields = 5;  // position, velocity, kp, kd, torque
constexpr int kTop[kFields] = {(1 << 16) - 1, (1 << 12) - 1, (1 << 12) - 1, (1 << 12) - 1, (1 << 12) - 1};
constexpr uint32_t kErrFlag = 0x20000000u;  // SocketCAN's CAN_ERR_FLAG
constexpr uint8_t kBrs = 0x01;              // canfd_frame.flags: bit rate switch
constexpr int kTemperatureOffset = 40;

using In = py::array_t<double, py::array::c_style | py::array::forcecast>;
using Rows = py::array_t<int64_t, py::array::c_style | py::array::forcecast>;

inline void check_record(int record) {
  if (record != 8 && record != 16 && record != 72)
    throw std::invalid_argument("record size " + std::to_string(record) + ": expected 8, 16 or 72");
}

// Writes one record's header (id, length 8, flags) and returns where its 8 data bytes go.
inline uint8_t* record_header(uint8_t* at, int record, uint32_t can_id) {
  if (record == 8) return at;
  std::memset(at, 0, record);
  std::memcpy(at, &can_id, 4);  // little-endian hosts (x86-64, aarch64), as SocketCAN's struct
  at[4] = 8;
  if (record == 72) at[5] = kBrs;
  return at + 8;
}

template <typename T>
T* writable(py::array& a, const char* name, py::ssize_t n) {
  if (!py::isinstance<py::array_t<T>>(a) || !(a.flags() & py::array::c_style) || !a.writeable() || a.ndim() != 1 ||
      a.shape(0) < n)
    throw std::invalid_argument(std::string(name) + ": expected a writable contiguous 1-d array of the motors' length");
  return static_cast<T*>(a.mutable_data());
}

class Codec {
 public:
  // lo, hi: (n, 5) each motor's range of position, velocity, kp, kd, torque.
  Codec(In lo, In hi) {
    if (lo.ndim() != 2 || lo.shape(1) != kFields || hi.ndim() != 2 || hi.shape(0) != lo.shape(0) ||
        hi.shape(1) != kFields)
      throw std::invalid_argument("lo, hi: expected (n, 5) arrays");
    n_ = static_cast<int>(lo.shape(0));
    lo_.assign(lo.data(), lo.data() + n_ * kFields);
    hi_.assign(hi.data(), hi.data() + n_ * kFields);
    scale_.resize(n_ * kFields);
    step_.resize(n_ * kFields);
    for (int i = 0; i < n_ * kFields; ++i) {
      double span = hi_[i] - lo_[i];
      if (!(span > 0.0)) throw std::invalid_argument("a motor range is empty");
      scale_[i] = kTop[i % kFields] / span;
      step_[i] = span / kTop[i % kFields];
    }
  }

  int size() const { return n_; }

  // Command frames for the motors in `rows` (each given as its position in the arrays), one record
  // each with the id `ids[row]`; None if a value is not finite (nothing coded).
  py::object encode_commands(In q, In dq, In kp, In kd, In tau, Rows rows, Rows ids, int record) const {
    check_record(record);
    const double* v[kFields] = {q.data(), dq.data(), kp.data(), kd.data(), tau.data()};
    const In* arrays[kFields] = {&q, &dq, &kp, &kd, &tau};
    for (const In* a : arrays)
      if (a->size() < n_) throw std::invalid_argument("command arrays: expected one value per motor");
    const py::ssize_t k = rows.size();
    std::string out(static_cast<size_t>(k * record), '\0');
    auto* at = reinterpret_cast<uint8_t*>(&out[0]);
    for (py::ssize_t f = 0; f < k; ++f, at += record) {
      const int64_t r = rows.data()[f];
      if (r < 0 || r >= n_) throw std::out_of_range("row " + std::to_string(r));
      uint32_t u[kFields];
      for (int j = 0; j < kFields; ++j) {
        const double x = v[j][r];
        if (!std::isfinite(x)) return py::none();
        const int i = r * kFields + j;
        const double c = std::fmin(std::fmax(x, lo_[i]), hi_[i]);
        u[j] = static_cast<uint32_t>(std::nearbyint((c - lo_[i]) * scale_[i]));
      }
      uint8_t* d = record_header(at, record, static_cast<uint32_t>(ids.data()[r]));
      d[0] = u[0] >> 8, d[1] = u[0] & 0xFF, d[2] = u[1] >> 4, d[3] = ((u[1] & 0xF) << 4) | (u[2] >> 8);
      d[4] = u[2] & 0xFF, d[5] = u[3] >> 4, d[6] = ((u[3] & 0xF) << 4) | (u[4] >> 8), d[7] = u[4] & 0xFF;
    }
    return py::bytes(out);
  }

  // The commands in 8-byte frames (concatenated), frame f with motor rows[f]'s ranges: a list of
  // (position, velocity, kp, kd, torque).
  py::list decode_commands(py::bytes frames, Rows rows) const {
    char* buf;
    py::ssize_t len;
    PYBIND11_BYTES_AS_STRING_AND_SIZE(frames.ptr(), &buf, &len);
    if (len != rows.size() * 8) throw std::invalid_argument("decode_commands: one 8-byte frame a row");
    py::list out(rows.size());
    for (py::ssize_t f = 0; f < rows.size(); ++f) {
      const auto* d = reinterpret_cast<const uint8_t*>(buf + 8 * f);
      const int64_t r = rows.data()[f];
      if (r < 0 || r >= n_) throw std::out_of_range("row " + std::to_string(r));
      const uint32_t u[kFields] = {static_cast<uint32_t>((d[0] << 8) | d[1]), static_cast<uint32_t>((d[2] << 4) | (d[3] >> 4)),
                                   static_cast<uint32_t>(((d[3] & 0xF) << 8) | d[4]),
                                   static_cast<uint32_t>((d[5] << 4) | (d[6] >> 4)),
                                   static_cast<uint32_t>(((d[6] & 0xF) << 8) | d[7])};
      const double* lo = &lo_[r * kFields];
      const double* sc = &scale_[r * kFields];
      out[f] = py::make_tuple(lo[0] + u[0] / sc[0], lo[1] + u[1] / sc[1], lo[2] + u[2] / sc[2], lo[3] + u[3] / sc[3],
                              lo[4] + u[4] / sc[4]);
    }
    return out;
  }

  // Reply frames of motors `rows` (their ids, positions … faults given per reply), each in a record
  // with the id `can_id`. Not-finite values code as 0 (as numpy's nan_to_num), then clamped.
  py::bytes encode_replies(Rows motor_ids, In position, In velocity, In torque, In temperature, Rows faults, Rows rows,
                           int record, uint32_t can_id) const {
    check_record(record);
    const py::ssize_t k = rows.size();
    if (motor_ids.size() < k || position.size() < k || velocity.size() < k || torque.size() < k ||
        temperature.size() < k || faults.size() < k)
      throw std::invalid_argument("encode_replies: one value a reply");
    std::string out(static_cast<size_t>(k * record), '\0');
    auto* at = reinterpret_cast<uint8_t*>(&out[0]);
    const double* v[3] = {position.data(), velocity.data(), torque.data()};
    constexpr int field[3] = {0, 1, 4};
    for (py::ssize_t f = 0; f < k; ++f, at += record) {
      const int64_t r = rows.data()[f];
      if (r < 0 || r >= n_) throw std::out_of_range("row " + std::to_string(r));
      uint32_t u[3];
      for (int j = 0; j < 3; ++j) {
        double x = v[j][f];
        if (std::isnan(x)) x = 0.0;
        const int i = r * kFields + field[j];
        const double c = std::fmin(std::fmax(x, lo_[i]), hi_[i]);
        u[j] = static_cast<uint32_t>(std::nearbyint((c - lo_[i]) * scale_[i]));
      }
      double t = std::nearbyint(temperature.data()[f] + kTemperatureOffset);
      t = std::isnan(t) ? 0.0 : std::fmin(std::fmax(t, 0.0), 255.0);
      uint8_t* d = record_header(at, record, can_id);
      d[0] = motor_ids.data()[f] & 0xFF, d[1] = u[0] >> 8, d[2] = u[0] & 0xFF, d[3] = u[1] >> 4;
      d[4] = ((u[1] & 0xF) << 4) | (u[2] >> 8), d[5] = u[2] & 0xFF, d[6] = static_cast<uint8_t>(t);
      d[7] = faults.data()[f] & 0xFF;
    }
    return py::bytes(out);
  }

  // Reply records as they came off the wire (`record` bytes each: 8, a bare frame; 16 or 72,
  // SocketCAN's), decoded into the motors' arrays in place, in order (a motor replying twice: the
  // later wins). A reply's motor is its first byte, looked up in `row_of_id` (256 entries, -1:
  // none). Each reply decoded marks its motor answered at `now` (unanswered_since = inf,
  // last_reply_t = now, replies + 1). Returns (decoded, bad, error frame ids): bad counts records
  // that are no 8-byte reply of a known motor, or a block that is no whole number of records.
  py::tuple decode_replies(py::bytes block, int record, Rows row_of_id, py::array position, py::array velocity,
                           py::array torque, py::array temperature, py::array faults, py::array replies,
                           py::array last_reply_t, py::array unanswered_since, double now) const {
    check_record(record);
    if (row_of_id.size() != 256) throw std::invalid_argument("row_of_id: expected 256 entries");
    double* pos = writable<double>(position, "position", n_);
    double* vel = writable<double>(velocity, "velocity", n_);
    double* trq = writable<double>(torque, "torque", n_);
    double* tmp = writable<double>(temperature, "temperature", n_);
    int64_t* flt = writable<int64_t>(faults, "faults", n_);
    int64_t* cnt = writable<int64_t>(replies, "replies", n_);
    double* last = writable<double>(last_reply_t, "last_reply_t", n_);
    double* since = writable<double>(unanswered_since, "unanswered_since", n_);
    char* buf;
    py::ssize_t len;
    PYBIND11_BYTES_AS_STRING_AND_SIZE(block.ptr(), &buf, &len);
    py::list errors;
    int decoded = 0, bad = 0;
    if (len % record) return py::make_tuple(0, 1, errors);
    for (py::ssize_t off = 0; off < len; off += record) {
      const auto* at = reinterpret_cast<const uint8_t*>(buf + off);
      const uint8_t* d = at;
      if (record != 8) {
        uint32_t can_id;
        std::memcpy(&can_id, at, 4);
        if (can_id & kErrFlag) {
          errors.append(can_id);
          continue;
        }
        if (at[4] != 8) {
          ++bad;
          continue;
        }
        d = at + 8;
      }
      const int64_t r = row_of_id.data()[d[0]];
      if (r < 0 || r >= n_) {
        ++bad;
        continue;
      }
      const double* lo = &lo_[r * kFields];
      const double* st = &step_[r * kFields];
      pos[r] = lo[0] + ((d[1] << 8) | d[2]) * st[0];
      vel[r] = lo[1] + ((d[3] << 4) | (d[4] >> 4)) * st[1];
      trq[r] = lo[4] + (((d[4] & 0xF) << 8) | d[5]) * st[4];
      tmp[r] = static_cast<double>(d[6]) - kTemperatureOffset;
      flt[r] = d[7];
      cnt[r] += 1;
      last[r] = now;
      since[r] = INFINITY;
      ++decoded;
    }
    return py::make_tuple(decoded, bad, errors);
  }

 private:
  int n_ = 0;
  std::vector<double> lo_, hi_, scale_, step_;
};

inline void bind(py::module_& m) {
  py::class_<Codec>(m, "MitCodec", "The MIT motor frames of several motors, coded in one call (mit_codec.hpp)")
      .def(py::init<In, In>(), py::arg("lo"), py::arg("hi"))
      .def_property_readonly("size", &Codec::size)
      .def("encode_commands", &Codec::encode_commands, py::arg("q"), py::arg("dq"), py::arg("kp"), py::arg("kd"),
           py::arg("tau"), py::arg("rows"), py::arg("ids"), py::arg("record"))
      .def("decode_commands", &Codec::decode_commands, py::arg("frames"), py::arg("rows"))
      .def("encode_replies", &Codec::encode_replies, py::arg("motor_ids"), py::arg("position"), py::arg("velocity"),
           py::arg("torque"), py::arg("temperature"), py::arg("faults"), py::arg("rows"), py::arg("record"),
           py::arg("can_id"))
      .def("decode_replies", &Codec::decode_replies, py::arg("block"), py::arg("record"), py::arg("row_of_id"),
           py::arg("position"), py::arg("velocity"), py::arg("torque"), py::arg("temperature"), py::arg("faults"),
           py::arg("replies"), py::arg("last_reply_t"), py::arg("unanswered_since"), py::arg("now"));
}

}  // namespace mit
