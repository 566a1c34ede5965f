#include "softtwin/controller.h"

#include <string.h>

namespace softtwin {

const char* reason_name(Reason r) {
  switch (r) {
    case Reason::NONE: return "";
    case Reason::UNKNOWN: return "UNKNOWN";
    case Reason::SYNTAX: return "SYNTAX";
    case Reason::RANGE: return "RANGE";
    case Reason::LIMIT: return "LIMIT";
    case Reason::FAULT: return "FAULT";
    case Reason::STALE: return "STALE";
  }
  return "";
}

namespace {

const char* reset_cause_name(ResetCause c) {
  switch (c) {
    case ResetCause::POWER: return "POWER";
    case ResetCause::EXT: return "EXT";
    case ResetCause::WDT: return "WDT";
    case ResetCause::BOD: return "BOD";
    case ResetCause::OTHER: return "OTHER";
  }
  return "OTHER";
}

bool verb_is(const Frame& f, const char* verb) { return strcmp(f.verb, verb) == 0; }

uint16_t telemetry_period_ms(uint8_t hz) { return static_cast<uint16_t>(1000u / hz); }

}  // namespace

Controller::Controller(Hal& hal)
    : hal_(hal),
      valves_(hal),
      tx_seq_(0),
      last_seq_(0),
      have_window_(false),
      last_answer_{ANSWER_NONE, Reason::NONE},
      last_rx_ms_(0),
      watchdog_tripped_(false),
      estop_latched_(false),
      estop_input_(false),
      rate_hz_(config::RATE_DEFAULT_HZ),
      next_telemetry_ms_(0),
      rx_bad_(0),
      tx_dropped_(0),
      executed_(0) {
  for (uint8_t m = 0; m < config::MODULES; ++m) {
    tof_status_[m] = TOF_NO_SENSOR;  // until a sensor says otherwise
    imu_status_[m] = IMU_NO_SENSOR;
    tof_last_ms_[m] = 0;
  }
}

void Controller::begin(ResetCause cause) {
  uint32_t now = hal_.millis();
  valves_.reset(now);
  last_rx_ms_ = now;
  next_telemetry_ms_ = now + telemetry_period_ms(rate_hz_);
  for (uint8_t m = 0; m < config::MODULES; ++m) tof_last_ms_[m] = now;
  out_.begin("BOOT", next_seq());
  out_.sp().str(config::FW_VERSION).sp().str(reset_cause_name(cause));
  send(out_, true);
}

void Controller::step() {
  uint32_t now = hal_.millis();
  valves_.update(now);  // pulses end on time, fills are current before any command

  bool pressed = hal_.estop_pressed();
  if (pressed && !estop_input_) estop(now);  // on the press, exactly like ESTOP
  estop_input_ = pressed;

  receive(now);

  if (!watchdog_tripped_ && now - last_rx_ms_ >= config::WATCHDOG_MS) {
    watchdog_tripped_ = true;
    valves_.close_all_but_estop();
  }

  sensors(now);
  telemetry(now);
  hal_.fault_indicator(faults() != 0);
}

uint16_t Controller::faults() const {
  uint16_t f = 0;
  if (estop_latched_) f |= FAULT_ESTOP;
  if (estop_input_) f |= FAULT_ESTOP_INPUT;
  if (watchdog_tripped_) f |= FAULT_WATCHDOG;
  for (uint8_t m = 0; m < config::MODULES; ++m) {
    if (tof_status_[m] != TOF_OK || imu_status_[m] != IMU_OK) f |= FAULT_SENSOR;
  }
  if (valves_.any_at_limit()) f |= FAULT_FILL_LIMIT;
  return f;
}

void Controller::receive(uint32_t now) {
  for (uint8_t n = 0; n < config::RX_BYTES_PER_STEP; ++n) {
    int16_t c = hal_.read_byte();
    if (c < 0) return;
    LineReader::Event e = reader_.feed(static_cast<uint8_t>(c), frame_);
    if (e == LineReader::DROPPED) {
      if (rx_bad_ != 0xFFFFFFFFu) ++rx_bad_;
    } else if (e == LineReader::FRAME) {
      handle(frame_, now);
    }
  }
}

void Controller::handle(const Frame& f, uint32_t now) {
  // Any valid frame, even one refused, proves the host is alive.
  last_rx_ms_ = now;
  watchdog_tripped_ = false;

  if (verb_is(f, "HB")) return;
  if (verb_is(f, "HELLO")) {
    if (f.nfields != 0) {
      answer(f.seq, Answer{ANSWER_NAK, Reason::SYNTAX});  // window unchanged
      return;
    }
    have_window_ = true;
    last_seq_ = f.seq;
    last_answer_ = Answer{ANSWER_NONE, Reason::NONE};  // its own seq is STALE from now on
    ++executed_;
    answer(f.seq, Answer{ANSWER_VER, Reason::NONE});
    return;
  }
  uint16_t d = static_cast<uint16_t>(f.seq - last_seq_);
  if (!have_window_ || d > 32767u || (d == 0 && last_answer_.kind == ANSWER_NONE)) {
    answer(f.seq, Answer{ANSWER_NAK, Reason::STALE});
    return;
  }
  if (d == 0) {
    answer(f.seq, last_answer_);  // duplicate: same answer, not executed again
    return;
  }
  Answer a = decide(f, now);
  last_seq_ = f.seq;
  last_answer_ = a;
  answer(f.seq, a);
}

Controller::Answer Controller::decide(const Frame& f, uint32_t now) {
  const Answer ack{ANSWER_ACK, Reason::NONE};
  bool inf = verb_is(f, "INF");
  if (inf || verb_is(f, "VNT")) {
    if (f.nfields != 3) return Answer{ANSWER_NAK, Reason::SYNTAX};
    int32_t v[3];
    const int32_t lo[3] = {1, 0, 1};
    const int32_t hi[3] = {config::MODULES, config::MAX_ACTUATORS, config::PULSE_MAX_MS};
    Reason worst = Reason::NONE;  // SYNTAX anywhere beats RANGE anywhere
    for (uint8_t i = 0; i < 3; ++i) {
      IntResult r = parse_int(f.field[i], f.field_len[i], lo[i], hi[i], v[i]);
      if (r == IntResult::SYNTAX) return Answer{ANSWER_NAK, Reason::SYNTAX};
      if (r == IntResult::RANGE) worst = Reason::RANGE;
    }
    if (worst != Reason::NONE) return Answer{ANSWER_NAK, worst};
    uint8_t module = static_cast<uint8_t>(v[0] - 1);
    if (v[1] >= config::ACTUATORS[module]) return Answer{ANSWER_NAK, Reason::RANGE};
    if (estop_latched_) return Answer{ANSWER_NAK, Reason::FAULT};
    uint8_t index = static_cast<uint8_t>(config::actuators_before(module) + v[1]);
    uint16_t ms = static_cast<uint16_t>(v[2]);
    valves_.update(now);
    if (inf && !valves_.inflate_allowed(index, ms)) return Answer{ANSWER_NAK, Reason::LIMIT};
    valves_.start(index, inf ? ValveState::INFLATE : ValveState::VENT, ms);
    ++executed_;
    return ack;
  }
  if (verb_is(f, "RATE")) {
    if (f.nfields != 1) return Answer{ANSWER_NAK, Reason::SYNTAX};
    int32_t hz = 0;
    IntResult r = parse_int(f.field[0], f.field_len[0], config::RATE_MIN_HZ,
                            config::RATE_MAX_HZ, hz);
    if (r == IntResult::SYNTAX) return Answer{ANSWER_NAK, Reason::SYNTAX};
    if (r == IntResult::RANGE) return Answer{ANSWER_NAK, Reason::RANGE};
    rate_hz_ = static_cast<uint8_t>(hz);
    next_telemetry_ms_ = now + telemetry_period_ms(rate_hz_);
    ++executed_;
    return ack;
  }
  bool close = verb_is(f, "CLOSE");
  bool stop = verb_is(f, "ESTOP");
  bool reset = verb_is(f, "RESET");
  if (!close && !stop && !reset) return Answer{ANSWER_NAK, Reason::UNKNOWN};
  if (f.nfields != 0) return Answer{ANSWER_NAK, Reason::SYNTAX};
  if (close) {
    valves_.update(now);
    valves_.close_all();
  } else if (stop) {
    estop(now);
  } else {
    if (estop_input_) return Answer{ANSWER_NAK, Reason::FAULT};
    estop_latched_ = false;
  }
  ++executed_;
  return ack;
}

void Controller::estop(uint32_t now) {
  valves_.update(now);
  valves_.vent_all(config::PULSE_MAX_MS);
  estop_latched_ = true;
}

void Controller::answer(uint16_t ref, Answer a) {
  if (a.kind == ANSWER_VER) {
    out_.begin("VER", next_seq());
    out_.sp().u32(ref).sp().u32(config::PROTO_VERSION).sp().str(config::FW_VERSION);
    out_.sp().u32(config::MODULES).sp();
    for (uint8_t m = 0; m < config::MODULES; ++m) {
      if (m) out_.ch(',');
      out_.u32(config::ACTUATORS[m]);
    }
    out_.sp().u32(config::PULSE_MAX_MS).sp().u32(config::FILL_MAX_MS);
    out_.sp().u32(config::WATCHDOG_MS);
  } else if (a.kind == ANSWER_ACK) {
    out_.begin("ACK", next_seq());
    out_.sp().u32(ref);
  } else {
    out_.begin("NAK", next_seq());
    out_.sp().u32(ref).sp().str(reason_name(a.reason));
  }
  send(out_, true);
}

void Controller::sensors(uint32_t now) {
  for (uint8_t m = 0; m < config::MODULES; ++m) {
    TofSample s;
    if (hal_.poll_tof(m, s)) {
      if (s.status != TOF_OK) s.mm = 0;
      tof_last_ms_[m] = now;
    } else if (now - tof_last_ms_[m] >= config::TOF_STALE_MS) {
      s = TofSample{now, 0, TOF_TIMEOUT};  // the driver went quiet: say so, do not guess
      tof_last_ms_[m] = now;
    } else {
      continue;
    }
    tof_status_[m] = s.status;
    out_.begin("TOF", next_seq());
    out_.sp().u32(s.t_ms).sp().u32(m + 1u).sp().u32(s.mm).sp().u32(s.status);
    send(out_, false);
  }
}

void Controller::telemetry(uint32_t now) {
  if (static_cast<int32_t>(now - next_telemetry_ms_) < 0) return;
  uint16_t period = telemetry_period_ms(rate_hz_);
  next_telemetry_ms_ += period;
  // After a stall (blocking I2C, a long step) skip the missed ticks instead of bursting.
  if (static_cast<int32_t>(now - next_telemetry_ms_) >= 0) next_telemetry_ms_ = now + period;

  send_sta(now);  // first: under congestion the status frame is the one to keep
  for (uint8_t m = 0; m < config::MODULES; ++m) {
    ImuSample s;
    if (!hal_.read_imu(m, s)) continue;
    if (s.status != IMU_OK) {
      s.roll_cdeg = 0;
      s.pitch_cdeg = 0;
    }
    imu_status_[m] = s.status;
    out_.begin("IMU", next_seq());
    out_.sp().u32(s.t_ms).sp().u32(m + 1u).sp().i32(s.roll_cdeg).sp().i32(s.pitch_cdeg);
    out_.sp().u32(s.calib).sp().u32(s.status);
    send(out_, false);
  }
}

void Controller::send_sta(uint32_t now) {
  out_.begin("STA", next_seq());
  out_.sp().u32(now).sp().hex(faults()).sp();
  for (uint8_t i = 0; i < config::TOTAL_ACTUATORS; ++i) {
    ValveState s = valves_.state(i);
    out_.ch(s == ValveState::INFLATE ? 'I' : s == ValveState::VENT ? 'V' : '-');
  }
  out_.sp();
  for (uint8_t i = 0; i < config::TOTAL_ACTUATORS; ++i) {
    if (i) out_.ch(',');
    out_.u32(valves_.fill_ms(i));
  }
  out_.sp().u32(rx_bad_);
  send(out_, false);
}

bool Controller::send(FrameWriter& w, bool is_answer) {
  uint8_t len = w.finish();
  uint16_t need = static_cast<uint16_t>(len + (is_answer ? 0 : config::TX_ANSWER_RESERVE));
  if (len == 0 || hal_.tx_room() < need) {
    // Never cut a frame: drop it whole. Its seq is spent, so the host sees the gap.
    if (tx_dropped_ != 0xFFFFFFFFu) ++tx_dropped_;
    return false;
  }
  hal_.write(w.data(), len);
  return true;
}

}  // namespace softtwin
