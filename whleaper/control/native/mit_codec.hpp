// The MIT motor frames (whleaper/devices/mit_can.py, the layout in its docstring) coded for several
// motors in one call, in the records that go on the wire: bare 8-byte frames, SocketCAN's can_frame
// (16 bytes) or canfd_frame (72 bytes). The same clamps and rounding (to nearest, ties to even) as
// the Python codec, which stays the reference (tests/test_mit_codec.py compares the two). Included
// by tick.cpp: one compiled module, one build.
#pragma once

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <arpa/inet.h>
#include <netinet/in.h>
#include <sys/socket.h>
#include <time.h>

#include <cerrno>
#include <array>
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
    for (py::ssize_t f = 0; f < k; ++f)
      if (rows.data()[f] < 0 || rows.data()[f] >= n_) throw std::out_of_range("row " + std::to_string(rows.data()[f]));
    if (ids.size() < n_) throw std::invalid_argument("ids: one CAN id a motor");
    std::string out(static_cast<size_t>(k * record), '\0');
    if (!encode_into(reinterpret_cast<uint8_t*>(&out[0]), v, rows.data(), static_cast<size_t>(k), ids.data(), record))
      return py::none();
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
    Replies out = replies_into(position, velocity, torque, temperature, faults, replies, last_reply_t, unanswered_since);
    char* buf;
    py::ssize_t len;
    PYBIND11_BYTES_AS_STRING_AND_SIZE(block.ptr(), &buf, &len);
    py::list errors;
    if (len % record) return py::make_tuple(0, 1, errors);
    std::vector<uint32_t> error_ids;
    int bad = 0;
    const int decoded = decode_block(reinterpret_cast<const uint8_t*>(buf), len, record, row_of_id.data(), out, now,
                                     error_ids, bad);
    for (uint32_t id : error_ids) errors.append(id);
    return py::make_tuple(decoded, bad, errors);
  }

  // The bus arrays a reply is decoded into (checked writable, contiguous, the motors' length).
  struct Replies {
    double *pos, *vel, *trq, *tmp, *last, *since;
    int64_t *flt, *cnt;
  };

  Replies replies_into(py::array& position, py::array& velocity, py::array& torque, py::array& temperature,
                       py::array& faults, py::array& replies, py::array& last_reply_t,
                       py::array& unanswered_since) const {
    return Replies{writable<double>(position, "position", n_), writable<double>(velocity, "velocity", n_),
                   writable<double>(torque, "torque", n_), writable<double>(temperature, "temperature", n_),
                   writable<double>(last_reply_t, "last_reply_t", n_),
                   writable<double>(unanswered_since, "unanswered_since", n_), writable<int64_t>(faults, "faults", n_),
                   writable<int64_t>(replies, "replies", n_)};
  }

  // Decodes `len` bytes of whole records into `out` (see decode_replies); error frames' ids go to
  // `errors`, records that are no reply of a known motor to `bad`. Returns the replies decoded.
  int decode_block(const uint8_t* buf, py::ssize_t len, int record, const int64_t* row_of_id, const Replies& out,
                   double now, std::vector<uint32_t>& errors, int& bad) const {
    int decoded = 0;
    for (py::ssize_t off = 0; off + record <= len; off += record) {
      const uint8_t* at = buf + off;
      const uint8_t* d = at;
      if (record != 8) {
        uint32_t can_id;
        std::memcpy(&can_id, at, 4);
        if (can_id & kErrFlag) {
          errors.push_back(can_id);
          continue;
        }
        if (at[4] != 8) {
          ++bad;
          continue;
        }
        d = at + 8;
      }
      const int64_t r = row_of_id[d[0]];
      if (r < 0 || r >= n_) {
        ++bad;
        continue;
      }
      const double* lo = &lo_[r * kFields];
      const double* st = &step_[r * kFields];
      out.pos[r] = lo[0] + ((d[1] << 8) | d[2]) * st[0];
      out.vel[r] = lo[1] + ((d[3] << 4) | (d[4] >> 4)) * st[1];
      out.trq[r] = lo[4] + (((d[4] & 0xF) << 8) | d[5]) * st[4];
      out.tmp[r] = static_cast<double>(d[6]) - kTemperatureOffset;
      out.flt[r] = d[7];
      out.cnt[r] += 1;
      out.last[r] = now;
      out.since[r] = INFINITY;
      ++decoded;
    }
    return decoded;
  }

  // One command per motor in `rows` coded as records (see encode_commands) into `at`; false if a
  // value is not finite.
  bool encode_into(uint8_t* at, const double* const v[kFields], const int64_t* rows, size_t k, const int64_t* ids,
                   int record) const {
    for (size_t f = 0; f < k; ++f, at += record) {
      const int64_t r = rows[f];
      uint32_t u[kFields];
      for (int j = 0; j < kFields; ++j) {
        const double x = v[j][r];
        if (!std::isfinite(x)) return false;
        const int i = r * kFields + j;
        const double c = std::fmin(std::fmax(x, lo_[i]), hi_[i]);
        u[j] = static_cast<uint32_t>(std::nearbyint((c - lo_[i]) * scale_[i]));
      }
      uint8_t* d = record_header(at, record, static_cast<uint32_t>(ids[r]));
      d[0] = u[0] >> 8, d[1] = u[0] & 0xFF, d[2] = u[1] >> 4, d[3] = ((u[1] & 0xF) << 4) | (u[2] >> 8);
      d[4] = u[2] & 0xFF, d[5] = u[3] >> 4, d[6] = ((u[3] & 0xF) << 4) | (u[4] >> 8), d[7] = u[4] & 0xFF;
    }
    return true;
  }

 private:
  int n_ = 0;
  std::vector<double> lo_, hi_, scale_, step_;
};

