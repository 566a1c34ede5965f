#include "softtwin/valves.h"

namespace softtwin {

void ValveBank::clear() {
  for (uint8_t i = 0; i < config::TOTAL_ACTUATORS; ++i) ch_[i] = Channel{0, 0, 0, false};
}

void ValveBank::reset(uint32_t now_ms) {
  clear();
  last_ms_ = now_ms;
  for (uint8_t i = 0; i < config::TOTAL_ACTUATORS; ++i) hal_.set_actuator(i, ValveState::CLOSED);
}

void ValveBank::set(uint8_t index, ValveState state, uint16_t ms, bool estop) {
  Channel& c = ch_[index];
  bool changed = c.state != static_cast<uint8_t>(state);
  c.state = static_cast<uint8_t>(state);
  c.remaining_ms = state == ValveState::CLOSED ? 0 : ms;
  c.estop = state != ValveState::CLOSED && estop;
  if (changed) hal_.set_actuator(index, state);
}

void ValveBank::update(uint32_t now_ms) {
  uint32_t elapsed = now_ms - last_ms_;  // unsigned: correct across the 49.7-day wrap
  last_ms_ = now_ms;
  if (elapsed == 0) return;
  for (uint8_t i = 0; i < config::TOTAL_ACTUATORS; ++i) {
    Channel& c = ch_[i];
    if (c.state == static_cast<uint8_t>(ValveState::CLOSED)) continue;
    uint16_t dt = elapsed < c.remaining_ms ? static_cast<uint16_t>(elapsed) : c.remaining_ms;
    if (c.state == static_cast<uint8_t>(ValveState::INFLATE)) {
      uint32_t f = c.fill + static_cast<uint32_t>(dt) * config::FILL_UNITS_PER_INFLATE_MS;
      c.fill = static_cast<uint16_t>(f > 0xFFFFu ? 0xFFFFu : f);
    } else {
      uint32_t down = static_cast<uint32_t>(dt) * config::FILL_UNITS_PER_VENT_MS;
      c.fill = static_cast<uint16_t>(down >= c.fill ? 0 : c.fill - down);
    }
    c.remaining_ms = static_cast<uint16_t>(c.remaining_ms - dt);
    if (c.remaining_ms == 0) set(i, ValveState::CLOSED, 0, false);
  }
}

void ValveBank::start(uint8_t index, ValveState state, uint16_t ms, bool estop) {
  if (index >= config::TOTAL_ACTUATORS) return;
  set(index, ms == 0 ? ValveState::CLOSED : state, ms, estop);
}

void ValveBank::close_all() {
  for (uint8_t i = 0; i < config::TOTAL_ACTUATORS; ++i) set(i, ValveState::CLOSED, 0, false);
}

void ValveBank::close_all_but_estop() {
  for (uint8_t i = 0; i < config::TOTAL_ACTUATORS; ++i) {
    if (!ch_[i].estop) set(i, ValveState::CLOSED, 0, false);
  }
}

void ValveBank::vent_all(uint16_t ms) {
  for (uint8_t i = 0; i < config::TOTAL_ACTUATORS; ++i) set(i, ValveState::VENT, ms, true);
}

bool ValveBank::inflate_allowed(uint8_t index, uint16_t ms) const {
  uint32_t after = ch_[index].fill + static_cast<uint32_t>(ms) * config::FILL_UNITS_PER_INFLATE_MS;
  return after <= FILL_MAX_UNITS;
}

bool ValveBank::any_at_limit() const {
  for (uint8_t i = 0; i < config::TOTAL_ACTUATORS; ++i) {
    if (at_limit(i)) return true;
  }
  return false;
}

uint16_t ValveBank::fill_ms(uint8_t index) const {
  uint16_t f = ch_[index].fill;
  return static_cast<uint16_t>(f / config::FILL_UNITS_PER_INFLATE_MS +
                               (f % config::FILL_UNITS_PER_INFLATE_MS ? 1 : 0));
}

bool ValveBank::any_open() const {
  for (uint8_t i = 0; i < config::TOTAL_ACTUATORS; ++i) {
    if (ch_[i].state != static_cast<uint8_t>(ValveState::CLOSED)) return true;
  }
  return false;
}

}  // namespace softtwin
