// The MIP byte stream of the IMU (MicroStrain 3DM-GX5), parsed and decoded here: what
// whleaper.devices.mip.MipParser and imu_sample do, with the same resynchronisation and the same
// counters, and services/hardware/imu.py MipImu.poll's keeping of the newest sample. The Python
// parser stays the reference (tests/test_mip.py holds this one to its packets and counters over
// random streams). One call reads the port's file descriptor and parses what came: no Python object
// a packet.
#pragma once

#include <pybind11/pybind11.h>
#include <unistd.h>

#include <array>
#include <cerrno>
#include <cstdint>
#include <cstring>
#include <vector>

namespace mip {
namespace py = pybind11;

constexpr uint8_t kSync1 = 0x75, kSync2 = 0x65;
constexpr size_t kHeader = 4;
constexpr uint8_t kSensorData = 0x80, kFilterData = 0x82, kFieldAck = 0xF1;
constexpr double kG = 9.80665;  // [m/s²] per g (mip.G)

// The fields of one data packet (whleaper.devices.mip.ImuSample): `has` says which came.
struct Sample {
  std::array<double, 3> accel{}, gyro{}, euler{}, filter_rate{};
  std::array<double, 4> quat{}, filter_quat{};
  uint32_t timestamp = 0;
  bool has_accel = false, has_gyro = false, has_quat = false, has_euler = false, has_timestamp = false;
  bool has_filter_quat = false, has_filter_rate = false, filter_quat_valid = false, filter_rate_valid = false;
};

inline double be_float(const uint8_t* p) {
  const uint32_t u = (uint32_t(p[0]) << 24) | (uint32_t(p[1]) << 16) | (uint32_t(p[2]) << 8) | p[3];
  float f;
  std::memcpy(&f, &u, 4);
  return static_cast<double>(f);
}

template <size_t N>
std::array<double, N> be_floats(const uint8_t* p, double scale = 1.0) {
  std::array<double, N> out{};
  for (size_t i = 0; i < N; ++i) out[i] = scale == 1.0 ? be_float(p + 4 * i) : scale * be_float(p + 4 * i);
  return out;
}

template <size_t N>
py::object tuple_or_none(bool has, const std::array<double, N>& v) {
  if (!has) return py::none();
  py::tuple t(N);
  for (size_t i = 0; i < N; ++i) t[i] = v[i];
  return std::move(t);
}

class Stream {
 public:
  explicit Stream(size_t max_buffer) : max_buffer_(max_buffer) {}

  // Reads what the (non-blocking) descriptor holds and parses it: see feed.
  py::tuple read(int fd) {
    uint8_t chunk[65536];
    ssize_t got;
    do got = ::read(fd, chunk, sizeof chunk);
    while (got < 0 && errno == EINTR);
    if (got <= 0) return py::make_tuple(0, py::list(), py::none());  // nothing came (EAGAIN), or an error
    return parse(chunk, static_cast<size_t>(got));
  }

  // Takes the bytes that arrived. Returns (new samples, acks, newest sample): the data packets
  // (0x80, 0x82) decoded, the newest valid one kept (a packet with a field of the wrong size
  // counted in field_errors, not kept); each other packet's first ack field as
  // (descriptor set, command, error); the newest sample as the 9 fields of ImuSample (None if no
  // new sample).
  py::tuple feed(py::bytes data) {
    char* p;
    py::ssize_t len;
    PYBIND11_BYTES_AS_STRING_AND_SIZE(data.ptr(), &p, &len);
    return parse(reinterpret_cast<const uint8_t*>(p), static_cast<size_t>(len));
  }

  // packets, garbage_bytes, checksum_errors, truncated, malformed, overflow_bytes, field_errors
  py::tuple counters() const {
    return py::make_tuple(packets_, garbage_, checksum_, truncated_, malformed_, overflow_, field_errors_);
  }

 private:
  py::tuple parse(const uint8_t* data, size_t len) {
    buf_.insert(buf_.end(), data, data + len);
    if (buf_.size() > max_buffer_) {
      const size_t drop = buf_.size() - max_buffer_;
      buf_.erase(buf_.begin(), buf_.begin() + static_cast<std::ptrdiff_t>(drop));
      overflow_ += drop;
    }
    int fresh = 0;
    py::list acks;
    size_t h = 0;  // the parser's start in buf_ (what is before it is consumed)
    while (true) {
      const size_t n = buf_.size() - h;
      const long start = find_sync(h, 0);
      if (start < 0) {  // keep a trailing first sync byte: its partner may come next
        const size_t keep = (n && buf_.back() == kSync1) ? 1 : 0;
        garbage_ += n - keep;
        h += n - keep;
        break;
      }
      if (start) {
        garbage_ += static_cast<size_t>(start);
        h += static_cast<size_t>(start);
      }
      const size_t left = buf_.size() - h;
      if (left < kHeader) break;
      const size_t total = kHeader + buf_[h + 3] + 2;
      if (left < total) break;
      if (!checksum_ok(h, total)) {  // resynchronise from the next sync inside it
        const long nxt = find_sync(h, 2);
        const bool inside = nxt > 0 && static_cast<size_t>(nxt) < total;
        if (inside && valid_at(h + static_cast<size_t>(nxt)))
          ++truncated_;
        else
          ++checksum_;
        h += inside ? static_cast<size_t>(nxt) : 2;
        continue;
      }
      const uint8_t set = buf_[h + 2];
      fields_.clear();
      const bool ok = split_fields(h + kHeader, total - kHeader - 2);
      h += total;
      if (!ok) {
        ++malformed_;
        continue;
      }
      ++packets_;
      if (set == kSensorData || set == kFilterData) {
        Sample s;
        if (decode(set, s)) {
          latest_ = s;
          ++fresh;
        } else {
          ++field_errors_;
        }
      } else {
        for (const auto& f : fields_)
          if (buf_[f.first - 1] == kFieldAck && f.second >= 2) {
            acks.append(py::make_tuple(set, buf_[f.first], buf_[f.first + 1]));
            break;
          }
      }
    }
    buf_.erase(buf_.begin(), buf_.begin() + static_cast<std::ptrdiff_t>(h));
    samples_ += fresh;
    return py::make_tuple(fresh, acks, fresh ? py::object(sample_tuple(latest_)) : py::object(py::none()));
  }

