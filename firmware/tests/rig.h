// Test rig: a simulated robot (clock, valves, e-stop, serial, sensors) behind the Hal
// interface, and a Controller on top of it. Header-only, shared by every host test.
#ifndef SOFTTWIN_TESTS_RIG_H
#define SOFTTWIN_TESTS_RIG_H

#include <cstdint>
#include <cstdio>
#include <deque>
#include <string>
#include <vector>

#include "softtwin/config.h"
#include "softtwin/controller.h"
#include "softtwin/crc16.h"
#include "softtwin/frame.h"
#include "softtwin/hal.h"

namespace softtwin {
namespace test {

constexpr uint8_t N = config::TOTAL_ACTUATORS;

// "BODY" -> "BODY*XXXX\n"
inline std::string seal(const std::string& body, const std::string& end = "\n") {
  char crc[8];
  std::snprintf(crc, sizeof crc, "*%04X", crc16(body.data(), body.size()));
  return body + crc + end;
}

// One frame the firmware sent, split into words (verb, seq, fields...).
struct Sent {
  std::string line;  // without LF
  std::vector<std::string> words;
  const std::string& verb() const { return words.at(0); }
  long num(size_t i) const { return std::stol(words.at(i)); }
};

class FakeHal : public Hal {
 public:
  uint32_t now = 0;
  bool estop = false;
  uint16_t room = 4096;
  std::deque<uint8_t> rx;
  std::string tx;
  // Physical outputs, as a driver would set them (close first, then open).
  bool inflate_pin[N] = {};
  bool vent_pin[N] = {};
  uint32_t both_open_events = 0;
  uint32_t valve_writes = 0;
  // Sensors: scripted TOF results, fixed IMU answers.
  std::deque<TofSample> tof[config::MODULES];
  bool imu_present[config::MODULES];
  int16_t imu_roll = 0, imu_pitch = 0;
  bool fault_led = false;

  FakeHal() {
    for (uint8_t m = 0; m < config::MODULES; ++m) imu_present[m] = true;
  }

  uint32_t millis() override { return now; }
  void set_actuator(uint8_t a, ValveState s) override {
    ++valve_writes;
    if (s != ValveState::INFLATE) inflate_pin[a] = false;
    if (s != ValveState::VENT) vent_pin[a] = false;
    if (s == ValveState::INFLATE) inflate_pin[a] = true;
    if (s == ValveState::VENT) vent_pin[a] = true;
    if (inflate_pin[a] && vent_pin[a]) ++both_open_events;
  }
  bool estop_pressed() override { return estop; }
  int16_t read_byte() override {
    if (rx.empty()) return -1;
    uint8_t c = rx.front();
    rx.pop_front();
    return c;
  }
  uint16_t tx_room() override { return room; }
  void write(const char* data, uint8_t len) override { tx.append(data, len); }
  bool poll_tof(uint8_t m, TofSample& out) override {
    if (tof[m].empty() || static_cast<int32_t>(now - tof[m].front().t_ms) < 0) return false;
    out = tof[m].front();
    tof[m].pop_front();
    return true;
  }
  bool read_imu(uint8_t m, ImuSample& out) override {
    out = imu_present[m] ? ImuSample{now, imu_roll, imu_pitch, 3, IMU_OK}
                         : ImuSample{now, 0, 0, 0, IMU_NO_SENSOR};
    return true;
  }
  void fault_indicator(bool on) override { fault_led = on; }

  bool any_pin_open() const {
    for (uint8_t i = 0; i < N; ++i) {
      if (inflate_pin[i] || vent_pin[i]) return true;
    }
    return false;
  }
};

class Rig {
 public:
  FakeHal hal;
  Controller fw{hal};
  size_t read_pos = 0;

  explicit Rig(uint32_t t0_ms = 1000, bool boot = true) {
    hal.now = t0_ms;
    if (boot) fw.begin(ResetCause::POWER);
  }

  void send_raw(const std::string& bytes) { hal.rx.insert(hal.rx.end(), bytes.begin(), bytes.end()); }
  void send(const std::string& body) { send_raw(seal(body)); }

  // Runs the loop for `ms` of simulated time, one step per `period_ms`.
  void run(uint32_t ms, uint32_t period_ms = 1) {
    for (uint32_t t = 0; t < ms; t += period_ms) {
      hal.now += period_ms;
      fw.step();
    }
  }
  void step() { fw.step(); }
  // Like run(), with a heartbeat every 100 ms so the watchdog stays fed.
  void run_fed(uint32_t ms, uint32_t period_ms = 1) {
    for (uint32_t t = 0; t < ms; t += period_ms) {
      if (t % 100 == 0) send("HB 1");
      hal.now += period_ms;
      fw.step();
    }
  }

  // Frames sent since the last call. Every one must itself be a valid frame.
  std::vector<Sent> take() {
    std::vector<Sent> out;
    while (true) {
      size_t lf = hal.tx.find('\n', read_pos);
      if (lf == std::string::npos) break;
      Sent s;
      s.line = hal.tx.substr(read_pos, lf - read_pos);
      read_pos = lf + 1;
      Frame f;
      LineError e = parse_line(s.line.data(), s.line.size(), f);
      if (e != LineError::NONE) {
        std::fprintf(stderr, "firmware sent an invalid frame (%s): %s\n", line_error_name(e),
                     s.line.c_str());
        std::abort();
      }
      std::string body = s.line.substr(0, s.line.rfind('*'));
      size_t start = 0;
      while (true) {
        size_t sp = body.find(' ', start);
        s.words.push_back(body.substr(start, sp - start));
        if (sp == std::string::npos) break;
        start = sp + 1;
      }
      out.push_back(s);
    }
    return out;
  }

  // Answers (VER/ACK/NAK) among the frames sent since the last take().
  std::vector<Sent> answers() {
    std::vector<Sent> out;
    for (auto& s : take()) {
      if (s.verb() == "VER" || s.verb() == "ACK" || s.verb() == "NAK") out.push_back(s);
    }
    return out;
  }

  // Sends one command, steps once, returns the answer in the vectors' notation:
  // "ACK", "NAK REASON", "VER" or "NONE".
  std::string command(const std::string& body) {
    return command_raw(seal(body));
  }
  std::string command_raw(const std::string& line) {
    take();
    send_raw(line);
    do {  // a step takes at most RX_BYTES_PER_STEP bytes
      hal.now += 1;
      fw.step();
    } while (!hal.rx.empty());
    auto a = answers();
    if (a.empty()) return "NONE";
    if (a.size() > 1) return "MANY";
    if (a[0].verb() == "NAK") return "NAK " + a[0].words.at(3);
    return a[0].verb();
  }

  std::string valves() {
    std::string v;
    for (uint8_t i = 0; i < N; ++i) {
      ValveState s = fw.valves().state(i);
      v += s == ValveState::INFLATE ? 'I' : s == ValveState::VENT ? 'V' : '-';
    }
    return v;
  }
};

}  // namespace test
}  // namespace softtwin

#endif