// The motors' CAN wires driven from here: a tick's commands coded and sent, a wire's arrivals
// received and decoded, each in one call with no Python object a frame. A wire is a datagram
// socket (the emulated wire, services/hardware/canbus.py UdpCanBus: SocketCAN records, a burst of
// them a datagram) given as its file descriptor, the loopback port of its peer, its record size
// (16 classic, 72 FD) and its motors' rows. The sockets stay owned (and closed) by Python.
class CanWires {
 public:
  static constexpr int kBurst = 64;        // records in a datagram at most (UdpCanBus.BURST_MAX)
  static constexpr int kMaxDatagrams = 16;  // a receive takes this many datagrams a wire at most

  CanWires(const Codec& codec, const py::list& wires, Rows row_of_id, Rows ids) : codec_(codec) {
    if (row_of_id.size() != 256) throw std::invalid_argument("row_of_id: expected 256 entries");
    if (ids.size() != codec.size()) throw std::invalid_argument("ids: one CAN id a motor");
    lut_.assign(row_of_id.data(), row_of_id.data() + 256);
    ids_.assign(ids.data(), ids.data() + ids.size());
    for (const auto& item : wires) {
      auto t = item.cast<py::tuple>();
      Wire w;
      w.fd = t[0].cast<int>();
      const int port = t[1].cast<int>();
      w.record = t[2].cast<int>();
      check_record(w.record);
      if (w.record == 8) throw std::invalid_argument("a wire carries SocketCAN records (16 or 72 bytes)");
      for (int64_t r : t[3].cast<std::vector<int64_t>>()) {
        if (r < 0 || r >= codec.size()) throw std::out_of_range("row " + std::to_string(r));
        w.rows.push_back(r);
      }
      std::memset(&w.peer, 0, sizeof w.peer);
      w.peer.sin_family = AF_INET;
      w.peer.sin_port = htons(static_cast<uint16_t>(port));
      w.peer.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
      wires_.push_back(std::move(w));
    }
    buf_.resize(static_cast<size_t>(kBurst) * 72);
  }

  // Every record that has arrived on each wire (at most kMaxDatagrams datagrams a wire), decoded
  // into the bus arrays as Codec.decode_replies. Returns (decoded, bad, dropped datagrams, error
  // frames as (wire, id) pairs); a datagram that is no whole number of records is dropped.
  py::tuple receive(py::array position, py::array velocity, py::array torque, py::array temperature,
                    py::array faults, py::array replies, py::array last_reply_t, py::array unanswered_since) {
    const Codec::Replies out =
        codec_.replies_into(position, velocity, torque, temperature, faults, replies, last_reply_t, unanswered_since);
    const double now = monotonic();
    int decoded = 0, bad = 0, dropped = 0;
    py::list errors;
    for (size_t w = 0; w < wires_.size(); ++w) {
      const Wire& wire = wires_[w];
      for (int k = 0; k < kMaxDatagrams; ++k) {
        const ssize_t got = ::recv(wire.fd, buf_.data(), buf_.size(), MSG_DONTWAIT);
        if (got < 0) {
          if (errno == EINTR) continue;
          break;  // EAGAIN: nothing more (any other error: as nothing, the silence watch tells it)
        }
        if (got == 0 || got % wire.record) {
          ++dropped;
          continue;
        }
        error_ids_.clear();
        decoded += codec_.decode_block(buf_.data(), got, wire.record, lut_.data(), out, now, error_ids_, bad);
        for (uint32_t id : error_ids_) errors.append(py::make_tuple(w, id));
      }
    }
    return py::make_tuple(decoded, bad, dropped, errors);
  }

