// The hardware the core needs, as an interface: the Arduino drivers implement it on the
// robot, host tests implement it with a simulated clock and scripted sensors.
#ifndef SOFTTWIN_HAL_H
#define SOFTTWIN_HAL_H

#include <stdint.h>

namespace softtwin {

// The two valves of one actuator as one state, so "both open" cannot even be expressed.
enum class ValveState : uint8_t { CLOSED = 0, INFLATE = 1, VENT = 2 };

enum TofStatus : uint8_t {
  TOF_OK = 0,
  TOF_NO_SENSOR = 1,   // did not answer on I2C (or never did since boot)
  TOF_TIMEOUT = 2,     // answered, but no new reading in time
  TOF_OUT_OF_RANGE = 3,
  TOF_SIGNAL = 4,
};

enum ImuStatus : uint8_t { IMU_OK = 0, IMU_NO_SENSOR = 1, IMU_TIMEOUT = 2 };

enum class ResetCause : uint8_t { POWER = 0, EXT, WDT, BOD, OTHER };

struct TofSample {
  uint32_t t_ms;   // sample time on the firmware clock
  uint16_t mm;     // 0 unless status is TOF_OK
  uint8_t status;
};

struct ImuSample {
  uint32_t t_ms;
  int16_t roll_cdeg;   // docs/design.md: n = Rx(roll) Ry(pitch) e_z
  int16_t pitch_cdeg;
  uint8_t calib;       // BNO055 system calibration 0..3
  uint8_t status;
};

class Hal {
 public:
  virtual uint32_t millis() = 0;
  // Implementations close the valve that must close before opening the other one.
  virtual void set_actuator(uint8_t actuator, ValveState state) = 0;
  virtual bool estop_pressed() = 0;
  virtual int16_t read_byte() = 0;             // -1 when nothing was received
  virtual uint16_t tx_room() = 0;              // bytes write() takes without blocking
  virtual void write(const char* data, uint8_t len) = 0;
  // A new TOF result (reading or fault) of module_index (0-based), if there is one.
  virtual bool poll_tof(uint8_t module_index, TofSample& out) = 0;
  // Samples the IMU of module_index now (called at the telemetry rate).
  virtual bool read_imu(uint8_t module_index, ImuSample& out) = 0;
  virtual void fault_indicator(bool on) { (void)on; }

 protected:
  ~Hal() = default;  // never deleted through the interface (no heap on the AVR)
};

}  // namespace softtwin

#endif
