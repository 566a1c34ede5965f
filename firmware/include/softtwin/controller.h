// The firmware's logic, independent of the hardware: protocol handling (sequence window,
// commands, refusals), watchdog, emergency stop, valve scheduling and telemetry.
// Call begin() once, then step() as often as possible (every loop iteration).
#ifndef SOFTTWIN_CONTROLLER_H
#define SOFTTWIN_CONTROLLER_H

#include <stdint.h>

#include "softtwin/config.h"
#include "softtwin/frame.h"
#include "softtwin/hal.h"
#include "softtwin/valves.h"

namespace softtwin {

enum Fault : uint16_t {
  FAULT_ESTOP = 0x01,
  FAULT_ESTOP_INPUT = 0x02,
  FAULT_WATCHDOG = 0x04,
  FAULT_SENSOR = 0x08,
  FAULT_FILL_LIMIT = 0x10,
};

enum class Reason : uint8_t { NONE = 0, UNKNOWN, SYNTAX, RANGE, LIMIT, FAULT, STALE };
const char* reason_name(Reason r);

class Controller {
 public:
  explicit Controller(Hal& hal);

  void begin(ResetCause cause);  // valves closed, BOOT sent, watchdog armed
  void step();

  // Observers (tests, diagnostics).
  uint16_t faults() const;
  uint32_t rx_bad() const { return rx_bad_; }
  uint32_t tx_dropped() const { return tx_dropped_; }
  uint32_t executed() const { return executed_; }  // commands carried out since boot
  uint8_t rate_hz() const { return rate_hz_; }
  uint16_t tx_seq() const { return tx_seq_; }
  const ValveBank& valves() const { return valves_; }
  const LineReader& reader() const { return reader_; }

 private:
  enum AnswerKind : uint8_t { ANSWER_NONE = 0, ANSWER_VER, ANSWER_ACK, ANSWER_NAK };
  struct Answer {
    uint8_t kind;
    Reason reason;
  };

  void receive(uint32_t now);
  void handle(const Frame& f, uint32_t now);
  Answer decide(const Frame& f, uint32_t now);
  void answer(uint16_t ref, Answer a);
  void estop(uint32_t now);
  void sensors(uint32_t now);
  void telemetry(uint32_t now);
  void send_sta(uint32_t now);
  bool send(FrameWriter& w, bool is_answer);
  uint16_t next_seq() { return tx_seq_++; }

  Hal& hal_;
  ValveBank valves_;
  LineReader reader_;
  Frame frame_;
  FrameWriter out_;

  uint16_t tx_seq_;
  uint16_t last_seq_;
  bool have_window_;
  Answer last_answer_;

  uint32_t last_rx_ms_;
  bool watchdog_tripped_;
  bool estop_latched_;
  bool estop_input_;

  uint8_t rate_hz_;
  uint32_t next_telemetry_ms_;

  uint8_t tof_status_[config::MODULES];
  uint8_t imu_status_[config::MODULES];
  uint32_t tof_last_ms_[config::MODULES];

  uint32_t rx_bad_;
  uint32_t tx_dropped_;
  uint32_t executed_;
};

}  // namespace softtwin

#endif
