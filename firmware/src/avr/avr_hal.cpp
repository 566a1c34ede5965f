#include "avr_hal.h"

#include <Arduino.h>
#include <avr/wdt.h>

#include "i2c.h"

namespace softtwin {

namespace {
const uint8_t TOF_POLL_MS = 10;  // data-ready check; the reading's t_ms is within this
bool due(uint32_t now, uint32_t at) { return static_cast<int32_t>(now - at) >= 0; }
}  // namespace

void AvrHal::begin_outputs() {
  for (uint8_t i = 0; i < config::TOTAL_ACTUATORS; ++i) {
    digitalWrite(config::VALVE_INFLATE_PIN[i], LOW);  // latch LOW before becoming an output
    digitalWrite(config::VALVE_VENT_PIN[i], LOW);
    pinMode(config::VALVE_INFLATE_PIN[i], OUTPUT);
    pinMode(config::VALVE_VENT_PIN[i], OUTPUT);
  }
  pinMode(config::ESTOP_PIN, INPUT_PULLUP);
  pinMode(config::LED_PIN, OUTPUT);
  digitalWrite(config::LED_PIN, LOW);
  // Sensors off until begin_sensors() brings them up in order.
  digitalWrite(config::IMU_RESET_PIN, LOW);
  pinMode(config::IMU_RESET_PIN, OUTPUT);
  for (uint8_t m = 0; m < config::MODULES; ++m) {
    digitalWrite(config::TOF_XSHUT_PIN[m], LOW);
    pinMode(config::TOF_XSHUT_PIN[m], OUTPUT);
  }
}

void AvrHal::begin_serial() { Serial.begin(config::BAUD); }

void AvrHal::begin_sensors() {
  i2c::begin();
  delay(2);  // XSHUT low long enough to reset every TOF
  // Both BNO055 are held in reset, so the TOFs' default address 0x29 is free: release one
  // TOF at a time and give it its own address.
  for (uint8_t m = 0; m < config::MODULES; ++m) {
    wdt_reset();
    digitalWrite(config::TOF_XSHUT_PIN[m], HIGH);
    delay(2);  // boot time 1.2 ms
    tof_addressed_[m] = tof_[m].begin(config::TOF_ADDRESS[m], config::TOF_PERIOD_MS);
    tof_up_[m] = tof_addressed_[m];
    // A TOF that did not take its address is switched off again: left at 0x29 it would
    // collide with the second IMU.
    if (!tof_addressed_[m]) digitalWrite(config::TOF_XSHUT_PIN[m], LOW);
    tof_next_ms_[m] = ::millis();
  }
  wdt_reset();
  digitalWrite(config::IMU_RESET_PIN, HIGH);
  uint32_t boot_done = ::millis() + config::IMU_BOOT_MS;
  for (uint8_t m = 0; m < config::MODULES; ++m) imu_[m].begin(config::IMU_ADDRESS[m], boot_done);
}

void AvrHal::service() {
  uint32_t now = ::millis();
  for (uint8_t m = 0; m < config::MODULES; ++m) imu_[m].service(now);
}

uint32_t AvrHal::millis() { return ::millis(); }

void AvrHal::set_actuator(uint8_t a, ValveState s) {
  // Close before open: the two valves of an actuator are never on together, not even for
  // the microseconds between two digitalWrite calls.
  if (s != ValveState::INFLATE) digitalWrite(config::VALVE_INFLATE_PIN[a], LOW);
  if (s != ValveState::VENT) digitalWrite(config::VALVE_VENT_PIN[a], LOW);
  if (s == ValveState::INFLATE) digitalWrite(config::VALVE_INFLATE_PIN[a], HIGH);
  if (s == ValveState::VENT) digitalWrite(config::VALVE_VENT_PIN[a], HIGH);
}

bool AvrHal::estop_pressed() { return digitalRead(config::ESTOP_PIN) == LOW; }

int16_t AvrHal::read_byte() { return static_cast<int16_t>(Serial.read()); }

uint16_t AvrHal::tx_room() {
  int n = Serial.availableForWrite();
  return n > 0 ? static_cast<uint16_t>(n) : 0;
}

void AvrHal::write(const char* data, uint8_t len) {
  Serial.write(reinterpret_cast<const uint8_t*>(data), len);
}

bool AvrHal::poll_tof(uint8_t m, TofSample& out) {
  uint32_t now = ::millis();
  if (!due(now, tof_next_ms_[m])) return false;
  if (!tof_up_[m]) {
    // Report the fault at the TOF's own rate, and now and then try to get it back (only a
    // sensor that already has its address: re-addressing needs the IMUs in reset).
    tof_next_ms_[m] = now + config::TOF_PERIOD_MS;
    if (tof_addressed_[m] && due(now, tof_retry_ms_[m])) {
      tof_retry_ms_[m] = now + config::SENSOR_RETRY_MS;
      tof_up_[m] = tof_[m].resume(config::TOF_ADDRESS[m], config::TOF_PERIOD_MS);
      if (tof_up_[m]) return false;
    }
    out = TofSample{now, 0, TOF_NO_SENSOR};
    return true;
  }
  tof_next_ms_[m] = now + TOF_POLL_MS;
  uint16_t mm = 0;
  uint8_t status = TOF_OK;
  Vl53l0x::Result r = tof_[m].poll(mm, status);
  if (r == Vl53l0x::NOT_READY) return false;
  if (r == Vl53l0x::FAILED) {
    tof_up_[m] = false;
    tof_retry_ms_[m] = now + config::SENSOR_RETRY_MS;
    out = TofSample{now, 0, tof_[m].last_error() == i2c::TIMEOUT ? TOF_TIMEOUT : TOF_NO_SENSOR};
    return true;
  }
  out = TofSample{now, mm, status};
  return true;
}

bool AvrHal::read_imu(uint8_t m, ImuSample& out) {
  imu_[m].read(::millis(), out);
  return true;
}

void AvrHal::fault_indicator(bool on) { digitalWrite(config::LED_PIN, on ? HIGH : LOW); }

}  // namespace softtwin
