// The core's Hal on the Arduino Mega: valve pins, e-stop input, USART0, and the sensors
// (VL53L0X per module behind its XSHUT, BNO055 per module) with their bring-up order.
#ifndef SOFTTWIN_AVR_HAL_H
#define SOFTTWIN_AVR_HAL_H

#include <stdint.h>

#include "bno055.h"
#include "softtwin/config.h"
#include "softtwin/hal.h"
#include "vl53l0x.h"

namespace softtwin {

class AvrHal : public Hal {
 public:
  void begin_outputs();   // first thing at boot: every valve closed, e-stop input, LED
  void begin_serial();
  void begin_sensors();   // blocking but bounded (TOF init); IMUs come up in service()
  void service();         // non-blocking sensor upkeep, call every loop

  uint32_t millis() override;
  void set_actuator(uint8_t actuator, ValveState state) override;
  bool estop_pressed() override;
  int16_t read_byte() override;
  uint16_t tx_room() override;
  void write(const char* data, uint8_t len) override;
  bool poll_tof(uint8_t module_index, TofSample& out) override;
  bool read_imu(uint8_t module_index, ImuSample& out) override;
  void fault_indicator(bool on) override;

 private:
  Vl53l0x tof_[config::MODULES];
  Bno055 imu_[config::MODULES];
  bool tof_up_[config::MODULES] = {};         // ranging now
  bool tof_addressed_[config::MODULES] = {};  // has its own address (since boot)
  uint32_t tof_next_ms_[config::MODULES] = {};
  uint32_t tof_retry_ms_[config::MODULES] = {};
};

}  // namespace softtwin

#endif