  // One command per motor (arrays in the motors' order) coded and sent, each wire's records in one
  // datagram, then the reply bookkeeping of MotorBus.send_all: every motor sent at `now`; one that
  // has not replied since its last command counts a late reply, the others start waiting now.
  // Returns (frames sent, frames lost: the socket refused them), or None if a value is not finite
  // (nothing sent).
  py::object send(In q, In dq, In kp, In kd, In tau, py::array last_sent_t, py::array unanswered_since,
                  py::array late_replies) {
    const int n = codec_.size();
    const In* arrays[kFields] = {&q, &dq, &kp, &kd, &tau};
    for (const In* a : arrays)
      if (a->size() < n) throw std::invalid_argument("command arrays: expected one value per motor");
    double* last = writable<double>(last_sent_t, "last_sent_t", n);
    double* since = writable<double>(unanswered_since, "unanswered_since", n);
    int64_t* late = writable<int64_t>(late_replies, "late_replies", n);
    const double* v[kFields] = {q.data(), dq.data(), kp.data(), kd.data(), tau.data()};
    blocks_.resize(wires_.size());
    for (size_t w = 0; w < wires_.size(); ++w) {  // every wire coded before any frame goes
      const Wire& wire = wires_[w];
      blocks_[w].resize(wire.rows.size() * wire.record);
      if (!codec_.encode_into(blocks_[w].data(), v, wire.rows.data(), wire.rows.size(), ids_.data(), wire.record))
        return py::none();
    }
    int sent = 0, lost = 0;
    for (size_t w = 0; w < wires_.size(); ++w) {
      const Wire& wire = wires_[w];
      const size_t step = static_cast<size_t>(kBurst) * wire.record;
      for (size_t start = 0; start < blocks_[w].size(); start += step) {
        const size_t len = std::min(step, blocks_[w].size() - start);
        const int frames = static_cast<int>(len / wire.record);
        ssize_t put;
        do {
          put = ::sendto(wire.fd, blocks_[w].data() + start, len, MSG_DONTWAIT,
                         reinterpret_cast<const sockaddr*>(&wire.peer), sizeof wire.peer);
        } while (put < 0 && errno == EINTR);
        (put == static_cast<ssize_t>(len) ? sent : lost) += frames;
      }
    }
    const double now = monotonic();
    for (int r = 0; r < n; ++r) {
      last[r] = now;
      if (since[r] != INFINITY)
        late[r] += 1;
      else
        since[r] = now;
    }
    return py::make_tuple(sent, lost);
  }

  int wires() const { return static_cast<int>(wires_.size()); }

 private:
  struct Wire {
    int fd = -1;
    sockaddr_in peer{};
    int record = 16;
    std::vector<int64_t> rows;
  };

  static double monotonic() {  // Python's time.monotonic()
    timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return static_cast<double>(ts.tv_sec) + 1e-9 * static_cast<double>(ts.tv_nsec);
  }

  Codec codec_;
  std::vector<Wire> wires_;
  std::vector<int64_t> lut_, ids_;
  std::vector<uint8_t> buf_;
  std::vector<std::vector<uint8_t>> blocks_;
  std::vector<uint32_t> error_ids_;
};

// The legs' EtherCAT process images (whleaper/devices/ethercat_pdo.py: outputs 44 bytes, inputs 51)
// built and read here for a tick's commands and replies: the output image of each slave from the
// commands' 8-byte frames, and the replies of each slave's input image decoded into the bus's
// arrays where a slot's reply counter moved (the first inputs after a reset: the counters'
// baseline). The Python path (services/hardware/ethercat.py) stays the reference:
// tests/test_ethercat.py runs the bus on both.
class PdoImages {
 public:
  static constexpr int kSlots = 5, kOut = 44, kIn = 51;

  // slots: for each slave, the bus rows of its slots 1-5 in order (fewer: the rest unused).
  PdoImages(const Codec& codec, const std::vector<std::vector<int64_t>>& slots, Rows row_of_id)
      : codec_(codec), slots_(slots) {
    if (row_of_id.size() != 256) throw std::invalid_argument("row_of_id: expected 256 entries");
    lut_.assign(row_of_id.data(), row_of_id.data() + 256);
    for (const auto& rows : slots_) {
      if (rows.size() > kSlots) throw std::invalid_argument("at most five motors a slave");
      for (int64_t r : rows)
        if (r < 0 || r >= codec.size()) throw std::out_of_range("row " + std::to_string(r));
    }
    counts_.assign(slots_.size(), std::array<uint8_t, kSlots>{});
    baseline_.assign(slots_.size(), false);
  }

