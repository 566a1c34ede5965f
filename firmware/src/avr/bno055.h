// Minimal BNO055 driver: NDOF fusion mode, Euler angles and the system calibration status.
// Bring-up is a non-blocking state machine (power-on time, mode switch times), so the main
// loop never waits for an IMU; a missing one is re-probed every SENSOR_RETRY_MS.
#ifndef SOFTTWIN_AVR_BNO055_H
#define SOFTTWIN_AVR_BNO055_H

#include <stdint.h>

#include "softtwin/hal.h"

namespace softtwin {

class Bno055 {
 public:
  void begin(uint8_t address, uint32_t boot_done_ms);  // reset released; usable after boot
  void service(uint32_t now);                          // advances the bring-up
  // Samples roll/pitch now: status IMU_OK, IMU_NO_SENSOR (not up / not answering) or
  // IMU_TIMEOUT (the bus timed out).
  void read(uint32_t now, ImuSample& out);

 private:
  enum State : uint8_t { WAIT_BOOT = 0, PROBE, CONFIGURE, START_FUSION, RUNNING };
  void fail(uint32_t now);

  uint8_t addr_ = 0x28;
  uint8_t state_ = WAIT_BOOT;
  uint8_t errors_ = 0;
  uint32_t next_ms_ = 0;
};

}  // namespace softtwin

#endif
