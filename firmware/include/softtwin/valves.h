// Valve scheduler: one timed pulse per actuator (latest command wins), never both valves of
// an actuator open, and the cumulative-inflation bookkeeping behind fill_max_ms.
#ifndef SOFTTWIN_VALVES_H
#define SOFTTWIN_VALVES_H

#include <stdint.h>

#include "softtwin/config.h"
#include "softtwin/hal.h"

namespace softtwin {

class ValveBank {
 public:
  explicit ValveBank(Hal& hal) : hal_(hal), last_ms_(0) { clear(); }

  void reset(uint32_t now_ms);      // boot: every valve closed, every fill 0
  // Integrates the fills up to now and ends the pulses that are due. Cheap: call it often.
  void update(uint32_t now_ms);
  // Replaces whatever runs on `index` (call update(now) first so the fill is current).
  void start(uint8_t index, ValveState state, uint16_t ms, bool estop = false);
  void close_all();
  void close_all_but_estop();       // watchdog: the vents of an emergency stop keep venting
  void vent_all(uint16_t ms);       // emergency stop
  bool inflate_allowed(uint8_t index, uint16_t ms) const;  // fill + ms <= fill_max_ms
  bool at_limit(uint8_t index) const { return !inflate_allowed(index, 1); }
  bool any_at_limit() const;
  uint16_t fill_ms(uint8_t index) const;  // rounded up: the host never sees room it lacks
  uint16_t fill_units(uint8_t index) const { return ch_[index].fill; }
  ValveState state(uint8_t index) const { return static_cast<ValveState>(ch_[index].state); }
  uint16_t remaining_ms(uint8_t index) const { return ch_[index].remaining_ms; }
  bool any_open() const;

  static constexpr uint16_t FILL_MAX_UNITS =
      static_cast<uint16_t>(config::FILL_MAX_MS * config::FILL_UNITS_PER_INFLATE_MS);

 private:
  struct Channel {
    uint16_t remaining_ms;  // of the running pulse, 0 when closed
    uint16_t fill;          // 1/7 ms units of inflation (see config.h)
    uint8_t state;          // ValveState
    bool estop;             // opened by an emergency stop
  };
  void set(uint8_t index, ValveState state, uint16_t ms, bool estop);
  void clear();

  Hal& hal_;
  uint32_t last_ms_;
  Channel ch_[config::TOTAL_ACTUATORS];
};

}  // namespace softtwin

#endif