  // Each slave's output image: `frames` (the motors' 8-byte frames in row order, as
  // Codec.encode_commands with record 8) in its slots with their send bits, or None: no frame
  // (send mask 0, zeros). Control: CAN enabled.
  py::list outputs(py::object frames, int sequence) const {
    const uint8_t* block = nullptr;
    if (!frames.is_none()) {
      char* buf;
      py::ssize_t len;
      PYBIND11_BYTES_AS_STRING_AND_SIZE(frames.ptr(), &buf, &len);
      if (len != 8 * codec_.size()) throw std::invalid_argument("frames: one 8-byte frame a motor");
      block = reinterpret_cast<const uint8_t*>(buf);
    }
    py::list out;
    for (const auto& rows : slots_) {
      std::string image(kOut, '\0');
      auto* p = reinterpret_cast<uint8_t*>(&image[0]);
      p[0] = sequence & 0xFF, p[1] = (sequence >> 8) & 0xFF, p[3] = 0x01;
      if (block) {
        for (size_t k = 0; k < rows.size(); ++k) {
          p[2] |= 1 << k;
          std::memcpy(p + 4 + 8 * k, block + 8 * rows[k], 8);
        }
      }
      out.append(py::bytes(image));
    }
    return out;
  }

  // Reads every slave's input image (bytes each): the replies whose counter moved decoded into
  // the bus arrays as Codec.decode_replies (now: this call's time). Returns (decoded, bad, each
  // slave's status byte or None where its image was not 51 bytes).
  py::tuple inputs(const py::list& images, py::array position, py::array velocity, py::array torque,
                   py::array temperature, py::array faults, py::array replies, py::array last_reply_t,
                   py::array unanswered_since) {
    if (images.size() != slots_.size()) throw std::invalid_argument("images: one a slave");
    const Codec::Replies out =
        codec_.replies_into(position, velocity, torque, temperature, faults, replies, last_reply_t, unanswered_since);
    timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    const double now = static_cast<double>(ts.tv_sec) + 1e-9 * static_cast<double>(ts.tv_nsec);
    int decoded = 0, bad = 0;
    py::list statuses;
    for (size_t s = 0; s < slots_.size(); ++s) {
      py::handle item = images[s];
      char* buf;
      py::ssize_t len;
      if (!PyBytes_Check(item.ptr()) || PyBytes_AsStringAndSize(item.ptr(), &buf, &len) != 0 || len != kIn) {
        PyErr_Clear();
        ++bad;
        statuses.append(py::none());
        continue;
      }
      const auto* p = reinterpret_cast<const uint8_t*>(buf);
      statuses.append(p[2]);
      for (int k = 0; k < kSlots; ++k) {
        const uint8_t count = p[6 + 9 * k];
        const bool moved = baseline_[s] && count != counts_[s][k];
        counts_[s][k] = count;
        if (moved) decoded += codec_.decode_block(p + 7 + 9 * k, 8, 8, lut_.data(), out, now, errors_, bad);
      }
      baseline_[s] = true;
    }
    return py::make_tuple(decoded, bad, statuses);
  }

  // Slave `pos`'s counters restart (it was brought back): its next inputs are a new baseline.
  void reset(int pos) {
    if (pos < 0 || pos >= static_cast<int>(slots_.size())) throw std::out_of_range("slave " + std::to_string(pos));
    baseline_[pos] = false;
  }

 private:
  Codec codec_;
  std::vector<std::vector<int64_t>> slots_;
  std::vector<int64_t> lut_;
  std::vector<std::array<uint8_t, kSlots>> counts_;
  std::vector<bool> baseline_;
  std::vector<uint32_t> errors_;  // (a bare frame carries no error flag)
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
  py::class_<CanWires>(m, "CanWires", "The motors' CAN wires: a tick's frames sent and received in one call each")
      .def(py::init<const Codec&, const py::list&, Rows, Rows>(), py::arg("codec"), py::arg("wires"),
           py::arg("row_of_id"), py::arg("ids"))
      .def_property_readonly("wires", &CanWires::wires)
      .def("receive", &CanWires::receive, py::arg("position"), py::arg("velocity"), py::arg("torque"),
           py::arg("temperature"), py::arg("faults"), py::arg("replies"), py::arg("last_reply_t"),
           py::arg("unanswered_since"))
      .def("send", &CanWires::send, py::arg("q"), py::arg("dq"), py::arg("kp"), py::arg("kd"), py::arg("tau"),
           py::arg("last_sent_t"), py::arg("unanswered_since"), py::arg("late_replies"));
  py::class_<PdoImages>(m, "PdoImages", "The legs' EtherCAT process images built and read in one call each")
      .def(py::init<const Codec&, const std::vector<std::vector<int64_t>>&, Rows>(), py::arg("codec"),
           py::arg("slots"), py::arg("row_of_id"))
      .def("outputs", &PdoImages::outputs, py::arg("frames"), py::arg("sequence"))
      .def("inputs", &PdoImages::inputs, py::arg("images"), py::arg("position"), py::arg("velocity"),
           py::arg("torque"), py::arg("temperature"), py::arg("faults"), py::arg("replies"), py::arg("last_reply_t"),
           py::arg("unanswered_since"))
      .def("reset", &PdoImages::reset, py::arg("pos"));
}

}  // namespace mit