  // The offset from h + from of the next sync pair at or after it, or -1.
  long find_sync(size_t h, size_t from) const {
    for (size_t i = h + from; i + 1 < buf_.size(); ++i)
      if (buf_[i] == kSync1 && buf_[i + 1] == kSync2) return static_cast<long>(i - h);
    return -1;
  }

  bool checksum_ok(size_t at, size_t total) const {
    uint8_t a = 0, b = 0;
    for (size_t i = at; i < at + total - 2; ++i) {
      a = static_cast<uint8_t>(a + buf_[i]);
      b = static_cast<uint8_t>(b + a);
    }
    return buf_[at + total - 2] == a && buf_[at + total - 1] == b;
  }

  bool valid_at(size_t at) const {
    if (buf_.size() < at + kHeader) return false;
    const size_t total = kHeader + buf_[at + 3] + 2;
    if (buf_.size() < at + total) return false;
    return checksum_ok(at, total);
  }

  // The fields of a payload as (offset of the data, data length); false if they do not add up.
  bool split_fields(size_t at, size_t len) {
    size_t i = 0;
    while (i < len) {
      const size_t length = buf_[at + i];
      if (length < 2 || i + length > len) return false;
      fields_.emplace_back(at + i + 2, length - 2);
      i += length;
    }
    return true;
  }

  // mip.imu_sample: false if a known field has the wrong size.
  bool decode(uint8_t set, Sample& s) const {
    for (const auto& f : fields_) {
      const uint8_t d = buf_[f.first - 1];
      const uint8_t* p = buf_.data() + f.first;
      const size_t n = f.second;
      if (set == kSensorData) {
        if (d == 0x04) {
          if (n != 12) return false;
          s.accel = be_floats<3>(p, kG), s.has_accel = true;
        } else if (d == 0x05) {
          if (n != 12) return false;
          s.gyro = be_floats<3>(p), s.has_gyro = true;
        } else if (d == 0x0A) {
          if (n != 16) return false;
          s.quat = be_floats<4>(p), s.has_quat = true;
        } else if (d == 0x0C) {
          if (n != 12) return false;
          s.euler = be_floats<3>(p), s.has_euler = true;
        } else if (d == 0x0E) {
          if (n != 4) return false;
          s.timestamp = (uint32_t(p[0]) << 24) | (uint32_t(p[1]) << 16) | (uint32_t(p[2]) << 8) | p[3];
          s.has_timestamp = true;
        }
      } else {
        if (d == 0x03) {
          if (n != 18) return false;
          s.filter_quat = be_floats<4>(p), s.has_filter_quat = true;
          s.filter_quat_valid = ((p[16] << 8) | p[17]) != 0;
        } else if (d == 0x0E) {
          if (n != 14) return false;
          s.filter_rate = be_floats<3>(p), s.has_filter_rate = true;
          s.filter_rate_valid = ((p[12] << 8) | p[13]) != 0;
        }
      }
    }
    return true;
  }

  static py::tuple sample_tuple(const Sample& s) {
    return py::make_tuple(tuple_or_none(s.has_accel, s.accel), tuple_or_none(s.has_gyro, s.gyro),
                          tuple_or_none(s.has_quat, s.quat), tuple_or_none(s.has_euler, s.euler),
                          s.has_timestamp ? py::object(py::int_(s.timestamp)) : py::object(py::none()),
                          tuple_or_none(s.has_filter_quat, s.filter_quat), s.filter_quat_valid,
                          tuple_or_none(s.has_filter_rate, s.filter_rate), s.filter_rate_valid);
  }

  size_t max_buffer_;
  std::vector<uint8_t> buf_;
  std::vector<std::pair<size_t, size_t>> fields_;
  Sample latest_;
  uint64_t packets_ = 0, garbage_ = 0, checksum_ = 0, truncated_ = 0, malformed_ = 0, overflow_ = 0;
  uint64_t field_errors_ = 0, samples_ = 0;
};

inline void bind(py::module_& m) {
  py::class_<Stream>(m, "MipStream", "The IMU's MIP byte stream parsed and decoded (mip_stream.hpp)")
      .def(py::init<size_t>(), py::arg("max_buffer") = 64 * 1024)
      .def("read", &Stream::read, py::arg("fd"))
      .def("feed", &Stream::feed, py::arg("data"))
      .def_property_readonly("counters", &Stream::counters);
}

}  // namespace mip
